#ifndef CONVOY_UART_H
#define CONVOY_UART_H
#include <stdint.h>

void uart_init(void);
/* Next received byte (0..255), -1 when none. Bit 8 set: the byte (or one before it) was damaged
 * or lost (framing error, overrun, receive buffer full). */
int16_t uart_getc(void);
uint8_t uart_rx_empty(void);
/* Queue bytes for sending; waits while the transmit buffer is full. */
void uart_putc(char c);
void uart_puts(const char *s);

#endif
