/* The C framing layer against the same JSON vectors the Python codec is held to. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "kmz_i2c.h"
#include "kmz_protocol.h"

static char text[1 << 18];
static int failures = 0, checks = 0;

#define CHECK(cond, ...) do { checks++; if (!(cond)) { failures++; fprintf(stderr, __VA_ARGS__); \
    fprintf(stderr, "\n"); } } while (0)

static int load(const char *dir, const char *name)
{
    char path[1024];
    FILE *f;
    size_t n;
    snprintf(path, sizeof path, "%s/%s", dir, name);
    f = fopen(path, "rb");
    if (!f) {
        fprintf(stderr, "cannot open %s\n", path);
        exit(2);
    }
    n = fread(text, 1, sizeof text - 1, f);
    fclose(f);
    text[n] = 0;
    return (int)n;
}

/* The next "key": "value" string after *cursor; NULL when there is none. */
static const char *next_string(const char **cursor, const char *key, char *out, size_t size)
{
    char pattern[64];
    const char *at, *end;
    size_t n;
    snprintf(pattern, sizeof pattern, "\"%s\": \"", key);
    at = strstr(*cursor, pattern);
    if (!at) {
        return NULL;
    }
    at += strlen(pattern);
    end = strchr(at, '"');
    n = (size_t)(end - at);
    if (n >= size) {
        n = size - 1;
    }
    memcpy(out, at, n);
    out[n] = 0;
    *cursor = end + 1;
    return out;
}

static long next_number(const char **cursor, const char *key)
{
    char pattern[64];
    const char *at;
    snprintf(pattern, sizeof pattern, "\"%s\": ", key);
    at = strstr(*cursor, pattern);
    if (!at) {
        return -1;
    }
    at += strlen(pattern);
    *cursor = at;
    return strtol(at, NULL, 10);
}

static size_t unhex(const char *hex, uint8_t *out, size_t size)
{
    size_t n = 0;
    unsigned v;
    while (hex[0] && hex[1] && n < size) {
        sscanf(hex, "%2x", &v);
        out[n++] = (uint8_t)v;
        hex += 2;
    }
    return n;
}

static char hexbuf[8192], hexbuf2[8192];
static uint8_t a[4096], b[4096], work[KMZ_MAX_RAW_FRAME];

static void test_crc(const char *dir)
{
    const char *p;
    const uint8_t check[] = "123456789";
    CHECK(kmz_crc16(check, 9, KMZ_CRC16_INIT) == 0x29B1u, "CRC-16 check value");
    CHECK(kmz_crc8_smbus(check, 9, 0) == 0xF4u, "CRC-8/SMBUS check value");
    load(dir, "crc.json");
    p = text;
    while (next_string(&p, "input_ascii", hexbuf, sizeof hexbuf)) {
        next_string(&p, "crc16_ccitt_false", hexbuf2, sizeof hexbuf2);
        CHECK(kmz_crc16((const uint8_t *)hexbuf, strlen(hexbuf), KMZ_CRC16_INIT) == strtoul(hexbuf2, NULL, 16),
              "crc.json: %s", hexbuf);
    }
}

static void test_cobs(const char *dir)
{
    const char *p;
    size_t nd, ne, n;
    long back;
    load(dir, "cobs.json");
    p = text;
    while (next_string(&p, "decoded", hexbuf, sizeof hexbuf)) {
        next_string(&p, "encoded", hexbuf2, sizeof hexbuf2);
        nd = unhex(hexbuf, a, sizeof a);
        ne = unhex(hexbuf2, b, sizeof b);
        n = kmz_cobs_encode(a, nd, work, sizeof work);
        CHECK(n == ne && memcmp(work, b, ne) == 0, "cobs encode of %.16s...", hexbuf);
        back = kmz_cobs_decode(b, ne, work, sizeof work);
        CHECK(back == (long)nd && memcmp(work, a, nd) == 0, "cobs decode of %.16s...", hexbuf2);
    }
}

static void test_messages(const char *dir)
{
    const char *p;
    long seq, flags;
    size_t n, again;
    kmz_frame frame;
    uint8_t out[KMZ_MAX_ENCODED_FRAME + 1];
    int cases = 0;
    load(dir, "messages.json");
    p = text;
    for (;;) {
        seq = next_number(&p, "seq");
        if (seq < 0) {
            break;
        }
        flags = next_number(&p, "flags");
        if (!next_string(&p, "wire", hexbuf, sizeof hexbuf)) {
            break;
        }
        n = unhex(hexbuf, a, sizeof a);
        cases++;
        CHECK(n > 0 && a[n - 1] == 0, "messages.json case %d: no delimiter", cases);
        CHECK(kmz_frame_decode(a, n - 1, work, sizeof work, &frame) == KMZ_FRAME_OK, "case %d decodes", cases);
        CHECK(frame.seq == seq && frame.flags == flags && frame.version == KMZ_PROTOCOL_VERSION,
              "case %d header", cases);
        again = kmz_frame_encode(frame.type, frame.flags, frame.seq, frame.payload, frame.length, out, sizeof out);
        CHECK(again == n && memcmp(out, a, n) == 0, "case %d re-encodes to the same bytes", cases);
    }
    CHECK(cases >= 40, "messages.json: only %d cases read", cases);
}

