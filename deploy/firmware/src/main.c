/* convoy robot firmware: docs/serial.md on USART0, two wheel speed loops, encoders, compass.
 *
 * Safety order: the ttl watchdog is checked on every pass of the main loop (at least every
 * millisecond, the clock interrupt wakes it), so a lapsed command stops the motors whatever the
 * host does; the hardware WDT resets the chip (motors off, pins high impedance) if the loop
 * itself stops coming round. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <stdio.h>
#include <string.h>

#include "board.h"
#include "clock.h"
#include "compass.h"
#include "config.h"
#include "encoder.h"
#include "motor.h"
#include "proto.h"
#include "uart.h"

#ifndef REQUIRE_CHECKSUM
#define REQUIRE_CHECKSUM 0
#endif

#define STR2(x) #x
#define STR(x) STR2(x)

/* MCUSR survives only until we clear it, and after a WDT reset the WDT stays armed at 16 ms:
 * both are handled before main() runs. */
uint8_t mcusr_at_boot __attribute__((section(".noinit")));
void early_init(void) __attribute__((naked, used, section(".init3")));
void early_init(void) {
    mcusr_at_boot = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

static proto_assembler_t rx_line;
static uint16_t rejected[REJ_COUNT];
static uint8_t rejected_dirty;
static uint32_t seq;
static uint8_t cmd_live;
static uint32_t cmd_deadline;
#if EVERY_TICKS > 0
static int32_t report_left, report_right;
#endif

static const char *const reject_names[REJ_COUNT] = {"malformed", "checksum", "overlong", "range",
                                                    "rxerr"};

static void send_line(char *body) {
    /* Every line carries a checksum: a host without --checksum verifies it, one with requires
     * it. */
    uint8_t n = (uint8_t)strlen(body);
    snprintf(body + n, 5, "*%02X", proto_xor(body, n));
    uart_puts(body);
    uart_putc('\n');
}

static void reject(uint8_t reason) {
    if (rejected[reason] != UINT16_MAX) rejected[reason]++;
    rejected_dirty = 1;
}

static void report_rejected(void) {
    char buf[96];
    int n = snprintf(buf, sizeof buf, "# rejected");
    for (uint8_t i = 0; i < REJ_COUNT; i++) {
        n += snprintf(buf + n, sizeof buf - (size_t)n, " %s=%u", reject_names[i], rejected[i]);
    }
    uart_puts(buf);
    uart_putc('\n');
    rejected_dirty = 0;
}

static void stop_motors(void) {
    motor_stop();
    cmd_live = 0;
}

static void handle_line(uint32_t now) {
    proto_command_t cmd;
    uint8_t reason = 0;
#if DEBUG_HANG
    /* Test builds only (make DEBUG_HANG=1): hang the main loop, interrupts still running, so the
     * hardware watchdog's reset can be shown. Never in a release build. */
    if (rx_line.len == 4 && memcmp(rx_line.buf, "HANG", 4) == 0) {
        for (;;) {
        }
    }
#endif
    switch (proto_parse(rx_line.buf, rx_line.len, REQUIRE_CHECKSUM, &cmd, &reason)) {
    case LINE_STOP:
        stop_motors();
        break;
    case LINE_COMMAND:
        /* Both wheels at zero is a stop, not a speed loop holding zero: the PI's integrator
         * would keep a residue of duty on a stopped wheel (a held robot creeping). */
        if (cmd.ttl_ms == 0 || (cmd.left_mrad_s == 0 && cmd.right_mrad_s == 0)) {
            stop_motors();
            break;
        }
        motor_set_targets(cmd.left_mrad_s, cmd.right_mrad_s);
        cmd_deadline = now + cmd.ttl_ms;
        cmd_live = 1;
        break;
    case LINE_REJECTED:
        reject(reason);
        break;
    default:
        break;
    }
    rx_line.len = 0;
}

static void poll_uart(void) {
    int16_t c;
    while ((c = uart_getc()) >= 0) {
        if (c & 0x100) {
            proto_taint(&rx_line);
        }
        switch (proto_feed(&rx_line, (uint8_t)c)) {
        case FEED_LINE:
            handle_line(clock_ms());
            break;
        case FEED_OVERLONG:
            reject(REJ_OVERLONG);
            break;
        case FEED_TAINTED:
            reject(REJ_RXERR);
            break;
        default:
            break;
        }
    }
}

static void send_e(void) {
    int32_t heading;
    int8_t has_heading = compass_heading(&heading) == 0;
    encoder_snap_t l, r;
    encoder_read(&l, &r);
    uint32_t t = clock_ms();
    char buf[PROTO_MAX_LINE];
    seq++;
    if (has_heading) {
        snprintf(buf, sizeof buf - 4, "E %lu %ld %ld %lu %ld", (unsigned long)seq, (long)l.count,
                 (long)r.count, (unsigned long)t, (long)heading);
    } else {
        snprintf(buf, sizeof buf - 4, "E %lu %ld %ld %lu", (unsigned long)seq, (long)l.count,
                 (long)r.count, (unsigned long)t);
    }
    send_line(buf);
#if EVERY_TICKS > 0
    (void)0;
#endif
}

#if EVERY_TICKS > 0
static uint8_t moved_enough(void) {
    encoder_snap_t l, r;
    encoder_read(&l, &r);
    int32_t dl = l.count - report_left, dr = r.count - report_right;
    if (dl < 0) dl = -dl;
    if (dr < 0) dr = -dr;
    if (dl < EVERY_TICKS && dr < EVERY_TICKS) return 0;
    report_left = l.count;
    report_right = r.count;
    return 1;
}
#endif

static const char *reset_cause(uint8_t m) {
    if (m & _BV(WDRF)) return "watchdog";
    if (m & _BV(BORF)) return "brownout";
    if (m & _BV(EXTRF)) return "external";
    if (m & _BV(PORF)) return "power";
    return "unknown";
}

int main(void) {
    LED_DDR |= _BV(LED_BIT);
    motor_init();
    clock_init();
    encoder_init();
    uart_init();
    sei();
    wdt_enable(WDT_TIMEOUT);
    uint8_t has_compass = compass_init();
    {
        char buf[128];
        snprintf(buf, sizeof buf,
                 "# convoy-fw " FW_VERSION " ready mcu=atmega328p encoder=%s tpr=" STR(
                     TICKS_PER_REV) " every=" STR(EVERY_TICKS) " period_ms=" STR(E_PERIOD_MS)
                                                               " compass=%s reset=%s\n",
                 ENCODER_QUAD ? "quad" : "single", compass_name(), reset_cause(mcusr_at_boot));
        uart_puts(buf);
    }
    (void)has_compass;

    uint32_t now = clock_ms();
    uint32_t next_e = now + E_PERIOD_MS;
    uint32_t next_control = now + CONTROL_MS;
    uint16_t beat = 0;
    set_sleep_mode(SLEEP_MODE_IDLE);
    for (;;) {
        wdt_reset();
        poll_uart();
        now = clock_ms();
        if (cmd_live && (int32_t)(now - cmd_deadline) >= 0) {
            stop_motors(); /* the ttl lapsed with no newer command: the host may be gone */
        }
        if ((int32_t)(now - next_control) >= 0) {
            next_control += CONTROL_MS;
            motor_control();
            if (++beat >= 500 / CONTROL_MS) {
                beat = 0;
                LED_PORT ^= _BV(LED_BIT);
            }
        }
        if ((int32_t)(now - next_e) >= 0) {
            next_e += E_PERIOD_MS;
            if ((int32_t)(now - next_e) >= 0) {
                next_e = now + E_PERIOD_MS; /* fell behind: keep the rate, skip the backlog */
            }
            send_e();
            if (rejected_dirty) report_rejected();
        }
#if EVERY_TICKS > 0
        else if (moved_enough()) {
            send_e();
        }
#endif
        /* Sleep until the next interrupt (the 1 kHz clock at the latest) unless a byte is
         * already waiting; interrupts stay off between the check and the sleep so no byte's
         * wake-up is lost. */
        cli();
        if (uart_rx_empty()) {
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        } else {
            sei();
        }
    }
}
