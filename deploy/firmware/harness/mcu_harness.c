/* mcu-harness: the convoy firmware ELF on a simulated ATmega328P (libsimavr), in lockstep with a
 * parent process that owns the physics (convoy mcu-sim, agents/nodes/mcu_sim.py).
 *
 * This program is plumbing only: no motor or robot model lives here. Per step the parent says how
 * far the wheels' encoders have turned and what the magnetometer reads; the harness runs the AVR
 * for that long, turns the encoder counts into edges on the interrupt pins spread evenly over the
 * step, answers the compass on I2C, and reports what the H-bridge pins show.
 *
 * The firmware's UART is bridged to a pty whose slave is what `convoy serial --port` opens. The
 * harness keeps the slave open itself, so a client that dies (kill -9) or reconnects never makes
 * the master fail, and the slave is raw from the start (no echo of host lines back to the host).
 *
 * Parent protocol: one ASCII line each way per request, on stdin / the original stdout (simavr
 * may log on stdout, so the protocol has its own descriptor and fd 1 is pointed at stderr).
 *
 *   startup               harness -> "P <pty slave path>"
 *   A <dt_us> <left_ticks> <right_ticks> <mx> <my> <mz>
 *                         run dt_us of AVR time; the encoders move to these cumulative counts
 *                         (edges evenly spaced); the magnetometer reads (mx, my, mz) raw LSB.
 *                         -> "T <t_us> <mean_left> <mean_right> <last_left> <last_right>"
 *                         duties in [-1, 1] as the bridges see them (sign: IN1/IN2), the mean
 *                         sampled every 100 us over the step and the value at its end.
 *   R                     pulse the reset line (EXTRF, as the reset button) -> "OK reset"
 *   Q                     exit -> "OK quit"
 * A malformed request gets "ERR <text>" and changes nothing.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <getopt.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <unistd.h>

#include <simavr/avr_ioport.h>
#include <simavr/avr_twi.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_irq.h>

#define POLL_US 100      /* duty sampling and pty service period */
#define OUT_CAP 65536    /* UART bytes waiting for the pty; beyond it, as on a wire, they are lost */
#define IN_CAP 4096

/* ATmega328P data-space addresses (I/O + 0x20) */
#define A_PINB 0x23
#define A_DDRB 0x24
#define A_PORTB 0x25
#define A_DDRC 0x27
#define A_PORTC 0x28
#define A_MCUSR 0x54
#define A_TCCR1A 0x80
#define A_ICR1L 0x86
#define A_OCR1AL 0x88
#define A_OCR1BL 0x8A

enum { ENC_QUAD, ENC_SINGLE };
enum { CMP_NONE, CMP_QMC, CMP_HMC };

static avr_t *avr;
static FILE *proto_out;
static int pty_master = -1, pty_slave = -1;
static int enc_mode = ENC_QUAD;
static int compass_kind = CMP_QMC;

static uint8_t out_buf[OUT_CAP];
static size_t out_len;
static unsigned long out_lost;
static uint8_t in_buf[IN_CAP];
static size_t in_len, in_pos;
static int uart_xon = 1;
static avr_irq_t *uart_in_irq;

static double duty_sum[2];
static unsigned duty_n;

/* --- logging -------------------------------------------------------------------------------- */

static void die(const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    fprintf(stderr, "mcu-harness: ");
    vfprintf(stderr, fmt, ap);
    fprintf(stderr, "\n");
    va_end(ap);
    exit(2);
}

static void quiet_logger(avr_t *a, const int level, const char *fmt, va_list ap) {
    (void)a;
    if (level <= LOG_WARNING) {
        fprintf(stderr, "simavr: ");
        vfprintf(stderr, fmt, ap);
    }
}

/* --- the H-bridge pins ---------------------------------------------------------------------- */

static uint16_t reg16(uint16_t lo) { return (uint16_t)(avr->data[lo] | avr->data[lo + 1] << 8); }

/* Duty of channel ch (0 left: OC1A/PB1, IN PC0/PC1; 1 right: OC1B/PB2, IN PC2/PC3) as the bridge
 * sees it: the PWM pin's duty (0 when the pin is not an output or the compare output is off) with
 * the sign of IN1/IN2, 0 when both are equal (coast or brake). */
