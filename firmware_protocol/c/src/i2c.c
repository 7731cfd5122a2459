/* The I2C register file: each register a front end over kmz_board_execute (PROTOCOL.md 7). */
#include <string.h>

#include "kmz_i2c.h"
#include "kmz_ids.h"
#include "kmz_registers.h"

/* The register map is declared once, in firmware_protocol/registers.py; kmz_registers.h is generated from it. */
enum {
#define KMZ_REG_ENUM(name, address, size, access, variable) R_##name = address,
    KMZ_REGISTERS(KMZ_REG_ENUM)
#undef KMZ_REG_ENUM
    R_END_OF_MAP
};

uint8_t kmz_i2c_register_size(uint8_t reg)
{
    switch (reg) {
#define KMZ_REG_SIZE(name, address, size, access, variable) case address: return (uint8_t)size;
    KMZ_REGISTERS(KMZ_REG_SIZE)
#undef KMZ_REG_SIZE
    default: return 0;
    }
}

static void put16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static void put32(uint8_t *p, uint32_t v) { put16(p, (uint16_t)v); put16(p + 2, (uint16_t)(v >> 16)); }
static uint16_t get16(const uint8_t *p) { return (uint16_t)((unsigned)p[0] | ((unsigned)p[1] << 8)); }
static uint32_t get32(const uint8_t *p) { return (uint32_t)get16(p) | ((uint32_t)get16(p + 2) << 16); }

size_t kmz_i2c_encode_write(uint8_t address, uint8_t reg, const uint8_t *data, size_t length, uint8_t *out)
{
    uint8_t a = (uint8_t)(address << 1);
    size_t n = 0, i;
    uint16_t crc;
    out[n++] = reg;
    for (i = 0; i < length; i++) out[n++] = data[i];
    if (kmz_i2c_register_size(reg) > 1) {
        crc = kmz_crc16(out, n, KMZ_CRC16_INIT);
        out[n++] = (uint8_t)crc;
        out[n++] = (uint8_t)(crc >> 8);
    }
    out[n] = kmz_crc8_smbus(out, n, kmz_crc8_smbus(&a, 1, 0));
    return n + 1;
}

/* The data length of a write whose PEC and CRC-16 check, or -1 */
static long write_length(uint8_t address, const uint8_t *wire, size_t length)
{
    uint8_t a = (uint8_t)(address << 1);
    size_t data_length;
    if (length < 2 || kmz_crc8_smbus(wire, length - 1, kmz_crc8_smbus(&a, 1, 0)) != wire[length - 1]) {
        return -1;
    }
    data_length = length - 2;
    if (kmz_i2c_register_size(wire[0]) > 1) {
        if (data_length < 3 || kmz_crc16(wire, length - 3, KMZ_CRC16_INIT) != get16(wire + length - 3)) {
            return -1;
        }
        data_length -= 2;
    }
    return (long)data_length;
}

long kmz_i2c_decode_write(uint8_t address, const uint8_t *wire, size_t length, uint8_t *reg, uint8_t *data_out)
{
    long n = write_length(address, wire, length);
    if (n < 0) return -1;
    *reg = wire[0];
    memcpy(data_out, wire + 1, (size_t)n);
    return n;
}

size_t kmz_i2c_encode_read_reply(uint8_t address, uint8_t reg, const uint8_t *data, size_t length, uint8_t *out)
{
    uint8_t head[3];
    size_t n = length;
    uint16_t crc;
    memmove(out, data, length); /* data may be out itself */
    if (kmz_i2c_register_size(reg) > 1) {
        crc = kmz_crc16(&reg, 1, KMZ_CRC16_INIT);
        crc = kmz_crc16(data, length, crc);
        out[n++] = (uint8_t)crc;
        out[n++] = (uint8_t)(crc >> 8);
    }
    head[0] = (uint8_t)(address << 1);
    head[1] = reg;
    head[2] = (uint8_t)(((unsigned)address << 1) | 1u);
    out[n] = kmz_crc8_smbus(out, n, kmz_crc8_smbus(head, 3, 0));
    return n + 1;
}

int kmz_i2c_decode_read_reply(uint8_t address, uint8_t reg, const uint8_t *wire, size_t length, size_t data_length)
{
    uint8_t head[3];
    uint16_t crc;
    size_t wide = kmz_i2c_register_size(reg) > 1 ? 2u : 0u;
    if (length != data_length + wide + 1u) return -1;
    head[0] = (uint8_t)(address << 1);
    head[1] = reg;
    head[2] = (uint8_t)(((unsigned)address << 1) | 1u);
    if (kmz_crc8_smbus(wire, length - 1, kmz_crc8_smbus(head, 3, 0)) != wire[length - 1]) return -1;
    if (wide) {
        crc = kmz_crc16(&reg, 1, KMZ_CRC16_INIT);
        if (kmz_crc16(wire, data_length, crc) != get16(wire + data_length)) return -1;
    }
    return 0;
}

