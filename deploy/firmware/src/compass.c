/* I2C magnetometer (QMC5883L or HMC5883L register map) on the TWI at 400 kHz, polled. Every bus
 * wait has a timeout: a missing or wedged sensor costs the heading, never the main loop. */
#include "compass.h"

#include <avr/io.h>
#include <math.h>
#include <util/delay.h>
#include <util/twi.h>

#include "config.h"

#if COMPASS == 1
#define ADDR 0x0D
#define REG_DATA 0x00 /* X, Y, Z, little endian */
#elif COMPASS == 2
#define ADDR 0x1E
#define REG_DATA 0x03 /* X, Z, Y, big endian */
#endif

#define TWI_SPIN 2000 /* polls of TWINT after the wait, ~1 ms */

#if COMPASS
static uint8_t present;

/* Wait out a byte's time before polling TWINT. On the chip this costs nothing (TWINT cannot come
 * sooner: 9 bits at 400 kHz are 22.5 us); simavr 1.6 never clears TWINT on the write, so a
 * poll at once would read the previous status. */
static uint8_t twi_cmd(uint8_t cr) {
    TWCR = (uint8_t)(cr | _BV(TWINT) | _BV(TWEN));
    _delay_us(30);
    for (uint16_t i = 0; i < TWI_SPIN; i++) {
        if (TWCR & _BV(TWINT)) return 1;
    }
    return 0;
}

static void twi_stop(void) { TWCR = _BV(TWINT) | _BV(TWEN) | _BV(TWSTO); }

static uint8_t twi_start(uint8_t sla_rw) {
    if (!twi_cmd(_BV(TWSTA))) return 0;
    if (TW_STATUS != TW_START && TW_STATUS != TW_REP_START) return 0;
    TWDR = sla_rw;
    if (!twi_cmd(0)) return 0;
    /* simavr 1.6 reports an acknowledged SLA+W as 0x28 (data ACK); a real TWI never says 0x28
     * after an address, so accepting it costs nothing on hardware. */
    return TW_STATUS == TW_MT_SLA_ACK || TW_STATUS == TW_MR_SLA_ACK ||
           ((sla_rw & 1) == TW_WRITE && TW_STATUS == TW_MT_DATA_ACK);
}

static uint8_t twi_write_reg(uint8_t reg, uint8_t value) {
    uint8_t ok = twi_start((uint8_t)(ADDR << 1 | TW_WRITE));
    if (ok) {
        TWDR = reg;
        ok = twi_cmd(0) && TW_STATUS == TW_MT_DATA_ACK;
    }
    if (ok) {
        TWDR = value;
        ok = twi_cmd(0) && TW_STATUS == TW_MT_DATA_ACK;
    }
    twi_stop();
    return ok;
}

static uint8_t twi_read(uint8_t reg, uint8_t *buf, uint8_t n) {
    uint8_t ok = twi_start((uint8_t)(ADDR << 1 | TW_WRITE));
    if (ok) {
        TWDR = reg;
        ok = twi_cmd(0) && TW_STATUS == TW_MT_DATA_ACK;
    }
    if (ok) ok = twi_start((uint8_t)(ADDR << 1 | TW_READ));
    for (uint8_t i = 0; ok && i < n; i++) {
        uint8_t last = (uint8_t)(i == n - 1);
        ok = twi_cmd(last ? 0 : _BV(TWEA));
        if (ok) {
            ok = TW_STATUS == (last ? TW_MR_DATA_NACK : TW_MR_DATA_ACK);
            buf[i] = TWDR;
        }
    }
    twi_stop();
    return ok;
}

uint8_t compass_init(void) {
    TWSR = 0;
    TWBR = (uint8_t)((F_CPU / 400000UL - 16) / 2);
    TWCR = _BV(TWEN);
#if COMPASS == 1
    /* SET/RESET period as the datasheet asks; continuous, 200 Hz, 8 G, oversampling 512 */
    present = twi_write_reg(0x0B, 0x01) && twi_write_reg(0x09, 0x1D);
#else
    /* 8 samples averaged at 75 Hz; gain 1.3 G; continuous measurement */
    present = twi_write_reg(0x00, 0x78) && twi_write_reg(0x01, 0x20) && twi_write_reg(0x02, 0x00);
#endif
    return present;
}

int8_t compass_heading(int32_t *mdeg) {
    uint8_t b[6];
    if (!present || !twi_read(REG_DATA, b, 6)) return -1;
#if COMPASS == 1
    int16_t x = (int16_t)(b[0] | b[1] << 8);
    int16_t y = (int16_t)(b[2] | b[3] << 8);
#else
    int16_t x = (int16_t)(b[0] << 8 | b[1]);
    int16_t y = (int16_t)(b[4] << 8 | b[5]);
#endif
    if (x == 0 && y == 0) return -1; /* no field (or not measured yet): no heading */
    /* Sensor x forward, y left: the horizontal field seen from a robot at heading h is
     * (B cos h, -B sin h), so h = atan2(-y, x). */
    int32_t h = (int32_t)lroundf(atan2f(-(float)y, (float)x) * (180000.0f / 3.14159265f));
    h += HEADING_OFFSET_MDEG;
    while (h > 180000L) h -= 360000L;
    while (h <= -180000L) h += 360000L;
    *mdeg = h;
    return 0;
}

const char *compass_name(void) {
    if (!present) return "absent";
    return COMPASS == 1 ? "qmc5883l" : "hmc5883l";
}
#else
uint8_t compass_init(void) { return 0; }
int8_t compass_heading(int32_t *mdeg) {
    (void)mdeg;
    return -1;
}
const char *compass_name(void) { return "none"; }
#endif
