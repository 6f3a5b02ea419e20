#ifndef CONVOY_MOTOR_H
#define CONVOY_MOTOR_H
#include <stdint.h>

void motor_init(void);
/* Wheel speed targets (mrad/s); the speed loop runs from motor_control(). */
void motor_set_targets(int32_t left_mrad_s, int32_t right_mrad_s);
/* Both bridges off now, targets zero, integrators cleared. */
void motor_stop(void);
uint8_t motor_running(void);
/* One speed-loop step; call every CONTROL_MS. */
void motor_control(void);

#endif
