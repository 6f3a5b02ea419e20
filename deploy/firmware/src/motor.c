/* Two H-bridge channels: PWM on Timer1 (OC1A left, OC1B right), IN1/IN2 on port C, and the
 * per-wheel PI speed loop on the measured tick rate. */
#include "motor.h"

#include <avr/io.h>
#include <math.h>
#include <util/atomic.h>

#include "board.h"
#include "clock.h"
#include "config.h"
#include "encoder.h"

#define TWO_PI_F 6.2831853f
#define RAD_PER_TICK (TWO_PI_F / (float)TICKS_PER_REV)
#define DT_S ((float)CONTROL_MS / 1000.0f)
#define INV_OMEGA_FULL (1000.0f / (float)OMEGA_FULL_MRAD)
#define INTEGRAL_LIMIT 0.5f
/* Without an edge for this long a wheel counts as stopped (also bounds the estimate's decay). */
#define STALE_4US 125000UL /* 0.5 s */

typedef struct {
    float target;   /* rad/s */
    float rate;     /* measured, rad/s */
    float integral; /* duty */
    int32_t prev_count;
    uint32_t prev_edge;
} wheel_loop_t;

static wheel_loop_t wheel[2];
static uint8_t running;

static void apply(uint8_t w, float duty) {
    uint16_t ocr = (uint16_t)(fabsf(duty) * (PWM_TOP + 1) + 0.5f); /* high clocks per period */
    if (ocr > PWM_TOP + 1) ocr = PWM_TOP + 1;
    uint8_t in1 = w ? R_IN1 : L_IN1;
    uint8_t in2 = w ? R_IN2 : L_IN2;
    uint8_t set = 0;
    if (ocr) {
        set = duty > 0 ? _BV(in1) : _BV(in2);
    }
    /* Fast PWM still pulses for one clock at OCR = 0: a stopped channel is disconnected from
     * the timer instead, its pin held low. Duty is (OCR + 1) / (TOP + 1). */
    uint8_t com = w ? _BV(COM1B1) : _BV(COM1A1);
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        MOTOR_PORT = (uint8_t)((MOTOR_PORT & ~(_BV(in1) | _BV(in2))) | set);
        if (ocr) {
            if (w) {
                OCR1B = ocr - 1;
            } else {
                OCR1A = ocr - 1;
            }
            TCCR1A |= com;
        } else {
            TCCR1A &= (uint8_t)~com;
        }
    }
}

void motor_init(void) {
    MOTOR_PORT &= (uint8_t)~(_BV(L_IN1) | _BV(L_IN2) | _BV(R_IN1) | _BV(R_IN2));
    MOTOR_DDR |= _BV(L_IN1) | _BV(L_IN2) | _BV(R_IN1) | _BV(R_IN2);
    ICR1 = PWM_TOP;
    /* mode 14: fast PWM, TOP = ICR1, clk/1; outputs connected (non-inverting) only while driven */
    PORTB &= (uint8_t)~(_BV(PB1) | _BV(PB2));
    TCCR1A = _BV(WGM11);
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS10);
    DDRB |= _BV(PB1) | _BV(PB2);
}

void motor_stop(void) {
    running = 0;
    for (uint8_t w = 0; w < 2; w++) {
        wheel[w].target = 0.0f;
        wheel[w].integral = 0.0f;
        apply(w, 0.0f);
    }
}

uint8_t motor_running(void) { return running; }

void motor_set_targets(int32_t left_mrad_s, int32_t right_mrad_s) {
    /* Scale both by one factor, like the host: a saturated robot drives the same arc, slower. */
    int32_t peak = left_mrad_s < 0 ? -left_mrad_s : left_mrad_s;
    int32_t pr = right_mrad_s < 0 ? -right_mrad_s : right_mrad_s;
    if (pr > peak) peak = pr;
    float k = 0.001f;
    if (peak > MAX_WHEEL_MRAD) {
        k = 0.001f * (float)MAX_WHEEL_MRAD / (float)peak;
    }
    wheel[0].target = (float)left_mrad_s * k;
    wheel[1].target = (float)right_mrad_s * k;
    running = 1;
    encoder_set_direction(left_mrad_s > 0 ? 1 : (left_mrad_s < 0 ? -1 : 0),
                          right_mrad_s > 0 ? 1 : (right_mrad_s < 0 ? -1 : 0));
}

/* Speed from the time between edges, not edges per window: exact at high rates, and at low rates
 * (two counts a revolution) it decays as 1 / time since the last edge instead of jumping to 0. */
static void measure(wheel_loop_t *l, const encoder_snap_t *s, uint32_t now) {
    if (s->count != l->prev_count) {
        uint32_t dt = s->t_edge - l->prev_edge;
        if (dt > 0 && dt < 4 * STALE_4US) {
            l->rate = (float)(s->count - l->prev_count) * RAD_PER_TICK / ((float)dt * 4e-6f);
        } else {
            l->rate = 0.0f; /* the first edge after standing still: no interval yet */
        }
        l->prev_count = s->count;
        l->prev_edge = s->t_edge;
        return;
    }
    uint32_t since = now - l->prev_edge;
    if (since > STALE_4US) {
        l->rate = 0.0f;
        return;
    }
    float bound = RAD_PER_TICK / ((float)since * 4e-6f + 1e-6f);
    if (l->rate > bound) l->rate = bound;
    if (l->rate < -bound) l->rate = -bound;
}

void motor_control(void) {
    encoder_snap_t s[2];
    encoder_read(&s[0], &s[1]);
    uint32_t now = clock_4us();
    for (uint8_t w = 0; w < 2; w++) {
        wheel_loop_t *l = &wheel[w];
        measure(l, &s[w], now);
        if (!running) {
            continue;
        }
        float e = l->target - l->rate;
        float duty = l->target * INV_OMEGA_FULL + KP * e + l->integral;
        /* integrate only while it can still help (no wind-up against the rail) */
        if (!((duty >= 1.0f && e > 0) || (duty <= -1.0f && e < 0))) {
            l->integral += KI * e * DT_S;
            if (l->integral > INTEGRAL_LIMIT) l->integral = INTEGRAL_LIMIT;
            if (l->integral < -INTEGRAL_LIMIT) l->integral = -INTEGRAL_LIMIT;
        }
        if (duty > 1.0f) duty = 1.0f;
        if (duty < -1.0f) duty = -1.0f;
        apply(w, duty);
    }
}
