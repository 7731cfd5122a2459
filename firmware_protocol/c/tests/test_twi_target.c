/* The ATmega328P's TWI target driver (ports/atmega328p/twi_target.c) against a register-level model of the
 * TWI in slave mode (host/twi_model.c, from the ATmega328P datasheet's 22.7.3, 22.7.4, tables 22-4, 22-5).
 * Behind the driver the C register file (PROTOCOL.md 7)
 * on the host's simulated board. The PEC and CRC-16 here are this test's own, checked against their
 * published check values, not the firmware's. */
#include <stdio.h>
#include <string.h>

#include "kmz_i2c.h"
#include "sim_hal.h"
#include "twi_hw.h"
#include "twi_model.h"
#include "twi_target.h"

static int failures = 0, checks = 0;
#define CHECK(cond, msg) do { checks++; if (!(cond)) { failures++; fprintf(stderr, "FAIL: %s\n", msg); } } while (0)

static kmz_twi twi;
static const uint8_t A = 0x2C;

/* --- this test's own CRCs (PROTOCOL.md 7.2, 2.3) --- */
static uint8_t crc8(const uint8_t *d, size_t n, uint8_t c)
{
    size_t i;
    int b;
    for (i = 0; i < n; i++) {
        c ^= d[i];
        for (b = 0; b < 8; b++) c = (uint8_t)(c & 0x80u ? ((unsigned)c << 1) ^ 0x07u : (unsigned)c << 1);
    }
    return c;
}
static uint16_t crc16(const uint8_t *d, size_t n, uint16_t c)
{
    size_t i;
    int b;
    for (i = 0; i < n; i++) {
        c ^= (uint16_t)(d[i] << 8);
        for (b = 0; b < 8; b++) c = (uint16_t)(c & 0x8000u ? ((unsigned)c << 1) ^ 0x1021u : (unsigned)c << 1);
    }
    return c;
}

/* A register write as a host sends it; damage: 1 flips a CRC-16 bit, 2 the PEC. Returns the bytes ACKed. */
static int write_reg(uint8_t reg, const uint8_t *data, size_t n, int wide, int damage)
{
    uint8_t msg[40], head = (uint8_t)(A << 1);
    size_t len = 0, i;
    int acked = 0;
    msg[len++] = reg;
    memcpy(msg + len, data, n);
    len += n;
    if (wide) {
        uint16_t c = crc16(msg, len, 0xFFFFu);
        msg[len++] = (uint8_t)c;
        msg[len++] = (uint8_t)(c >> 8);
        if (damage == 1) msg[len - 2] ^= 0x01;
    }
    msg[len] = crc8(msg, len, crc8(&head, 1, 0));
    if (damage == 2) msg[len] ^= 0x01;
    len++;
    if (!twi_model_start(A, 0)) return -1;
    for (i = 0; i < len; i++) acked += twi_model_write(msg[i]);
    twi_model_stop();
    return acked == (int)len ? 0 : acked;
}

/* A combined write-read of reg: its data checked with this test's PEC and CRC-16; 0, or -1 when they fail. */
static int read_reg(uint8_t reg, uint8_t *data, size_t size)
{
    uint8_t wire[40], head[3] = {(uint8_t)(A << 1), reg, (uint8_t)((A << 1) | 1u)};
    size_t wide = size > 1 ? 2u : 0u, n = size + wide + 1u;
    if (!twi_model_read_message(A, reg, wire, n)) return -1;
    if (crc8(wire, n - 1, crc8(head, 3, 0)) != wire[n - 1]) return -1;
    if (wide && crc16(wire, size, crc16(&reg, 1, 0xFFFFu)) != (uint16_t)(wire[size] | (wire[size + 1] << 8))) return -1;
    memcpy(data, wire, size);
    return 0;
}

int main(void)
{
    static sim_hw hw;
    static kmz_board board;
    static kmz_i2c_target target;
    kmz_hal hal;
    kmz_board_config cfg;
    uint8_t d[32], dac[4] = {0x34, 0x12, 0, 0}, other[4] = {0x00, 0x40, 0, 0};
    uint16_t refused;
    CHECK(crc8((const uint8_t *)"123456789", 9, 0) == 0xF4, "this test's CRC-8/SMBUS check value");
    CHECK(crc16((const uint8_t *)"123456789", 9, 0xFFFFu) == 0x29B1, "this test's CRC-16/CCITT-FALSE check value");
    sim_hal_setup(&hw, &hal, &cfg, 0.0);
    kmz_board_init(&board, &hal, &cfg);
    kmz_i2c_init(&target, &board, A);
    kmz_twi_init(&twi, &target);
    twi_model_attach(&twi);

    CHECK(twi_model_twar >> 1 == 0x2C, "TWAR holds the default address 0x2C (PROTOCOL.md 7.1)");
    CHECK(!twi_model_start(0x2D, 0), "another address is not ACKed");
    twi_model_stop();
    d[0] = 0x00;
    CHECK(write_reg(0x00, d, 1, 0, 0) == 1, "a write to read-only WHO_AM_I: the byte after its pointer is NACKed");
    CHECK(read_reg(0x00, d, 1) == 0 && d[0] == 0xC5, "WHO_AM_I reads 0xC5 through the TWI");
    CHECK(read_reg(0x10, d, 25) == 0 && memcmp(d + 4, "C-SIM-0001", 10) == 0, "INFO_0: IDENTIFY's serial number");
    CHECK(read_reg(0x20, d, 1) == 0 && (d[0] & 0x04), "STATUS.RESET after power-up");
    d[0] = 0x20;
    CHECK(write_reg(0x22, d, 1, 0, 0) == 0, "CONTROL ACK_RESET: every byte ACKed");
    CHECK(read_reg(0x20, d, 1) == 0 && !(d[0] & 0x04), "STATUS.RESET cleared by it");
    CHECK(write_reg(0x50, dac, 4, 1, 0) == 0, "DAC_X written: every byte ACKed");
    CHECK(read_reg(0x50, d, 4) == 0 && memcmp(d, dac, 4) == 0, "DAC_X reads back what was written");
    CHECK(board.dac[0] == 0x1234, "the board's X compensation DAC holds it");
    CHECK(write_reg(0x50, other, 4, 1, 1) == 7, "a damaged CRC-16: reg, data and CRC ACKed, the PEC byte NACKed");
    CHECK(board.dac[0] == 0x1234, "and the write is not executed");
    refused = twi.refused_writes;
    d[0] = 0x01; /* FLIP_SET */
    CHECK(write_reg(0x22, d, 1, 0, 2) == 0, "a bad PEC alone is ACKed: TWEA decides before the byte arrives");
    CHECK(twi.refused_writes == refused + 1, "but the write is discarded, not executed");
    CHECK(read_reg(0x26, d, 14) == 0 && d[0] == 1, "STATE: the polarity is still the power-up SET");
    d[0] = 0x02; /* FLIP_RESET, intact */
    CHECK(write_reg(0x22, d, 1, 0, 0) == 0 && read_reg(0x26, d, 14) == 0 && d[0] == 2, "an intact FLIP_RESET runs");
    CHECK(read_reg(0x0F, d, 1) == -1, "an unknown register reads as an idle bus: its PEC fails");
    printf("%d checks, %d failures\n", checks, failures);
    return failures ? 1 : 0;
}