static double channel_duty(int ch) {
    uint8_t pwm_bit = ch ? 2 : 1;
    uint8_t in1 = ch ? 2 : 0, in2 = ch ? 3 : 1;
    uint8_t ddrc = avr->data[A_DDRC], portc = avr->data[A_PORTC];
    int a = (ddrc >> in1 & 1) && (portc >> in1 & 1);
    int b = (ddrc >> in2 & 1) && (portc >> in2 & 1);
    if (a == b) return 0.0;
    double level;
    if (!(avr->data[A_DDRB] >> pwm_bit & 1)) {
        level = 0.0;
    } else {
        uint8_t com = (uint8_t)(avr->data[A_TCCR1A] >> (ch ? 4 : 6) & 3);
        uint16_t top = reg16(A_ICR1L);
        if (com == 2 && top > 0) {
            /* fast PWM, non-inverting: high for OCR + 1 of every TOP + 1 clocks */
            uint16_t ocr = reg16(ch ? A_OCR1BL : A_OCR1AL);
            level = ocr >= top ? 1.0 : (double)(ocr + 1) / (top + 1);
        } else {
            level = (avr->data[A_PORTB] >> pwm_bit & 1) ? 1.0 : 0.0;
        }
    }
    return a ? level : -level;
}

/* --- UART <-> pty --------------------------------------------------------------------------- */

static void uart_out_hook(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    if (out_len < OUT_CAP) {
        out_buf[out_len++] = (uint8_t)value;
    } else {
        out_lost++;
    }
}

static void uart_xon_hook(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 1;
}

static void uart_xoff_hook(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 0;
}

static void pty_service(void) {
    if (out_len) {
        ssize_t n = write(pty_master, out_buf, out_len);
        if (n > 0) {
            memmove(out_buf, out_buf + n, out_len - (size_t)n);
            out_len -= (size_t)n;
        } else if (n < 0 && errno != EAGAIN && errno != EINTR) {
            out_len = 0; /* nobody can read it */
        }
    }
    if (in_pos == in_len) {
        in_pos = in_len = 0;
        ssize_t n = read(pty_master, in_buf, IN_CAP);
        if (n > 0) in_len = (size_t)n;
    }
    /* The UART's own receive FIFO paces the bytes at the baud rate; XOFF says it is full. */
    while (in_pos < in_len && uart_xon) {
        avr_raise_irq(uart_in_irq, in_buf[in_pos++]);
    }
}

static avr_cycle_count_t poll_timer(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)a;
    (void)param;
    duty_sum[0] += channel_duty(0);
    duty_sum[1] += channel_duty(1);
    duty_n++;
    pty_service();
    return when + (avr_cycle_count_t)avr->frequency / (1000000 / POLL_US);
}

static void open_pty(void) {
    pty_master = posix_openpt(O_RDWR | O_NOCTTY);
    if (pty_master < 0 || grantpt(pty_master) || unlockpt(pty_master))
        die("cannot create a pty: %s", strerror(errno));
    const char *name = ptsname(pty_master);
    if (!name) die("ptsname: %s", strerror(errno));
    pty_slave = open(name, O_RDWR | O_NOCTTY);
    if (pty_slave < 0) die("cannot open %s: %s", name, strerror(errno));
    struct termios t;
    if (tcgetattr(pty_slave, &t) == 0) {
        cfmakeraw(&t);
        cfsetispeed(&t, B115200);
        cfsetospeed(&t, B115200);
        tcsetattr(pty_slave, TCSANOW, &t);
    }
    fcntl(pty_master, F_SETFL, fcntl(pty_master, F_GETFL) | O_NONBLOCK);
    fprintf(proto_out, "P %s\n", name);
    fflush(proto_out);
}

/* --- encoders ------------------------------------------------------------------------------- */

typedef struct {
    char port;
    int a_pin, b_pin;
    avr_irq_t *a_irq, *b_irq;
    int64_t at;     /* counts the pins show now */
    int64_t target; /* counts at the end of this step */
    int phase;      /* single channel: 0 low, 1 high (a pulse in progress) */
    avr_cycle_count_t spacing;
} wheel_t;

