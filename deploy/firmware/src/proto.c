#include "proto.h"

uint8_t proto_feed(proto_assembler_t *a, uint8_t byte) {
    if (byte == '\n') {
        uint8_t result = FEED_LINE;
        if (a->overlong) {
            result = FEED_OVERLONG;
        } else if (a->tainted) {
            result = FEED_TAINTED;
        }
        a->buf[a->len] = '\0';
        if (result != FEED_LINE) {
            a->len = 0;
        }
        a->overlong = 0;
        a->tainted = 0;
        return result;
    }
    if (a->overlong) {
        return FEED_MORE;
    }
    if (a->len >= PROTO_MAX_LINE) {
        /* The start of this line is already gone from the buffer's point of view: nothing of it
         * may be acted on, so the whole line is dropped at its newline. */
        a->overlong = 1;
        a->len = 0;
        return FEED_MORE;
    }
    a->buf[a->len++] = (char)byte;
    return FEED_MORE;
}

void proto_taint(proto_assembler_t *a) { a->tainted = 1; }

uint8_t proto_xor(const char *s, uint8_t n) {
    uint8_t x = 0;
    while (n--) {
        x ^= (uint8_t)*s++;
    }
    return x;
}

static int8_t hexval(char c) {
    if (c >= '0' && c <= '9') return (int8_t)(c - '0');
    if (c >= 'A' && c <= 'F') return (int8_t)(c - 'A' + 10);
    if (c >= 'a' && c <= 'f') return (int8_t)(c - 'a' + 10);
    return -1;
}

/* One decimal integer at *p: optional '-', 1..10 digits, nothing else. 0 malformed, 1 ok,
 * 2 syntactically fine but beyond int32. Leaves *p after the number. */
static uint8_t parse_int(const char **p, int32_t *out) {
    const char *s = *p;
    uint8_t neg = 0;
    if (*s == '-') {
        neg = 1;
        s++;
    }
    uint8_t digits = 0;
    uint32_t v = 0;
    uint8_t big = 0;
    while (*s >= '0' && *s <= '9') {
        uint8_t d = (uint8_t)(*s - '0');
        if (v > (UINT32_MAX - d) / 10u) {
            big = 1;
        } else {
            v = v * 10u + d;
        }
        if (++digits > 10) {
            return 0;
        }
        s++;
    }
    if (digits == 0) {
        return 0;
    }
    *p = s;
    if (big || v > (neg ? 2147483648UL : 2147483647UL)) {
        return 2;
    }
    *out = neg ? (int32_t)(0 - v) : (int32_t)v;
    return 1;
}

uint8_t proto_parse(char *line, uint8_t len, uint8_t require_checksum, proto_command_t *out,
                    uint8_t *reason) {
    if (len > 0 && line[len - 1] == '\r') {
        line[--len] = '\0';
    }
    uint8_t blank = 1;
    for (uint8_t i = 0; i < len; i++) {
        uint8_t c = (uint8_t)line[i];
        if (c == 0 || c >= 0x80) {
            *reason = REJ_MALFORMED;
            return LINE_REJECTED;
        }
        if (c != ' ' && c != '\t' && c != '\r') {
            blank = 0;
        }
    }
    if (blank || line[0] == '#') {
        return LINE_NONE; /* log output of the other side: neither used nor counted */
    }
    if (len >= 3 && line[len - 3] == '*') {
        int8_t hi = hexval(line[len - 2]);
        int8_t lo = hexval(line[len - 1]);
        if (hi >= 0 && lo >= 0) {
            len -= 3;
            if (proto_xor(line, len) != (uint8_t)((hi << 4) | lo)) {
                *reason = REJ_CHECKSUM;
                return LINE_REJECTED;
            }
            line[len] = '\0';
        } else if (require_checksum) {
            *reason = REJ_CHECKSUM;
            return LINE_REJECTED;
        }
    } else if (require_checksum) {
        *reason = REJ_CHECKSUM;
        return LINE_REJECTED;
    }
    if (len == 1 && line[0] == 'S') {
        return LINE_STOP;
    }
    if (len < 7 || line[0] != 'C' || line[1] != ' ') {
        *reason = REJ_MALFORMED;
        return LINE_REJECTED;
    }
    const char *p = line + 2;
    int32_t v[3];
    uint8_t range = 0;
    for (uint8_t i = 0; i < 3; i++) {
        uint8_t r = parse_int(&p, &v[i]);
        if (r == 0) {
            *reason = REJ_MALFORMED;
            return LINE_REJECTED;
        }
        if (r == 2) {
            range = 1;
        }
        if (i < 2) {
            if (*p != ' ') {
                *reason = REJ_MALFORMED;
                return LINE_REJECTED;
            }
            p++;
        }
    }
    if (*p != '\0') {
        *reason = REJ_MALFORMED;
        return LINE_REJECTED;
    }
    if (range || v[2] < 0 || v[2] > PROTO_MAX_TTL_MS) {
        *reason = REJ_RANGE;
        return LINE_REJECTED;
    }
    out->left_mrad_s = v[0];
    out->right_mrad_s = v[1];
    out->ttl_ms = (uint16_t)v[2];
    return LINE_COMMAND;
}