/* The FIFO's slots in the board's stream buffer: a u32 counter, then the sample (kmz_i2c.h). */
static uint8_t *fifo_at(const kmz_i2c_target *t, uint16_t i)
{
    uint16_t slot = (uint16_t)((t->fifo_head + i) % t->fifo_slots);
    if (slot < t->fifo_slots_own) return t->board->stream + (size_t)slot * (4u + t->fifo_size);
    return t->fifo_spare + (size_t)(slot - t->fifo_slots_own) * (4u + t->fifo_size);
}

/* A slot for the next sample, past the held ones; it is held once written (fifo_written), so a read served
 * while the sample converts never hands out a half-written one. */
static uint8_t *fifo_push(void *ctx, uint32_t counter, uint16_t size)
{
    kmz_i2c_target *t = (kmz_i2c_target *)ctx;
    uint8_t *slot;
    if (t->fifo_held >= t->fifo_slots || size != t->fifo_size) {
        t->fifo_dropped++;
        return NULL;
    }
    slot = fifo_at(t, t->fifo_held);
    put32(slot, counter);
    return slot + 4;
}

static void fifo_written(void *ctx)
{
    kmz_i2c_target *t = (kmz_i2c_target *)ctx;
    t->fifo_held++;
    t->fifo_taken++;
}

/* Held samples: none once a serial stream has taken the buffer (board->stream_sink is no longer ours). */
static uint16_t fifo_held(const kmz_i2c_target *t)
{
    return t->board->stream_sink == fifo_push ? t->fifo_held : 0u;
}

void kmz_i2c_init(kmz_i2c_target *target, kmz_board *board, uint8_t address)
{
    uint8_t stored = 0xFF;
    memset(target, 0, sizeof *target);
    target->board = board;
    if (board->hal.nvm.read(board->hal.nvm.ctx, KMZ_STORAGE_SETTINGS(&board->hal.nvm), &stored, 1)) stored = 0xFF;
    target->address = stored >= 0x08 && stored <= 0x77 ? stored : address; /* a changed address survives resets */
    target->meas_mask = 3;
    target->meas_averaging = 1;
    target->seq_repeat = 1;
    target->accel_averaging = 1;
    if (board->stream_sink == fifo_push) board->stream_sink = NULL; /* the FIFO is emptied */
}

static uint16_t run(kmz_i2c_target *t, uint8_t type, const uint8_t *payload, uint16_t length, uint8_t *reply)
{
    uint8_t error;
    uint16_t detail, n;
    t->has_error = 0;
    n = kmz_board_execute(t->board, type, payload, length, reply, &error, &detail);
    if (error) {
        t->has_error = 1;
        t->error_code = error;
        t->error_type = type;
        t->error_detail = detail;
        return 0;
    }
    if (t->board->reset_pending) {
        kmz_board_power_up(t->board);
    }
    return n;
}

static void store_levels(kmz_i2c_target *t, uint8_t mask, uint8_t polarity, uint8_t clipped, const uint8_t *sums,
                         uint16_t averaging)
{
    int row = polarity == 1 ? 0 : 1, i, k = 0;
    for (i = 0; i < 3; i++) {
        if (mask & (1u << i)) { t->levels[row][i] = (int32_t)get32(sums + 4 * k); k++; }
    }
    t->level_polarity = polarity;
    t->level_clipped = clipped;
    t->level_averaging = averaging;
}

/* req: 4 zero bytes; reply: READ_RAW's 17 bytes at most (a sequence answers into board->stream); both the
 * write's, so one frame holds them */
