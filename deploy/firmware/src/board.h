/* Pin map of an Arduino Uno / Nano (ATmega328P, 16 MHz). See ../README.md for the wiring. */
#ifndef CONVOY_BOARD_H
#define CONVOY_BOARD_H

#include <avr/io.h>

/* Motor PWM: Timer1 outputs OC1A (PB1, D9) left and OC1B (PB2, D10) right. */
#define PWM_TOP 799 /* fast PWM, no prescaler: 16 MHz / (799 + 1) = 20 kHz, inaudible */

/* H-bridge inputs, port C: IN1/IN2 of each channel (L298N, TB6612FNG; a PWM+DIR driver uses IN1
 * as DIR and leaves IN2 unconnected). Forward: IN1 high, IN2 low. Stopped: both low. */
#define MOTOR_PORT PORTC
#define MOTOR_DDR DDRC
#define L_IN1 PC0 /* A0 */
#define L_IN2 PC1 /* A1 */
#define R_IN1 PC2 /* A2 */
#define R_IN2 PC3 /* A3 */

/* Encoders, port D: channel A on the external interrupts, channel B on pin-change interrupts. */
#define ENC_PIN PIND
#define ENC_PORT PORTD
#define L_ENC_A PD2 /* D2, INT0 */
#define R_ENC_A PD3 /* D3, INT1 */
#define L_ENC_B PD4 /* D4, PCINT20 */
#define R_ENC_B PD7 /* D7, PCINT23 */

/* Heartbeat LED (D13), toggled by the main loop. */
#define LED_PORT PORTB
#define LED_DDR DDRB
#define LED_BIT PB5

#endif