static wheel_t wheels[2] = {
    {.port = 'D', .a_pin = 2, .b_pin = 4},
    {.port = 'D', .a_pin = 3, .b_pin = 7},
};

/* Quadrature levels for a count: A leads B going forward, 00 -> 10 -> 11 -> 01. */
static void quad_levels(int64_t q, int *a, int *b) {
    static const int A[4] = {0, 1, 1, 0}, B[4] = {0, 0, 1, 1};
    int i = (int)(((q % 4) + 4) % 4);
    *a = A[i];
    *b = B[i];
}

static void wheel_show(wheel_t *w) {
    if (enc_mode == ENC_QUAD) {
        int a, b;
        quad_levels(w->at, &a, &b);
        avr_raise_irq(w->a_irq, (uint32_t)a);
        avr_raise_irq(w->b_irq, (uint32_t)b);
    } else {
        avr_raise_irq(w->a_irq, (uint32_t)w->phase);
        avr_raise_irq(w->b_irq, 0);
    }
}

static avr_cycle_count_t edge_timer(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)a;
    wheel_t *w = param;
    if (w->at == w->target && w->phase == 0) return 0;
    if (enc_mode == ENC_QUAD) {
        w->at += w->target > w->at ? 1 : -1;
    } else if (w->phase == 0) {
        /* A single-channel count is one pulse: rising edge now, falling half a spacing later. */
        w->phase = 1;
        w->at += w->target > w->at ? 1 : -1;
        wheel_show(w);
        return when + w->spacing / 2;
    } else {
        w->phase = 0;
    }
    wheel_show(w);
    if (w->at == w->target) return 0;
    return when + (enc_mode == ENC_QUAD ? w->spacing : w->spacing - w->spacing / 2);
}

static void wheel_schedule(wheel_t *w, int64_t target, avr_cycle_count_t step_cycles) {
    avr_cycle_timer_cancel(avr, edge_timer, w);
    if (w->phase) { /* finish a pulse cut short by a reset */
        w->phase = 0;
        wheel_show(w);
    }
    w->target = target;
    int64_t n = target > w->at ? target - w->at : w->at - target;
    if (n == 0) return;
    w->spacing = step_cycles / (avr_cycle_count_t)n;
    if (w->spacing < 4) w->spacing = 4;
    avr_cycle_timer_register(avr, w->spacing / 2 ? w->spacing / 2 : 1, edge_timer, w);
}

/* --- compass (I2C slave) -------------------------------------------------------------------- */

static struct {
    avr_irq_t *irq; /* [0] from the AVR's TWI, [1] to it */
    uint8_t addr;
    uint8_t reg[16];
    uint8_t ptr;
    int selected;
    int index;
} mag;

static void mag_set(int mx, int my, int mz) {
    if (compass_kind == CMP_QMC) {
        int v[3] = {mx, my, mz};
        for (int i = 0; i < 3; i++) {
            mag.reg[2 * i] = (uint8_t)(v[i] & 0xFF);
            mag.reg[2 * i + 1] = (uint8_t)((v[i] >> 8) & 0xFF);
        }
        mag.reg[6] = 0x01; /* DRDY */
        mag.reg[0x0D] = 0xFF; /* chip id */
    } else if (compass_kind == CMP_HMC) {
        int v[3] = {mx, mz, my}; /* the HMC5883L's register order */
        for (int i = 0; i < 3; i++) {
            mag.reg[3 + 2 * i] = (uint8_t)((v[i] >> 8) & 0xFF);
            mag.reg[4 + 2 * i] = (uint8_t)(v[i] & 0xFF);
        }
        mag.reg[9] = 0x01; /* RDY */
        mag.reg[10] = 'H';
        mag.reg[11] = '4';
        mag.reg[12] = '3';
    }
}

static void mag_reply(uint8_t msg, uint8_t data) {
    avr_raise_irq(mag.irq + 1, avr_twi_irq_msg(msg, (uint8_t)mag.selected, data));
}

