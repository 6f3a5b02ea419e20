/* USART0 at BAUD 8N1, interrupt driven both ways through ring buffers. */
#include "uart.h"

#include <avr/interrupt.h>
#include <avr/io.h>

#include "config.h"
#define BAUD_TOL 3
#include <util/setbaud.h>

#define RX_SIZE 128 /* a whole line, so a busy main loop loses nothing */
#define TX_SIZE 128

static volatile uint16_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t rx_lost; /* set when a byte was dropped; marks the next byte stored */
static volatile char tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail;

ISR(USART_RX_vect) {
    uint8_t status = UCSR0A;
    uint8_t c = UDR0;
    uint16_t v = c;
    if (status & (_BV(FE0) | _BV(DOR0)) || rx_lost) {
        v |= 0x100;
    }
    uint8_t next = (uint8_t)((rx_head + 1) % RX_SIZE);
    if (next == rx_tail) {
        rx_lost = 1;
        return;
    }
    rx_lost = 0;
    rx_buf[rx_head] = v;
    rx_head = next;
}

ISR(USART_UDRE_vect) {
    if (tx_head == tx_tail) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail];
    tx_tail = (uint8_t)((tx_tail + 1) % TX_SIZE);
}

void uart_init(void) {
    UBRR0H = UBRRH_VALUE;
    UBRR0L = UBRRL_VALUE;
#if USE_2X
    UCSR0A = _BV(U2X0);
#else
    UCSR0A = 0;
#endif
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

uint8_t uart_rx_empty(void) { return rx_head == rx_tail; }

int16_t uart_getc(void) {
    if (rx_head == rx_tail) {
        return -1;
    }
    uint16_t v = rx_buf[rx_tail];
    rx_tail = (uint8_t)((rx_tail + 1) % RX_SIZE);
    return (int16_t)v;
}

void uart_putc(char c) {
    uint8_t next = (uint8_t)((tx_head + 1) % TX_SIZE);
    while (next == tx_tail) {
        /* the UDRE interrupt drains the buffer; 128 bytes take 11 ms at 115200 baud */
    }
    tx_buf[tx_head] = c;
    tx_head = next;
    UCSR0B |= _BV(UDRIE0);
}

void uart_puts(const char *s) {
    while (*s) {
        uart_putc(*s++);
    }
}
