/*
 * The board as an I2C target (PROTOCOL.md 7): the register-transaction codec (SMBus PEC on
 * every transfer, CRC-16 in every wide register) and the register file over the dispatcher.
 * The firmware's I2C peripheral driver hands each write message to kmz_i2c_write and asks
 * kmz_i2c_read for the bytes to clock out after a register pointer.
 */
#ifndef KMZ_I2C_H
#define KMZ_I2C_H

#include "kmz_board.h"

#define KMZ_I2C_DEFAULT_ADDRESS 0x2Cu
#define KMZ_I2C_WHO_AM_I 0xC5u
#define KMZ_I2C_MAX_DATA 28u
#define KMZ_I2C_FIFO_SAMPLE_MAX 26u
/* The FIFO and the last sequence's result live in the board's stream buffer (kmz_board.stream, the transmit
 * buffer of PROTOCOL.md 7.5), which an I2C stream does not frame into: no RAM of their own. The FIFO holds
 * KMZ_FRAME_BUFFER_SIZE / (4 + sample size) samples, each beside its u32 counter, and as many again in what
 * the port lends (kmz_hal.stream_spare). A stream started after a sequence (over either link) takes the
 * buffer back: RESULT_LENGTH then reads 0. */
/* The largest command reply a register shows (IDENTIFY's 74 bytes, in INFO_0..2): built in the caller's read
 * buffer (KMZ_I2C_READ_BUFFER), never on the stack; a sequence's reply goes to the board's stream buffer. */
#define KMZ_I2C_REPLY_MAX 74u
/* a changed address is kept in the first byte of the storage's settings page (kmz_storage.h) */

/* Data bytes of a register (0: no such register). Wide registers (> 1 byte) carry a CRC-16. */
uint8_t kmz_i2c_register_size(uint8_t reg);
/* reg, data, [CRC-16], PEC: the bytes after the address byte of a write. Returns their count. */
size_t kmz_i2c_encode_write(uint8_t address, uint8_t reg, const uint8_t *data, size_t length, uint8_t *out);
/* Check a write; returns the data length (data copied to *data_out) or -1 (PEC/CRC/size). */
long kmz_i2c_decode_write(uint8_t address, const uint8_t *wire, size_t length, uint8_t *reg, uint8_t *data_out);
/* data, [CRC-16], PEC: what the target clocks out for a read of reg. Returns the count. */
size_t kmz_i2c_encode_read_reply(uint8_t address, uint8_t reg, const uint8_t *data, size_t length, uint8_t *out);
/* The host's check of a read; 0, or -1 when PEC or CRC fail. */
int kmz_i2c_decode_read_reply(uint8_t address, uint8_t reg, const uint8_t *wire, size_t length, size_t data_length);

typedef struct {
    kmz_board *board;
    uint8_t address;
    uint8_t meas_mask;
    uint16_t meas_averaging;
    uint16_t seq_repeat;
    uint8_t seq_count;
    uint8_t seq_request[3 + 64]; /* RUN_SEQUENCE's request: repeat, count (set when it starts), the steps */
    uint16_t result_length, result_starts; /* the result, in board->stream, is the stream start number's */
    uint8_t result_page;
    int32_t levels[2][3];
    uint8_t level_polarity, level_clipped;
    uint16_t level_averaging;
    uint8_t has_error;
    uint8_t error_code, error_type;
    uint16_t error_detail;
    uint8_t data_ready;
    uint16_t accel_averaging;
    uint8_t fifo_config[8];
    uint16_t fifo_head, fifo_held, fifo_size, fifo_slots, fifo_slots_own; /* own: in board->stream */
    uint8_t *fifo_spare;                                              /* the rest: hal.stream_spare's */
    uint32_t fifo_dropped, fifo_taken;
    uint16_t cal_pointer;
} kmz_i2c_target;

void kmz_i2c_init(kmz_i2c_target *target, kmz_board *board, uint8_t address);
/* A write message addressed to us: 0 to ACK, -1 to NACK (damaged, unknown or read-only register). */
int kmz_i2c_write(kmz_i2c_target *target, const uint8_t *wire, size_t length);
/* The bytes for a read after pointer reg: their count, or -1 to NACK. The reply is built in out, which must
 * hold KMZ_I2C_READ_BUFFER bytes (IDENTIFY's whole reply, for the INFO registers' slices of it). */
#define KMZ_I2C_READ_BUFFER KMZ_I2C_REPLY_MAX
long kmz_i2c_read(kmz_i2c_target *target, uint8_t reg, uint8_t *out, size_t size);

#endif
