#ifndef CONVOY_COMPASS_H
#define CONVOY_COMPASS_H
#include <stdint.h>

/* 1 when a compass answered at its address and was configured. */
uint8_t compass_init(void);
/* Heading in millidegrees, counter-clockwise from the field's +x (REP 103), in (-180000,
 * 180000]; 0 on success, -1 when the read failed (the E line then omits the heading). */
int8_t compass_heading(int32_t *mdeg);
const char *compass_name(void);

#endif
