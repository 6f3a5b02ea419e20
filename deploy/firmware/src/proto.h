/* docs/serial.md, the firmware's half: line framing and parsing of host lines. Pure C, no
 * hardware, so the same file also builds for the host. */
#ifndef CONVOY_PROTO_H
#define CONVOY_PROTO_H

#include <stdint.h>

#define PROTO_MAX_LINE 128 /* bytes before the newline */
#define PROTO_MAX_TTL_MS 60000L

enum proto_reject {
    REJ_MALFORMED = 0,
    REJ_CHECKSUM,
    REJ_OVERLONG,
    REJ_RANGE,
    REJ_RXERR, /* UART framing/overrun errors and receive-buffer overflow */
    REJ_COUNT
};

enum proto_kind { LINE_NONE = 0, LINE_STOP, LINE_COMMAND, LINE_REJECTED };

typedef struct {
    int32_t left_mrad_s;
    int32_t right_mrad_s;
    uint16_t ttl_ms;
} proto_command_t;

/* Collects bytes into lines; a line longer than PROTO_MAX_LINE is dropped whole. */
typedef struct {
    char buf[PROTO_MAX_LINE + 1];
    uint8_t len;
    uint8_t overlong;
    uint8_t tainted; /* a byte of this line was lost or damaged in the UART */
} proto_assembler_t;

enum proto_feed { FEED_MORE = 0, FEED_LINE, FEED_OVERLONG, FEED_TAINTED };

/* Feed one received byte. FEED_LINE: buf holds a NUL-terminated line of len bytes (without the
 * newline). FEED_OVERLONG / FEED_TAINTED: a line ended that must be dropped and counted. */
uint8_t proto_feed(proto_assembler_t *a, uint8_t byte);
/* Mark the line being assembled as damaged (a UART error): it will be dropped at its newline. */
void proto_taint(proto_assembler_t *a);

/* Parse one complete line. LINE_REJECTED sets *reason. With require_checksum a line without a
 * *HH checksum is rejected as REJ_CHECKSUM. */
uint8_t proto_parse(char *line, uint8_t len, uint8_t require_checksum, proto_command_t *out,
                    uint8_t *reason);

/* NMEA checksum (XOR) of n bytes. */
uint8_t proto_xor(const char *s, uint8_t n);

#endif
