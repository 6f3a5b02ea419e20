/* Timer0 in CTC mode at 1 kHz: the millisecond clock, and 4 us resolution from its counter. */
#include "clock.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "config.h"

#define TICKS_PER_MS 250 /* 16 MHz / 64 */

static volatile uint32_t ms_count;

ISR(TIMER0_COMPA_vect) { ms_count++; }

void clock_init(void) {
    TCCR0A = _BV(WGM01);
    TCCR0B = _BV(CS01) | _BV(CS00);
    OCR0A = TICKS_PER_MS - 1;
    TIMSK0 = _BV(OCIE0A);
}

uint32_t clock_ms(void) {
    uint32_t m;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { m = ms_count; }
    return m;
}

uint32_t clock_4us_locked(void) {
    uint8_t t = TCNT0;
    uint32_t m = ms_count;
    /* A compare match not yet serviced (we run with interrupts off): the counter has already
     * wrapped to a small value but ms_count has not moved on. */
    if ((TIFR0 & _BV(OCF0A)) && t < TICKS_PER_MS / 2) {
        m++;
    }
    return m * TICKS_PER_MS + t;
}

uint32_t clock_4us(void) {
    uint32_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = clock_4us_locked(); }
    return t;
}