static int control(kmz_i2c_target *t, uint8_t bits, uint8_t *req, uint8_t *reply)
{
    uint16_t n, i, k, rep;
    if (bits == 0 || (bits & (bits - 1u))) {
        t->has_error = 1; t->error_code = 3; t->error_type = 0; t->error_detail = bits;
        return 0;
    }
    switch (bits) {
    case 0x01: case 0x02:
        req[0] = bits == 0x01 ? 1 : 2;
        run(t, 0x03, req, 1, reply);
        break;
    case 0x04:
        t->data_ready = 0;
        req[0] = t->meas_mask; put16(req + 1, t->meas_averaging);
        n = run(t, 0x05, req, 3, reply);
        if (n && !t->board->reset_flag) {
            store_levels(t, reply[0], reply[3], reply[4], reply + 5, get16(reply + 1));
            t->data_ready = 1;
        }
        break;
    case 0x08:
        t->data_ready = 0;
        put16(t->seq_request, t->seq_repeat); t->seq_request[2] = t->seq_count; /* the steps follow in place */
        t->result_length = 0;
        n = run(t, 0x08, t->seq_request, (uint16_t)(3u + 4u * t->seq_count), t->board->stream);
        if (n) {
            const uint8_t *res = t->board->stream;
            uint8_t per = res[2];
            t->result_length = n;
            t->result_starts = t->board->stream_starts;
            k = (uint16_t)(3u + per);
            for (rep = 0; rep < get16(res); rep++) {
                for (i = 0; i < per; i++) {
                    uint8_t mask = res[3 + i], bits_set = 0, s, sample_step = 0;
                    uint16_t averaging = 1;
                    for (s = 0; s < 3; s++) bits_set = (uint8_t)(bits_set + (((unsigned)mask >> s) & 1u));
                    for (s = 0; s < t->seq_count; s++) {
                        if (t->seq_request[3 + 4 * s] == 3) {
                            if (sample_step == i) { averaging = get16(t->seq_request + 3 + 4 * s + 2); break; }
                            sample_step++;
                        }
                    }
                    store_levels(t, mask, res[k], res[k + 1], res + k + 2, averaging);
                    k = (uint16_t)(k + 2u + 4u * bits_set);
                }
            }
            t->data_ready = 1;
        }
        break;
    case 0x10:
        run(t, 0x11, req, 0, reply);
        kmz_i2c_init(t, t->board, t->address);
        break;
    case 0x20:
        t->board->reset_flag = 0;
        break;
    case 0x40:
        if (t->board->streaming) { run(t, 0x09, t->fifo_config, 8, reply); break; } /* refused: STREAMING */
        t->fifo_head = 0; t->fifo_held = 0; t->fifo_dropped = 0; t->fifo_taken = 0; t->fifo_slots = 0;
        t->board->stream_sink = fifo_push; /* before the start: the first sample may fall due at once */
        t->board->stream_sink_done = fifo_written;
        t->board->stream_sink_ctx = t;
        n = run(t, 0x09, t->fifo_config, 8, reply);
        if (n) {
            uint16_t spare = 0;
            const kmz_hal *hal = &t->board->hal;
            t->fifo_size = get16(reply);
            t->fifo_spare = hal->stream_spare ? hal->stream_spare(hal->ctx, &spare) : NULL;
            t->fifo_slots_own = (uint16_t)(KMZ_FRAME_BUFFER_SIZE / (4u + t->fifo_size));
            t->fifo_slots = (uint16_t)(t->fifo_slots_own + (t->fifo_spare ? spare / (4u + t->fifo_size) : 0u));
        } else {
            t->board->stream_sink = NULL;
        }
        break;
    default: /* 0x80 */
        run(t, 0x0A, req, 0, reply);
        break;
    }
    return 0;
}

