/*
 * The C register file (PROTOCOL.md 7) behind stdin/stdout, so the host's I2C transport can drive it
 * (tests/c_i2c_bridge.py wraps it as an smbus2-like bus). One request a line, one answer a line:
 *   W <hex>        a write message: the bytes after the address byte (reg, data, CRC-16, PEC)
 *                  -> "A" (ACK) or "N" (NACK)
 *   R <reg> <n>    a combined write-read of n bytes after the pointer reg -> "D <hex>" or "N"
 * The board is polled between requests, so streams advance in real time.
 */
#define _DEFAULT_SOURCE
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "kmz_i2c.h"
#include "sim_hal.h"

static int unhex(const char *s, uint8_t *out, size_t max)
{
    size_t n = 0;
    unsigned v;
    while (s[0] && s[1] && s[0] != '\n' && n < max) {
        if (sscanf(s, "%2x", &v) != 1) return -1;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return (int)n;
}

int main(void)
{
    static sim_hw hw;
    static kmz_board board;
    static kmz_i2c_target target;
    kmz_hal hal;
    kmz_board_config cfg;
    char line[512];
    uint8_t buffer[128];
    sim_hal_setup(&hw, &hal, &cfg, 0.0);
    kmz_board_init(&board, &hal, &cfg);
    kmz_i2c_init(&target, &board, KMZ_I2C_DEFAULT_ADDRESS);
    setvbuf(stdout, NULL, _IOLBF, 0);
    printf("ready 0x%02x\n", target.address);
    while (fgets(line, sizeof line, stdin)) {
        kmz_board_poll(&board);
        if (line[0] == 'W') {
            int n = unhex(line + 2, buffer, sizeof buffer);
            printf(n > 0 && kmz_i2c_write(&target, buffer, (size_t)n) == 0 ? "A\n" : "N\n");
        } else if (line[0] == 'R') {
            unsigned reg, count;
            long got;
            size_t i;
            if (sscanf(line + 2, "%x %u", &reg, &count) != 2 || count > sizeof buffer) { printf("N\n"); continue; }
            got = kmz_i2c_read(&target, (uint8_t)reg, buffer, sizeof buffer);
            if (got < 0) { printf("N\n"); continue; }
            printf("D ");
            for (i = 0; i < count; i++) printf("%02x", i < (size_t)got ? buffer[i] : 0xFFu);
            printf("\n");
        } else {
            printf("N\n");
        }
        kmz_board_poll(&board);
    }
    return 0;
}