static void mag_hook(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    avr_twi_msg_irq_t v;
    v.u.v = value;
    if (v.u.twi.msg & TWI_COND_STOP) {
        mag.selected = 0;
    }
    if (v.u.twi.msg & TWI_COND_START) {
        mag.selected = 0;
        mag.index = 0;
        if ((v.u.twi.addr >> 1) == mag.addr) {
            mag.selected = v.u.twi.addr;
            mag_reply(TWI_COND_ACK, 1);
        }
    }
    if (!mag.selected) return;
    if (v.u.twi.msg & TWI_COND_WRITE) {
        mag_reply(TWI_COND_ACK, 1);
        if (mag.index++ == 0) {
            mag.ptr = v.u.twi.data & 0x0F;
        } else {
            mag.reg[mag.ptr] = v.u.twi.data;
            mag.ptr = (uint8_t)((mag.ptr + 1) & 0x0F);
        }
    }
    if (v.u.twi.msg & TWI_COND_READ) {
        mag_reply(TWI_COND_READ, mag.reg[mag.ptr]);
        mag.ptr = (uint8_t)((mag.ptr + 1) & 0x0F);
    }
}

static void mag_attach(void) {
    static const char *names[2] = {"32<mag.in", "8>mag.out"};
    mag.irq = avr_alloc_irq(&avr->irq_pool, 0, 2, names);
    avr_irq_register_notify(mag.irq + 0, mag_hook, NULL);
    uint32_t base = AVR_IOCTL_TWI_GETIRQ(0);
    avr_connect_irq(avr_io_getirq(avr, base, TWI_IRQ_OUTPUT), mag.irq + 0);
    avr_connect_irq(mag.irq + 1, avr_io_getirq(avr, base, TWI_IRQ_INPUT));
    mag.addr = compass_kind == CMP_QMC ? 0x0D : 0x1E;
}

/* --- running -------------------------------------------------------------------------------- */

static void no_sleep(avr_t *a, avr_cycle_count_t how_long) {
    /* simavr would usleep() to stay in real time; the parent paces the clock instead. */
    (void)a;
    (void)how_long;
}

static avr_cycle_count_t end_timer(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)a;
    (void)when;
    (void)param;
    return 0; /* only there so a sleeping core wakes exactly at the step's end */
}

static void arm_poll(void) {
    if (!avr_cycle_timer_status(avr, poll_timer, NULL))
        avr_cycle_timer_register(avr, avr->frequency / (1000000 / POLL_US), poll_timer, NULL);
}

static int crashed_once;

static void run_until(avr_cycle_count_t end) {
    avr_cycle_timer_register(avr, end - avr->cycle, end_timer, NULL);
    unsigned n = 0;
    while (avr->cycle < end) {
        int state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            /* The firmware stopped for good (sleep with interrupts off, a bad jump): a real
             * chip would sit there too until its watchdog or a reset; report once, idle on. */
            if (!crashed_once) {
                fprintf(stderr, "mcu-harness: firmware stopped (state %d) at pc 0x%x\n", state,
                        avr->pc);
                crashed_once = 1;
            }
            avr->cycle = end;
            break;
        }
        if ((++n & 1023) == 0) arm_poll(); /* a watchdog reset clears the cycle timers */
    }
    arm_poll();
}

static void do_reset(void) {
    avr_reset(avr);
    avr->data[A_MCUSR] = 0x02; /* EXTRF: the reset pin, as a button or DTR would pull it */
    crashed_once = 0;
    arm_poll();
    for (int i = 0; i < 2; i++) wheel_show(&wheels[i]);
}

static void reply(const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vfprintf(proto_out, fmt, ap);
    va_end(ap);
    fputc('\n', proto_out);
    fflush(proto_out);
}

static void usage(void) {
    fprintf(stderr,
            "usage: mcu-harness --elf FIRMWARE.elf [--encoder quad|single] "
            "[--compass qmc5883l|hmc5883l|none] [--mcu atmega328p] [--freq HZ]\n");
    exit(2);
}

