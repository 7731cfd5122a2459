/* The C register file driven as a host would drive it: PEC and CRC checked, commands through registers. */
#include <stdio.h>
#include <string.h>

#include "kmz_i2c.h"
#include "sim_hal.h"

static int failures = 0, checks = 0;
#define CHECK(cond, msg) do { checks++; if (!(cond)) { failures++; fprintf(stderr, "%s\n", msg); } } while (0)

static kmz_i2c_target target;
static const uint8_t A = KMZ_I2C_DEFAULT_ADDRESS;

static int write_reg(uint8_t reg, const uint8_t *data, size_t n)
{
    uint8_t wire[64];
    size_t len = kmz_i2c_encode_write(A, reg, data, n, wire);
    return kmz_i2c_write(&target, wire, len);
}

static int read_reg(uint8_t reg, uint8_t *data)
{
    uint8_t wire[KMZ_I2C_READ_BUFFER];
    long n = kmz_i2c_read(&target, reg, wire, sizeof wire);
    size_t size = kmz_i2c_register_size(reg);
    if (n < 0 || kmz_i2c_decode_read_reply(A, reg, wire, (size_t)n, size) != 0) return -1;
    memcpy(data, wire, size);
    return 0;
}

static int32_t get32(const uint8_t *p) { return (int32_t)((uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24)); }

int main(void)
{
    static sim_hw hw;
    static kmz_board board;
    kmz_hal hal;
    kmz_board_config cfg;
    uint8_t d[64], wire[KMZ_I2C_READ_BUFFER];
    size_t len;
    int32_t set_x, reset_x;
    sim_hal_setup(&hw, &hal, &cfg, 0.0);
    kmz_board_init(&board, &hal, &cfg);
    kmz_i2c_init(&target, &board, A);

    CHECK(read_reg(0x00, d) == 0 && d[0] == 0xC5, "WHO_AM_I");
    CHECK(read_reg(0x20, d) == 0 && (d[0] & 0x04), "STATUS.RESET after power-up");
    CHECK(read_reg(0x10, d) == 0 && d[0] == 1 && memcmp(d + 4, "C-SIM-0001", 10) == 0, "INFO_0");
    d[0] = 0x20; /* ACK_RESET */
    CHECK(write_reg(0x22, d, 1) == 0, "CONTROL ACK_RESET");
    CHECK(read_reg(0x20, d) == 0 && !(d[0] & 0x04), "STATUS.RESET cleared");
    /* a damaged write is NACKed and not executed */
    d[0] = 0x01;
    len = kmz_i2c_encode_write(A, 0x22, d, 1, wire);
    wire[len - 1] ^= 0x01;
    CHECK(kmz_i2c_write(&target, wire, len) == -1, "bad PEC is NACKed");
    /* a flipped pair through START_SEQUENCE: SET, SAMPLE, RESET, SAMPLE */
    d[0] = 1; d[1] = 0; d[2] = 4; /* repeat 1, 4 steps */
    CHECK(write_reg(0x30, d, 3) == 0, "SEQ_CONFIG");
    memset(d, 0, 16);
    d[0] = 1; d[1] = 1;              /* FLIP SET */
    d[4] = 3; d[5] = 3; d[6] = 8;    /* SAMPLE x,y averaging 8 */
    d[8] = 1; d[9] = 2;              /* FLIP RESET */
    d[12] = 3; d[13] = 3; d[14] = 8; /* SAMPLE */
    CHECK(write_reg(0x31, d, 16) == 0, "SEQ_STEPS_0");
    d[0] = 0x08;
    CHECK(write_reg(0x22, d, 1) == 0, "CONTROL START_SEQUENCE");
    CHECK(read_reg(0x40, d) == 0, "LEVELS");
    set_x = get32(d) / 8;
    reset_x = get32(d + 12) / 8;
    /* 18.75 A/m at 16 (mV/V)/(kA/m), 5 V, gain 100, 62.5 uV a code: 2400 codes of signal; 0.4 mV/V offset: 3200 */
    CHECK((set_x - reset_x) / 2 > 2390 && (set_x - reset_x) / 2 < 2410, "flipped signal of the x axis");
    CHECK((set_x + reset_x) / 2 > 3190 && (set_x + reset_x) / 2 < 3210, "flip offset of the x axis");
    /* a refused command lands in ERROR */
    d[0] = 0x04; d[1] = 0; d[2] = 0; /* axis z is not fitted */
    CHECK(write_reg(0x24, d, 3) == 0, "MEAS_CONFIG");
    d[0] = 0x04;
    write_reg(0x22, d, 1);
    CHECK(read_reg(0x20, d) == 0 && (d[0] & 0x08), "STATUS.ERROR");
    CHECK(read_reg(0x21, d) == 0 && d[0] == 4, "ERROR = NOT_FITTED");
    CHECK(kmz_i2c_read(&target, 0x59, wire, sizeof wire) == -1, "ACCEL NACKs without an accelerometer");
    /* FIFO_STOP stops the stream as STREAM_STOP does (PROTOCOL.md 7.4): STREAMING clears, a measurement runs */
    memset(d, 0, 8);
    d[0] = 0x03; d[1] = 0x01; d[2] = 1; /* x,y, FLIP, averaging 1, period 0 */
    CHECK(write_reg(0x60, d, 8) == 0, "FIFO_CONFIG");
    d[0] = 0x40;
    write_reg(0x22, d, 1);
    CHECK(read_reg(0x20, d) == 0 && (d[0] & 0x40) && !(d[0] & 0x08), "FIFO_START: STATUS.STREAMING");
    d[0] = 0x80;
    write_reg(0x22, d, 1);
    CHECK(read_reg(0x20, d) == 0 && !(d[0] & 0x40) && !(d[0] & 0x08), "FIFO_STOP clears STATUS.STREAMING");
    d[0] = 0x03; d[1] = 1; d[2] = 0;
    write_reg(0x24, d, 3);
    d[0] = 0x04;
    write_reg(0x22, d, 1);
    CHECK(read_reg(0x20, d) == 0 && !(d[0] & 0x08) && (d[0] & 0x02), "a measurement after FIFO_STOP runs");
    /* a new address is kept and used after the next reset */
    d[0] = 0x2D; d[1] = 0xA5;
    CHECK(write_reg(0x7E, d, 2) == 0, "ADDRESS write");
    CHECK(target.address == A, "the address changes only at the next reset");
    d[0] = 0x10; /* CONTROL RESET */
    write_reg(0x22, d, 1);
    CHECK(target.address == 0x2D, "after the reset the board answers at 0x2D");
    printf("%d checks, %d failed\n", checks, failures);
    return failures ? 1 : 0;
}