int kmz_i2c_write(kmz_i2c_target *t, const uint8_t *wire, size_t length)
{
    uint8_t reg, reply[20], req[8] = {0}; /* the replies of DAC and CAL_ writes: 5 bytes, CONTROL's 17 */
    long n = write_length(t->address, wire, length);
    const uint8_t *data = wire + 1; /* read where it arrived: no copy on the stack */
    uint8_t size;
    if (n < 0) return -1;
    reg = wire[0];
    size = kmz_i2c_register_size(reg);
    if (size == 0 || (reg != R_CAL_WRITE && (size_t)n != size)) return -1;
    switch (reg) {
    case R_CONTROL: return control(t, data[0], req, reply);
    case R_MEAS_CONFIG: t->meas_mask = data[0]; t->meas_averaging = get16(data + 1); return 0;
    case R_SEQ_CONFIG: t->seq_repeat = get16(data); t->seq_count = data[2] > 16 ? 16 : data[2]; return 0;
    case R_SEQ_STEPS_0: case R_SEQ_STEPS_1: case R_SEQ_STEPS_2: case R_SEQ_STEPS_3:
        memcpy(t->seq_request + 3 + 16 * (reg - R_SEQ_STEPS_0), data, 16); return 0;
    case R_RESULT_PAGE: t->result_page = data[0]; return 0;
    case R_DAC_X: case R_DAC_Y: case R_DAC_Z:
        req[0] = (uint8_t)(reg - R_DAC_X); memcpy(req + 1, data, 4); run(t, 0x04, req, 5, reply); return 0;
    case R_ACCEL_AVERAGING: t->accel_averaging = get16(data); return 0;
    case R_FIFO_CONFIG: memcpy(t->fifo_config, data, 8); return 0;
    case R_FIFO_POP: {
        uint32_t first = get32(data);
        uint8_t count = data[4];
        while (count && fifo_held(t) && get32(fifo_at(t, 0)) == first) {
            t->fifo_head = (uint16_t)((t->fifo_head + 1u) % t->fifo_slots);
            t->fifo_held--; first++; count--;
        }
        return 0;
    }
    case R_CAL_POINTER: t->cal_pointer = get16(data); return 0;
    case R_CAL_WRITE:
        if (n < 2) return -1;
        run(t, 0x0E, data, (uint16_t)n, reply); return 0;
    case R_CAL_COMMAND:
        if (data[0] == 1) run(t, 0x0D, data + 1, 6, reply);
        else if (data[0] == 2) run(t, 0x0F, req, 0, reply);
        else if (data[0] == 3) run(t, 0x10, req, 0, reply);
        else { t->has_error = 1; t->error_code = 3; t->error_type = 0; t->error_detail = data[0]; }
        return 0;
    case R_ADDRESS: /* stored, and used from the next reset on (PROTOCOL.md 7.1) */
        if (data[1] != 0xA5u || data[0] < 0x08 || data[0] > 0x77) {
            t->has_error = 1; t->error_code = 3; t->error_type = 0; t->error_detail = data[0];
            return 0;
        }
        { /* its own page, so no power cut while it is written touches anything else */
            const kmz_nvm *nvm = &t->board->hal.nvm;
            uint8_t word[KMZ_MAX_WORD];
            memset(word, 0xFF, sizeof word);
            word[0] = data[0];
            if (kmz_storage_erase(nvm, KMZ_STORAGE_SETTINGS(nvm), nvm->page_size) ||
                nvm->program(nvm->ctx, KMZ_STORAGE_SETTINGS(nvm), word, nvm->word_size)) {
                t->has_error = 1; t->error_code = 8; t->error_type = 0; t->error_detail = 0;
            }
        }
        return 0;
    default:
        return -1; /* read-only */
    }
}

/* The last sequence's result, while no stream has taken the buffer it is in since */
static uint16_t result_length(const kmz_i2c_target *t)
{
    return t->result_starts == t->board->stream_starts ? t->result_length : 0u;
}