static void test_frame_errors(const char *dir)
{
    static const char *kinds[] = {"ok", "cobs", "short", "length", "crc", "oversize"};
    const char *p;
    size_t n;
    kmz_frame frame;
    kmz_frame_status got;
    load(dir, "frame_errors.json");
    p = text;
    while (next_string(&p, "wire", hexbuf, sizeof hexbuf)) {
        next_string(&p, "error", hexbuf2, sizeof hexbuf2);
        n = unhex(hexbuf, a, sizeof a);
        got = kmz_frame_decode(a, n - 1, work, sizeof work, &frame);
        if (strcmp(hexbuf2, "unknown_type") == 0) {
            CHECK(got == KMZ_FRAME_OK, "unknown_type frames still decode at the framing layer");
        } else if (strcmp(hexbuf2, "cobs") == 0 && got != KMZ_FRAME_COBS) {
            /* a truncated frame: unstuffing may still succeed and the length check catch it */
            CHECK(got == KMZ_FRAME_LENGTH || got == KMZ_FRAME_SHORT, "truncated frame: %s", kinds[got]);
        } else if (strcmp(hexbuf2, "cobs") != 0) {
            CHECK(strcmp(kinds[got], hexbuf2) == 0, "frame_errors.json: expected %s, got %s", hexbuf2, kinds[got]);
        }
    }
}

static void test_i2c(const char *dir)
{
    const char *p;
    char kind[16];
    long address, reg;
    size_t nd, nw, n;
    uint8_t out[64], data[64], got_reg;
    int cases = 0;
    load(dir, "crc8_smbus.json");
    p = text;
    while (next_string(&p, "input_ascii", hexbuf, sizeof hexbuf)) {
        next_string(&p, "crc8_smbus", hexbuf2, sizeof hexbuf2);
        CHECK(kmz_crc8_smbus((const uint8_t *)hexbuf, strlen(hexbuf), 0) == strtoul(hexbuf2, NULL, 16), "crc8 vector");
    }
    load(dir, "i2c.json");
    p = text;
    for (;;) {
        address = next_number(&p, "address");
        if (address < 0) break;
        reg = next_number(&p, "reg");
        next_string(&p, "kind", kind, sizeof kind);
        next_string(&p, "data", hexbuf, sizeof hexbuf);
        next_string(&p, "wire", hexbuf2, sizeof hexbuf2);
        nd = unhex(hexbuf, a, sizeof a);
        nw = unhex(hexbuf2, b, sizeof b);
        cases++;
        if (strcmp(kind, "write") == 0) {
            n = kmz_i2c_encode_write((uint8_t)address, (uint8_t)reg, a, nd, out);
            CHECK(n == nw && memcmp(out, b, nw) == 0, "i2c write vector %d encodes", cases);
            CHECK(kmz_i2c_decode_write((uint8_t)address, b, nw, &got_reg, data) == (long)nd && got_reg == reg &&
                  memcmp(data, a, nd) == 0, "i2c write vector %d decodes", cases);
        } else {
            n = kmz_i2c_encode_read_reply((uint8_t)address, (uint8_t)reg, a, nd, out);
            CHECK(n == nw && memcmp(out, b, nw) == 0, "i2c read vector %d encodes", cases);
            CHECK(kmz_i2c_decode_read_reply((uint8_t)address, (uint8_t)reg, b, nw, nd) == 0,
                  "i2c read vector %d decodes", cases);
        }
    }
    CHECK(cases >= 15, "i2c.json: only %d cases", cases);
}

static int blocks_good;
static void count_block(void *context, const uint8_t *block, size_t length, int overflowed)
{
    kmz_frame frame;
    (void)context;
    if (!overflowed && kmz_frame_decode(block, length, work, sizeof work, &frame) == KMZ_FRAME_OK) {
        blocks_good++;
    }
}

static void test_receiver(void)
{
    static kmz_receiver rx;
    uint8_t frame[64], garbage[3000];
    size_t n, i;
    const uint8_t payload[] = {0, 1, 0, 2};
    kmz_receiver_init(&rx);
    n = kmz_frame_encode(0x81, 0, 7, payload, sizeof payload, frame, sizeof frame);
    for (i = 0; i < sizeof garbage; i++) {
        garbage[i] = (uint8_t)(1 + i % 250); /* no zero: one over-long run */
    }
    blocks_good = 0;
    kmz_receiver_feed(&rx, frame, n, count_block, NULL);
    kmz_receiver_feed(&rx, garbage, sizeof garbage, count_block, NULL);
    kmz_receiver_feed(&rx, (const uint8_t *)"\0", 1, count_block, NULL);
    for (i = 0; i < n; i++) {
        kmz_receiver_feed(&rx, frame + i, 1, count_block, NULL); /* byte by byte */
    }
    CHECK(blocks_good == 2, "receiver: %d good frames around an over-long run, expected 2", blocks_good);
}

int main(int argc, char **argv)
{
    const char *dir = argc > 1 ? argv[1] : "../vectors";
    test_crc(dir);
    test_cobs(dir);
    test_messages(dir);
    test_frame_errors(dir);
    test_i2c(dir);
    test_receiver();
    printf("%d checks, %d failed\n", checks, failures);
    return failures ? 1 : 0;
}