int main(int argc, char **argv) {
    const char *elf = NULL, *mcu = "atmega328p";
    unsigned long freq = 16000000;
    static const struct option opts[] = {
        {"elf", required_argument, 0, 'e'},   {"encoder", required_argument, 0, 'n'},
        {"compass", required_argument, 0, 'c'}, {"mcu", required_argument, 0, 'm'},
        {"freq", required_argument, 0, 'f'},  {0, 0, 0, 0},
    };
    int o;
    while ((o = getopt_long(argc, argv, "", opts, NULL)) != -1) {
        switch (o) {
        case 'e': elf = optarg; break;
        case 'm': mcu = optarg; break;
        case 'f': freq = strtoul(optarg, NULL, 10); break;
        case 'n':
            if (!strcmp(optarg, "quad")) enc_mode = ENC_QUAD;
            else if (!strcmp(optarg, "single")) enc_mode = ENC_SINGLE;
            else die("--encoder must be quad or single, got %s", optarg);
            break;
        case 'c':
            if (!strcmp(optarg, "qmc5883l")) compass_kind = CMP_QMC;
            else if (!strcmp(optarg, "hmc5883l")) compass_kind = CMP_HMC;
            else if (!strcmp(optarg, "none")) compass_kind = CMP_NONE;
            else die("--compass must be qmc5883l, hmc5883l or none, got %s", optarg);
            break;
        default: usage();
        }
    }
    if (!elf) usage();
    if (freq < 1000000 || freq > 32000000) die("--freq must be 1-32 MHz");

    int fd = dup(STDOUT_FILENO);
    if (fd < 0 || dup2(STDERR_FILENO, STDOUT_FILENO) < 0) die("cannot set up the protocol fd");
    proto_out = fdopen(fd, "w");
    avr_global_logger_set(quiet_logger);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (access(elf, R_OK) != 0) die("cannot read %s: %s", elf, strerror(errno));
    if (elf_read_firmware(elf, &fw) != 0) die("%s is not an AVR ELF firmware", elf);
    avr = avr_make_mcu_by_name(mcu);
    if (!avr) die("simavr does not know the MCU %s", mcu);
    avr_init(avr);
    avr->log = LOG_WARNING;
    fw.frequency = (uint32_t)freq;
    avr_load_firmware(avr, &fw);
    avr->frequency = (uint32_t)freq;
    avr->sleep = no_sleep;

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            uart_out_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            uart_xon_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            uart_xoff_hook, NULL);
    uart_in_irq = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);

    for (int i = 0; i < 2; i++) {
        wheel_t *w = &wheels[i];
        w->a_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(w->port), w->a_pin);
        w->b_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(w->port), w->b_pin);
        wheel_show(w);
    }
    if (compass_kind != CMP_NONE) {
        mag_attach();
        mag_set(0, 0, 0);
    }
    open_pty();
    arm_poll();

    char line[256];
    while (fgets(line, sizeof line, stdin)) {
        if (line[0] == 'A') {
            long long dt_us, lt, rt;
            int mx, my, mz;
            if (sscanf(line, "A %lld %lld %lld %d %d %d", &dt_us, &lt, &rt, &mx, &my, &mz) != 6 ||
                dt_us <= 0 || dt_us > 1000000) {
                reply("ERR expected A <dt_us 1..1000000> <left> <right> <mx> <my> <mz>");
                continue;
            }
            avr_cycle_count_t cycles = (avr_cycle_count_t)(dt_us * (long long)freq / 1000000);
            if (compass_kind != CMP_NONE) mag_set(mx, my, mz);
            wheel_schedule(&wheels[0], lt, cycles);
            wheel_schedule(&wheels[1], rt, cycles);
            duty_sum[0] = duty_sum[1] = 0.0;
            duty_n = 0;
            run_until(avr->cycle + cycles);
            double m0 = duty_n ? duty_sum[0] / duty_n : channel_duty(0);
            double m1 = duty_n ? duty_sum[1] / duty_n : channel_duty(1);
            pty_service();
            reply("T %llu %.4f %.4f %.4f %.4f",
                  (unsigned long long)(avr->cycle * 1000000ULL / freq), m0, m1, channel_duty(0),
                  channel_duty(1));
        } else if (line[0] == 'R') {
            do_reset();
            reply("OK reset");
        } else if (line[0] == 'Q') {
            reply("OK quit");
            break;
        } else {
            reply("ERR unknown request (A, R or Q)");
        }
    }
    if (out_lost) fprintf(stderr, "mcu-harness: %lu UART bytes lost (pty full)\n", out_lost);
    return 0;
}
