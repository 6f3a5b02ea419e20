#ifndef CONVOY_ENCODER_H
#define CONVOY_ENCODER_H
#include <stdint.h>

typedef struct {
    int32_t count;   /* cumulative signed counts, forward positive */
    uint32_t t_edge; /* clock_4us() of the last counted edge */
} encoder_snap_t;

void encoder_init(void);
/* Both wheels sampled at one instant. */
void encoder_read(encoder_snap_t *left, encoder_snap_t *right);
/* Single-channel encoders cannot see direction: they count in the driven direction. */
void encoder_set_direction(int8_t left, int8_t right);

#endif
