#ifndef CONVOY_CLOCK_H
#define CONVOY_CLOCK_H
#include <stdint.h>

void clock_init(void);
/* Milliseconds since boot (wraps after 49.7 days, as t_ms does). */
uint32_t clock_ms(void);
/* Time in 4 us units; call with interrupts disabled (from an ISR or an atomic block). */
uint32_t clock_4us_locked(void);
uint32_t clock_4us(void);

#endif