long kmz_i2c_read(kmz_i2c_target *t, uint8_t reg, uint8_t *out, size_t size)
{
    uint8_t *data = out, req[4] = {0, 0, 0, 0}; /* built where it is sent from: no register-sized copy on the stack */
    uint8_t length = kmz_i2c_register_size(reg), status;
    uint16_t n, i;
    if (length == 0 || size < KMZ_I2C_READ_BUFFER) return -1;
    memset(data, 0, length);
    switch (reg) {
    case R_WHO_AM_I: data[0] = KMZ_I2C_WHO_AM_I; break;
    case R_PROTOCOL_VERSION: data[0] = t->board->version; break; /* what INFO_0's IDENTIFY says (a v2-only build: 2) */
    case R_INFO_0: case R_INFO_1: case R_INFO_2: {
        uint8_t reset = t->board->reset_flag;
        kmz_board_execute(t->board, 0x02, req, 0, out, &status, &n);
        t->board->reset_flag = reset; /* reading identification does not acknowledge a reset: ACK_RESET does */
        memmove(data, out + 25 * (reg - R_INFO_0), length);
        break;
    }
    case R_STATUS:
        status = 0;
        if (t->data_ready) status |= 0x02;
        if (t->board->reset_flag) status |= 0x04;
        if (t->has_error) status |= 0x08;
        if (t->fifo_dropped) status |= 0x10;
        if (kmz_board_memory_busy(t->board)) status |= 0x01; /* slow memory still writes (PROTOCOL.md 6, 7.4) */
        if (kmz_board_cal_valid(t->board)) status |= 0x20; /* what the memory holds, a commit still on its way or not */
        if (t->board->streaming) status |= 0x40;
        data[0] = status;
        break;
    case R_ERROR:
        if (t->has_error) { data[0] = t->error_code; data[1] = t->error_type; put16(data + 2, t->error_detail); }
        break;
    case R_MEAS_CONFIG: data[0] = t->meas_mask; put16(data + 1, t->meas_averaging); break;
    case R_STATE: kmz_board_execute(t->board, 0x12, req, 0, data, &status, &n); break;
    case R_SEQ_CONFIG: put16(data, t->seq_repeat); data[2] = t->seq_count; break;
    case R_SEQ_STEPS_0: case R_SEQ_STEPS_1: case R_SEQ_STEPS_2: case R_SEQ_STEPS_3:
        memcpy(data, t->seq_request + 3 + 16 * (reg - R_SEQ_STEPS_0), 16); break;
    case R_RESULT_LENGTH: put16(data, result_length(t)); break;
    case R_RESULT_PAGE: data[0] = t->result_page; break;
    case R_RESULT_DATA:
        for (i = 0; i < KMZ_I2C_MAX_DATA; i++) {
            uint32_t at = (uint32_t)t->result_page * KMZ_I2C_MAX_DATA + i;
            data[i] = at < result_length(t) ? t->board->stream[at] : 0;
        }
        break;
    case R_LEVELS:
        for (i = 0; i < 3; i++) { put32(data + 4 * i, (uint32_t)t->levels[0][i]); put32(data + 12 + 4 * i, (uint32_t)t->levels[1][i]); }
        data[24] = t->level_polarity; data[25] = t->level_clipped; put16(data + 26, t->level_averaging);
        break;
    case R_DAC_X: case R_DAC_Y: case R_DAC_Z: put32(data, (uint32_t)t->board->dac[reg - R_DAC_X]); break;
    case R_TEMPERATURE: kmz_board_execute(t->board, 0x06, req, 0, data, &status, &n); break;
    case R_ACCEL:
        put16(req, t->accel_averaging);
        kmz_board_execute(t->board, 0x07, req, 2, data, &status, &n);
        if (status) return -1; /* no accelerometer: NACK */
        break;
    case R_ACCEL_AVERAGING: put16(data, t->accel_averaging); break;
    case R_FIFO_CONFIG: memcpy(data, t->fifo_config, 8); break;
    case R_FIFO_STATUS:
        kmz_board_poll(t->board);
        put16(data, fifo_held(t)); put16(data + 2, t->fifo_size);
        put32(data + 4, fifo_held(t) ? get32(fifo_at(t, 0)) : t->board->stream_counter);
        /* dropped since start: the FIFO's overflows and the periods a board that fell behind skipped (its counter
         * runs on for both, PROTOCOL.md 4.9), as the serial dropped_total counts them */
        put32(data + 8, t->board->stream_dropped); put32(data + 12, t->fifo_taken);
        break;
    case R_FIFO_DATA: {
        uint16_t fit = t->fifo_size ? (uint16_t)((KMZ_I2C_MAX_DATA - 5u) / t->fifo_size) : 0, take;
        kmz_board_poll(t->board);
        take = fifo_held(t) < fit ? fifo_held(t) : fit;
        put32(data, take ? get32(fifo_at(t, 0)) : 0);
        for (i = 0; i < take; i++) { /* consecutive counters only: a gap (samples dropped) starts the next read */
            if (get32(fifo_at(t, i)) != get32(fifo_at(t, 0)) + i) break;
            memcpy(data + 5 + i * t->fifo_size, fifo_at(t, i) + 4, t->fifo_size);
        }
        data[4] = (uint8_t)i;
        break;
    }
    case R_CAL_INFO: kmz_board_execute(t->board, 0x0B, req, 0, data, &status, &n); break;
    case R_CAL_POINTER: put16(data, t->cal_pointer); break;
    case R_CAL_DATA: {
        kmz_board_execute(t->board, 0x0B, req, 0, out, &status, &n);
        if (out[0]) {
            uint16_t have = get16(out + 6), len;
            len = t->cal_pointer < have ? (uint16_t)(have - t->cal_pointer) : 0;
            if (len > 24) len = 24;
            memset(out, 0, length);
            if (len) {
                put16(req, t->cal_pointer); put16(req + 2, len);
                kmz_board_execute(t->board, 0x0C, req, 4, out, &status, &n); /* u16 offset, then the bytes */
                memmove(out, out + 2, len);
                memset(out + len, 0, (size_t)(length - len));
                if (status) memset(out, 0, length);
            }
        } else {
            memset(out, 0, length);
        }
        break;
    }
    default:
        return -1; /* write-only or unknown */
    }
    return (long)kmz_i2c_encode_read_reply(t->address, reg, data, length, out);
}
