/* Wheel encoders on interrupts. Quadrature: every edge of A (INT0/INT1) and B (PCINT2) goes
 * through a transition table, so bounces and missed states cost at most one count and never
 * drift one way. Single channel: rising edges of A, signed by the driven direction. */
#include "encoder.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "board.h"
#include "clock.h"
#include "config.h"

typedef struct {
    int32_t count;
    uint32_t t_edge;
    uint8_t state; /* last (A << 1) | B */
    int8_t dir;    /* single channel: +1 / -1 */
} wheel_enc_t;

static volatile wheel_enc_t enc[2];

#if ENCODER_QUAD
/* Index (old << 2) | new, states (A << 1) | B. Forward is A leading B: 00 -> 10 -> 11 -> 01 -> 00.
 * A change of both bits at once (a missed state) counts nothing. */
static const int8_t quad_table[16] = {
    /* old 00 */ 0, -1, +1, 0,
    /* old 01 */ +1, 0, 0, -1,
    /* old 10 */ -1, 0, 0, +1,
    /* old 11 */ 0, +1, -1, 0,
};

static inline void quad_update(volatile wheel_enc_t *e, uint8_t pins, uint8_t a_bit,
                               uint8_t b_bit) {
    uint8_t s = (uint8_t)(((pins >> a_bit) & 1) << 1 | ((pins >> b_bit) & 1));
    int8_t d = quad_table[(e->state << 2) | s];
    e->state = s;
    if (d) {
        e->count += d;
        e->t_edge = clock_4us_locked();
    }
}

ISR(INT0_vect) { quad_update(&enc[0], ENC_PIN, L_ENC_A, L_ENC_B); }
ISR(INT1_vect) { quad_update(&enc[1], ENC_PIN, R_ENC_A, R_ENC_B); }
ISR(PCINT2_vect) {
    uint8_t pins = ENC_PIN;
    quad_update(&enc[0], pins, L_ENC_A, L_ENC_B);
    quad_update(&enc[1], pins, R_ENC_A, R_ENC_B);
}
#else
ISR(INT0_vect) {
    enc[0].count += enc[0].dir;
    enc[0].t_edge = clock_4us_locked();
}
ISR(INT1_vect) {
    enc[1].count += enc[1].dir;
    enc[1].t_edge = clock_4us_locked();
}
#endif

void encoder_init(void) {
    DDRD &= (uint8_t)~(_BV(L_ENC_A) | _BV(R_ENC_A) | _BV(L_ENC_B) | _BV(R_ENC_B));
    /* pull-ups: open-collector (Hall) encoder outputs need them */
    ENC_PORT |= _BV(L_ENC_A) | _BV(R_ENC_A) | _BV(L_ENC_B) | _BV(R_ENC_B);
    enc[0].dir = enc[1].dir = 1;
#if ENCODER_QUAD
    uint8_t pins = ENC_PIN;
    enc[0].state = (uint8_t)(((pins >> L_ENC_A) & 1) << 1 | ((pins >> L_ENC_B) & 1));
    enc[1].state = (uint8_t)(((pins >> R_ENC_A) & 1) << 1 | ((pins >> R_ENC_B) & 1));
    EICRA = _BV(ISC10) | _BV(ISC00); /* any change */
    PCMSK2 = _BV(PCINT20) | _BV(PCINT23);
    PCICR = _BV(PCIE2);
#else
    EICRA = _BV(ISC11) | _BV(ISC10) | _BV(ISC01) | _BV(ISC00); /* rising edges */
#endif
    EIFR = _BV(INTF0) | _BV(INTF1);
    EIMSK = _BV(INT0) | _BV(INT1);
}

void encoder_read(encoder_snap_t *left, encoder_snap_t *right) {
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        left->count = enc[0].count;
        left->t_edge = enc[0].t_edge;
        right->count = enc[1].count;
        right->t_edge = enc[1].t_edge;
    }
}

void encoder_set_direction(int8_t left, int8_t right) {
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        if (left) enc[0].dir = left > 0 ? 1 : -1;
        if (right) enc[1].dir = right > 0 ? 1 : -1;
    }
}
