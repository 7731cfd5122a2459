/* The command dispatcher: every request of PROTOCOL.md 4, answered over the HAL.
 * Requests are unstuffed where they arrived (the receiver's buffer), replies and stream frames are
 * built and stuffed where they will be sent from: no frame-sized buffer on the stack. */
#include <string.h>

#include "kmz_board.h"
#include "kmz_ids.h"

/* Message types and error codes are declared once, in firmware_protocol/messages.py (kmz_ids.h is generated). */
enum {
#define KMZ_TYPE_ENUM(name, code) T_##name = code,
    KMZ_MESSAGE_TYPES(KMZ_TYPE_ENUM)
#undef KMZ_TYPE_ENUM
    T_END_OF_TYPES
};
enum {
#define KMZ_ERROR_ENUM(name, code) E_##name = code,
    KMZ_ERROR_CODES(KMZ_ERROR_ENUM)
#undef KMZ_ERROR_ENUM
    E_END_OF_CODES
};
#define FLAG_RESET 0x01u
#define FLAG_STREAMING 0x02u
#define FLAG_CAL_VALID 0x04u
#define STREAM_FLIP 0x01u
#define STREAM_HEAD 12u
#define FLUSH_US 20000u
#define CATCH_UP_US 100000u
#define REPLY_WAIT_US 200000u /* how long a reply may wait for room in the transmit queue */
/* the largest calibration chunk: PROTOCOL.md's 512, or what a payload of this build holds */
#define CAL_CHUNK (KMZ_MAX_PAYLOAD - 2u < 512u ? KMZ_MAX_PAYLOAD - 2u : 512u)
#define PAYLOAD(buffer) ((buffer) + KMZ_FRAME_PAYLOAD_AT)
#define NVM_OK(call) do { if ((call) != 0) { *error = E_STORAGE_ERROR; return 0; } } while (0)

static void put16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static void put32(uint8_t *p, uint32_t v) { put16(p, (uint16_t)v); put16(p + 2, (uint16_t)(v >> 16)); }
static void putf(uint8_t *p, float f)
{
    uint32_t v = 0;
    memcpy(&v, &f, sizeof f < 4u ? sizeof f : 4u); /* IEEE-754 binary32 on every target this builds for */
    put32(p, v);
}
static uint16_t get16(const uint8_t *p) { return (uint16_t)((unsigned)p[0] | ((unsigned)p[1] << 8)); }
static uint32_t get32(const uint8_t *p) { return (uint32_t)get16(p) | ((uint32_t)get16(p + 2) << 16); }
static uint16_t bits3(uint8_t mask) { return (uint16_t)((mask & 1u) + ((mask >> 1) & 1u) + ((mask >> 2) & 1u)); }

static uint8_t flags(const kmz_board *b)
{
    uint8_t f = 0;
    if (b->reset_flag) f |= FLAG_RESET;
    if (b->streaming) f |= FLAG_STREAMING;
    if (b->active.valid) f |= FLAG_CAL_VALID;
    return f;
}

void kmz_board_power_up(kmz_board *b)
{
    if (kmz_storage_boot(&b->hal.nvm, &b->boot_counter)) b->boot_counter = 0; /* 0: the memory failed */
    if (kmz_storage_active(&b->hal.nvm, &b->active)) b->active.valid = 0;
    b->polarity = 1;
    b->hal.flip_pulse(b->hal.ctx, 1);
    b->hal.delay_us(b->hal.ctx, b->cfg.flip_settle_us);
    memset(b->dac, 0, sizeof b->dac);
    b->hal.write_dac(b->hal.ctx, 0, 0); b->hal.write_dac(b->hal.ctx, 1, 0); b->hal.write_dac(b->hal.ctx, 2, 0);
    b->reset_flag = 1;
    b->reset_pending = 0;
    b->version = KMZ_PROTOCOL_MIN; /* until a request says otherwise (the I2C front end never does) */
    b->have_last = 0;
    b->reply_length = 0;
    b->streaming = 0;
    b->stream_waiting = 0;
    b->cal_writing = 0;
    kmz_receiver_init(&b->rx);
}

void kmz_board_init(kmz_board *board, const kmz_hal *hal, const kmz_board_config *config)
{
    memset(board, 0, sizeof *board);
    board->hal = *hal;
    board->cfg = *config;
    kmz_board_power_up(board);
}

/* The reply in b->reply: a reply must go, so it waits (bounded) for room; the UART drains by itself. */
static void send_reply(kmz_board *b)
{
    uint32_t since = b->hal.now_us(b->hal.ctx);
    while (b->hal.send(b->hal.ctx, b->reply, b->reply_length, KMZ_SEND_REPLY) != 0) {
        if ((uint32_t)(b->hal.now_us(b->hal.ctx) - since) > REPLY_WAIT_US) return; /* the host retries */
    }
}

static uint32_t max_averaging(const kmz_board *b)
{
    uint32_t m = b->cfg.adc_bits <= 16u ? 0xFFFFu : (uint32_t)1 << (32u - b->cfg.adc_bits);
    return m > 0xFFFFu ? 0xFFFFu : m;
}

uint32_t kmz_board_min_period_us(const kmz_board *b, uint8_t mask, uint8_t stream_flags, uint16_t averaging)
{
    uint32_t conversions = (uint32_t)bits3(mask) * (uint32_t)averaging * b->cfg.conversion_time_us, line = 0;
    uint32_t size = 4u * bits3(mask) * ((stream_flags & STREAM_FLIP) ? 2u : 1u) + 2u;
    if (stream_flags & STREAM_FLIP) conversions = 2u * (conversions + b->cfg.flip_settle_us);
    if (b->cfg.baud) line = (size * 10u * 1000000u + b->cfg.baud - 1u) / b->cfg.baud; /* 8N1: 10 bits a byte */
    conversions = conversions > line ? conversions : line;
    return conversions ? conversions : 1u;
}

/* PROTOCOL.md 4: an axes mask is BAD_ARGUMENT (empty, bits above 2) before NOT_FITTED; detail: the mask */
static int axes_ok(const kmz_board *b, uint8_t mask, uint8_t *error, uint16_t *detail)
{
    if (mask == 0 || (mask & ~7u)) { *error = E_BAD_ARGUMENT; *detail = mask; return 0; }
    if (mask & ~b->cfg.axes_mask) { *error = E_NOT_FITTED; *detail = mask; return 0; }
    return 1;
}

#define FEATURE_TEMPERATURE 0x02u
#define FEATURE_CAL_STORAGE 0x04u

static void stop_stream(kmz_board *b);

static int32_t convert_sum(kmz_board *b, uint8_t axis, uint16_t count, uint8_t *clipped)
{
    int32_t sum = 0, code, top = (int32_t)(((uint32_t)1 << (b->cfg.adc_bits - 1u)) - 1u);
    uint16_t i;
    for (i = 0; i < count; i++) {
        code = b->hal.read_adc(b->hal.ctx, axis);
        if (code >= top || code <= -top - 1) *clipped = (uint8_t)(*clipped | (1u << axis));
        sum += code;
    }
    return sum;
}

static void do_flip(kmz_board *b, uint8_t polarity)
{
    b->polarity = polarity;
    b->hal.flip_pulse(b->hal.ctx, polarity);
    b->hal.delay_us(b->hal.ctx, b->cfg.flip_settle_us);
}

/* --- calibration records, by whole words --------------------------------------------------- */
static uint32_t record_address(const kmz_board *b, uint8_t slot)
{
    return KMZ_STORAGE_SLOT(&b->hal.nvm, slot) + KMZ_SLOT_HEADER_SIZE;
}

/* Append bytes to the record being written: whole words go to the memory, a partial word waits. */
static int cal_append(kmz_board *b, const uint8_t *data, uint16_t length)
{
    const kmz_nvm *nvm = &b->hal.nvm;
    uint8_t w = nvm->word_size;
    uint32_t at = record_address(b, b->cal_slot) + b->cal_written - b->cal_tail_used;
    uint16_t k;
    while (length) {
        if (b->cal_tail_used || length < w) {
            b->cal_tail[b->cal_tail_used++] = *data++;
            length--;
            if (b->cal_tail_used == w) {
                if (nvm->program(nvm->ctx, at, b->cal_tail, w)) return -1;
                at += w;
                b->cal_tail_used = 0;
            }
        } else {
            k = (uint16_t)(length - length % w);
            if (nvm->program(nvm->ctx, at, data, k)) return -1;
            at += k; data += k; length = (uint16_t)(length - k);
        }
    }
    return 0;
}

/* A resent chunk: already written (or waiting in the tail); 1 when it is what is there. */
static int cal_same(kmz_board *b, uint16_t offset, const uint8_t *data, uint16_t length, uint8_t *error)
{
    uint16_t i, programmed = (uint16_t)(b->cal_written - b->cal_tail_used);
    uint8_t byte;
    for (i = 0; i < length; i++) {
        uint16_t at = (uint16_t)(offset + i);
        if (at < programmed) {
            if (b->hal.nvm.read(b->hal.nvm.ctx, record_address(b, b->cal_slot) + at, &byte, 1)) {
                *error = E_STORAGE_ERROR;
                return 0;
            }
        } else {
            byte = b->cal_tail[at - programmed];
        }
        if (byte != data[i]) return 0;
    }
    return 1;
}

/* One request: fills reply (payload) and returns its length, or sets *error. */
uint16_t kmz_board_execute(kmz_board *b, uint8_t type, const uint8_t *p, uint16_t n, uint8_t *r, uint8_t *error,
                           uint16_t *detail)
{
    uint16_t i, k, avg;
    uint8_t mask, clipped = 0;
    const kmz_nvm *nvm = &b->hal.nvm;
    *error = 0;
    *detail = 0;
    if (type >= T_CAL_INFO && type <= T_CAL_ERASE && !(b->cfg.features & FEATURE_CAL_STORAGE)) {
        static const uint8_t cal_lengths[] = {0, 4, 6, 0xFF, 0, 0}; /* 0xFF: CAL_WRITE_DATA, 2..2 + chunk */
        uint8_t want = cal_lengths[type - T_CAL_INFO];
        if (want == 0xFF ? (n < 2 || n > 2u + CAL_CHUNK) : n != want) { *error = E_BAD_LENGTH; return 0; }
        *error = E_NOT_FITTED;
        return 0;
    }
    if (type >= T_CAL_INFO && type <= T_CAL_ERASE && nvm->busy && nvm->busy(nvm->ctx)) {
        *error = E_BUSY; /* every CAL_ request, CAL_INFO included: not executed, resent (PROTOCOL.md 6) */
        return 0;
    }
    switch (type) {
    case T_PING:
        if (n > 64) { *error = E_BAD_LENGTH; return 0; }
        memcpy(r, p, n);
        return n;
    case T_IDENTIFY:
        if (n) { *error = E_BAD_LENGTH; return 0; }
        r[0] = b->version; r[1] = b->cfg.firmware[0]; r[2] = b->cfg.firmware[1]; r[3] = b->cfg.firmware[2];
        memset(r + 4, 0, 16);
        memcpy(r + 4, b->cfg.serial_number, strlen(b->cfg.serial_number) > 16 ? 16 : strlen(b->cfg.serial_number));
        put32(r + 20, b->boot_counter);
        r[24] = b->cfg.axes_mask; r[25] = b->cfg.features; r[26] = b->cfg.adc_bits; r[27] = b->cfg.dac_bits;
        putf(r + 28, b->cfg.adc_full_scale_v); putf(r + 32, b->cfg.preamp_gain); putf(r + 36, b->cfg.sensor_supply_v);
        putf(r + 40, b->cfg.dac_full_scale_ma);
        putf(r + 44, b->cfg.coil_field_factor[0]); putf(r + 48, b->cfg.coil_field_factor[1]);
        putf(r + 52, b->cfg.coil_field_factor[2]); putf(r + 56, b->cfg.flip_current_a);
        put32(r + 60, b->cfg.conversion_time_us); put32(r + 64, b->cfg.flip_settle_us);
        put16(r + 68, KMZ_MAX_PAYLOAD); put16(r + 70, (uint16_t)max_averaging(b)); put16(r + 72, KMZ_STORAGE_CAPACITY(&b->hal.nvm));
        b->reset_flag = 0;
        return 74;
    case T_FLIP:
        if (n != 1) { *error = E_BAD_LENGTH; return 0; }
        if (b->streaming) { *error = E_STREAMING; return 0; }
        if (p[0] != 1 && p[0] != 2) { *error = E_BAD_ARGUMENT; *detail = p[0]; return 0; }
        do_flip(b, p[0]);
        r[0] = p[0];
        return 1;
    case T_SET_COMPENSATION: {
        int32_t code, half = (int32_t)((uint32_t)1 << (b->cfg.dac_bits - 1u));
        if (n != 5) { *error = E_BAD_LENGTH; return 0; }
        if (p[0] > 2) { *error = E_BAD_ARGUMENT; *detail = p[0]; return 0; }
        if (!(b->cfg.axes_mask & (1u << p[0]))) { *error = E_NOT_FITTED; *detail = p[0]; return 0; }
        code = (int32_t)get32(p + 1);
        if (code < -half || code >= half) { *error = E_BAD_ARGUMENT; return 0; }
        b->dac[p[0]] = code;
        b->hal.write_dac(b->hal.ctx, p[0], code);
        memcpy(r, p, 5);
        return 5;
    }
    case T_READ_RAW:
        if (n != 3) { *error = E_BAD_LENGTH; return 0; }
        if (b->streaming) { *error = E_STREAMING; return 0; }
        mask = p[0];
        avg = get16(p + 1);
        if (!axes_ok(b, mask, error, detail)) return 0;
        if (avg < 1 || avg > max_averaging(b)) { *error = E_BAD_ARGUMENT; *detail = (uint16_t)max_averaging(b); return 0; }
        r[0] = mask; put16(r + 1, avg); r[3] = b->polarity;
        k = 5;
        for (i = 0; i < 3; i++) {
            if (mask & (1u << i)) { put32(r + k, (uint32_t)convert_sum(b, (uint8_t)i, avg, &clipped)); k += 4; }
        }
        r[4] = clipped;
        return k;
    case T_READ_TEMPERATURE:
        if (n) { *error = E_BAD_LENGTH; return 0; }
        if (!(b->cfg.features & FEATURE_TEMPERATURE)) { *error = E_NOT_FITTED; return 0; }
        put32(r, (uint32_t)b->hal.temperature_mdeg_c(b->hal.ctx));
        return 4;
    case T_READ_ACCEL: { /* the mean of `averaging` readings, 1..1024 (PROTOCOL.md 4.7) */
        int32_t a[3];
        int64_t total[3] = {0, 0, 0};
        if (n != 2) { *error = E_BAD_LENGTH; return 0; }
        if (b->hal.accel_ug(b->hal.ctx, a) != 0) { *error = E_NOT_FITTED; return 0; }
        avg = get16(p);
        if (avg < 1 || avg > 1024) { *error = E_BAD_ARGUMENT; *detail = 1024; return 0; }
        for (i = 0; i < avg; i++) {
            if (i && b->hal.accel_ug(b->hal.ctx, a) != 0) { *error = E_NOT_FITTED; return 0; }
            total[0] += a[0]; total[1] += a[1]; total[2] += a[2];
        }
        for (i = 0; i < 3; i++) {
            int64_t q = total[i] >= 0 ? (total[i] + avg / 2) / avg : -((-total[i] + avg / 2) / avg);
            put32(r + 4u * i, (uint32_t)(int32_t)q);
        }
        return 12;
    }
    case T_RUN_SEQUENCE: {
        uint16_t repeat, rep, size = 3, count;
        uint8_t steps, s, masks = 0;
        if (n < 3) { *error = E_BAD_LENGTH; return 0; }
        repeat = get16(p);
        steps = p[2];
        if (n != 3u + 4u * steps) { *error = E_BAD_LENGTH; return 0; }
        if (b->streaming) { *error = E_STREAMING; return 0; }
        if (repeat < 1 || steps < 1 || steps > 16) { *error = E_BAD_ARGUMENT; return 0; }
        for (s = 0; s < steps; s++) {
            const uint8_t *st = p + 3 + 4 * s;
            if (st[0] == 1) { if (st[1] != 1 && st[1] != 2) { *error = E_BAD_ARGUMENT; *detail = st[1]; return 0; } }
            else if (st[0] == 3) {
                if (!axes_ok(b, st[1], error, detail)) return 0;
                count = get16(st + 2);
                if (count < 1 || count > max_averaging(b)) {
                    *error = E_BAD_ARGUMENT; *detail = (uint16_t)max_averaging(b); return 0;
                }
                r[3 + masks++] = st[1];
            } else if (st[0] != 2) { *error = E_BAD_ARGUMENT; *detail = st[0]; return 0; }
        }
        size = (uint16_t)(3u + masks);
        for (s = 0; s < steps; s++) {
            const uint8_t *st = p + 3 + 4 * s;
            if (st[0] == 3) {
                uint16_t bits = 0;
                bits = bits3(st[1]);
                if ((uint32_t)size + (uint32_t)repeat * (2u + 4u * bits) > KMZ_MAX_PAYLOAD) {
                    *error = E_PAYLOAD_TOO_LARGE; *detail = KMZ_MAX_PAYLOAD; return 0;
                }
                size = (uint16_t)(size + repeat * (2u + 4u * bits));
            }
        }
        put16(r, repeat); r[2] = masks;
        k = (uint16_t)(3u + masks);
        for (rep = 0; rep < repeat; rep++) {
            for (s = 0; s < steps; s++) {
                const uint8_t *st = p + 3 + 4 * s;
                if (st[0] == 1) do_flip(b, st[1]);
                else if (st[0] == 2) b->hal.delay_us(b->hal.ctx, get16(st + 2));
                else {
                    clipped = 0;
                    r[k] = b->polarity;
                    k = (uint16_t)(k + 2u);
                    for (i = 0; i < 3; i++) {
                        if (st[1] & (1u << i)) {
                            put32(r + k, (uint32_t)convert_sum(b, (uint8_t)i, get16(st + 2), &clipped));
                            k = (uint16_t)(k + 4u);
                        }
                    }
                    /* the clipped mask sits after the polarity of this sample */
                    {
                        uint16_t bits = 0;
                        bits = bits3(st[1]);
                        r[k - 4u * bits - 1u] = clipped;
                    }
                }
            }
        }
        return k;
    }
        case T_STREAM_START: {
        uint32_t minimum;
        if (n != 8) { *error = E_BAD_LENGTH; return 0; }
        if (b->streaming) { *error = E_STREAMING; return 0; }
        if (!axes_ok(b, p[0], error, detail)) return 0;
        if (p[1] & ~STREAM_FLIP) { *error = E_BAD_ARGUMENT; *detail = p[1]; return 0; }
        avg = get16(p + 2);
        if (avg < 1 || avg > max_averaging(b)) { *error = E_BAD_ARGUMENT; *detail = (uint16_t)max_averaging(b); return 0; }
        minimum = kmz_board_min_period_us(b, p[0], p[1], avg);
        b->stream_mask = p[0]; b->stream_flags = p[1]; b->stream_averaging = avg;
        b->stream_period_us = get32(p + 4) > minimum ? get32(p + 4) : minimum;
        b->stream_next_us = b->hal.now_us(b->hal.ctx) + b->stream_period_us;
        b->stream_counter = b->stream_sent = b->stream_dropped = 0;
        b->stream_count = 0; b->stream_frame_seq = 0; b->stream_waiting = 0;
        b->stream_version = b->version;
        b->stream_size = (uint16_t)(4u * bits3(p[0]) * ((p[1] & STREAM_FLIP) ? 2u : 1u) + 2u);
        b->stream_per_frame = (uint16_t)((KMZ_MAX_PAYLOAD - STREAM_HEAD) / b->stream_size);
        b->streaming = 1;
        put16(r, b->stream_size); put16(r + 2, b->stream_per_frame);
        put32(r + 4, b->stream_period_us);
        return 8;
    }
    case T_STREAM_STOP: /* the same over serial and I2C: the partial frame goes out, the stream ends */
        if (n) { *error = E_BAD_LENGTH; return 0; }
        if (!b->streaming) { put32(r, 0); put32(r + 4, 0); return 8; }
        stop_stream(b);
        put32(r, b->stream_sent); put32(r + 4, b->stream_dropped);
        return 8;
    case T_CAL_INFO:
        if (n) { *error = E_BAD_LENGTH; return 0; }
        r[0] = (uint8_t)b->active.valid; r[1] = b->active.valid ? b->active.slot : 0xFF;
        put32(r + 2, b->active.valid ? b->active.generation : 0); put16(r + 6, b->active.valid ? b->active.length : 0);
        put16(r + 8, b->active.valid ? b->active.record_crc : 0); put16(r + 10, b->active.valid ? b->active.format : 0);
        put16(r + 12, KMZ_STORAGE_CAPACITY(nvm));
        return 14;
    case T_CAL_READ: {
        uint16_t off, len;
        if (n != 4) { *error = E_BAD_LENGTH; return 0; }
        if (!b->active.valid) { *error = E_NO_CALIBRATION; return 0; }
        off = get16(p); len = get16(p + 2);
        if (len > CAL_CHUNK || (uint32_t)off + len > b->active.length) {
            *error = E_BAD_ARGUMENT; *detail = b->active.length; return 0;
        }
        put16(r, off);
        NVM_OK(nvm->read(nvm->ctx, record_address(b, b->active.slot) + off, r + 2, len));
        return (uint16_t)(2u + len);
    }
    case T_CAL_WRITE_BEGIN:
        if (n != 6) { *error = E_BAD_LENGTH; return 0; }
        if (b->streaming) { *error = E_STREAMING; return 0; }
        if (get16(p) < 1 || get16(p) > KMZ_STORAGE_CAPACITY(nvm)) {
            *error = E_BAD_ARGUMENT; *detail = KMZ_STORAGE_CAPACITY(nvm); return 0;
        }
        b->cal_writing = 0;
        b->cal_slot = b->active.valid ? (uint8_t)(1u - b->active.slot) : 0u;
        /* rewritable memory needs only the header made invalid; flash needs every word erased */
        NVM_OK(kmz_storage_erase(nvm, KMZ_STORAGE_SLOT(nvm, b->cal_slot), nvm->rewritable ? 1u : nvm->slot_size));
        b->cal_length = get16(p); b->cal_crc = get16(p + 2); b->cal_format = get16(p + 4);
        b->cal_written = 0; b->cal_last_offset = 0; b->cal_tail_used = 0;
        b->cal_writing = 1;
        return 0;
    case T_CAL_WRITE_DATA: {
        uint16_t off, len;
        if (n < 2 || n > 2u + CAL_CHUNK) { *error = E_BAD_LENGTH; *detail = CAL_CHUNK; return 0; }
        if (!b->cal_writing) { *error = E_WRITE_SEQUENCE; return 0; }
        off = get16(p); len = (uint16_t)(n - 2u);
        if (off == b->cal_written) {
            if ((uint32_t)off + len > b->cal_length) { *error = E_BAD_ARGUMENT; *detail = b->cal_length; return 0; }
            if (cal_append(b, p + 2, len)) { b->cal_writing = 0; *error = E_STORAGE_ERROR; return 0; }
            b->cal_written = (uint16_t)(off + len);
            b->cal_last_offset = off;
        } else if (off != b->cal_last_offset || (uint32_t)off + len != b->cal_written || !cal_same(b, off, p + 2, len, error)) {
            if (*error) return 0;
            *error = E_WRITE_SEQUENCE; *detail = b->cal_written; return 0; /* a gap, or a resend that differs */
        }
        put16(r, off); put16(r + 2, len);
        return 4;
    }
    case T_CAL_WRITE_COMMIT: {
        uint8_t header[KMZ_SLOT_HEADER_SIZE];
        uint32_t generation;
        uint16_t crc;
        if (n) { *error = E_BAD_LENGTH; return 0; }
        if (!b->cal_writing) { *error = E_WRITE_SEQUENCE; return 0; } /* none open (a COMMIT repeated): detail 0 */
        if (b->cal_written != b->cal_length) { *error = E_WRITE_SEQUENCE; *detail = b->cal_written; return 0; }
        b->cal_writing = 0;
        if (b->cal_tail_used) { /* the last partial word, padded as erased */
            uint8_t pad = (uint8_t)(nvm->word_size - b->cal_tail_used);
            memset(b->cal_tail + b->cal_tail_used, 0xFF, pad);
            NVM_OK(nvm->program(nvm->ctx, record_address(b, b->cal_slot) + b->cal_written - b->cal_tail_used,
                                b->cal_tail, nvm->word_size));
            b->cal_tail_used = 0;
        }
        NVM_OK(kmz_storage_crc(nvm, record_address(b, b->cal_slot), b->cal_length, &crc));
        if (crc != b->cal_crc) { *error = E_CRC_MISMATCH; *detail = crc; return 0; }
        if (b->active.valid && b->active.generation >= 0xFFFFFFFEu) { *error = E_STORAGE_ERROR; return 0; } /* 5: erase first */
        generation = b->active.valid ? b->active.generation + 1u : 1u;
        kmz_storage_header(generation, b->cal_format, b->cal_length, b->cal_crc, header);
        NVM_OK(nvm->program(nvm->ctx, KMZ_STORAGE_SLOT(nvm, b->cal_slot), header, KMZ_SLOT_HEADER_SIZE)); /* last */
        if (b->active.valid) NVM_OK(kmz_storage_retire(nvm, b->active.slot)); /* the new one wins already */
        if (nvm->busy) { /* still being written: what it will hold */
            b->active.valid = 1; b->active.slot = b->cal_slot; b->active.generation = generation;
            b->active.format = b->cal_format; b->active.length = b->cal_length; b->active.record_crc = b->cal_crc;
        } else {
            NVM_OK(kmz_storage_parse(nvm, b->cal_slot, &b->active));
            if (!b->active.valid) { *error = E_STORAGE_ERROR; return 0; } /* programmed, but does not read back */
        }
        put32(r, generation);
        return 4;
    }
    case T_CAL_ERASE: {
        uint8_t older = b->active.valid ? (uint8_t)(1u - b->active.slot) : 0u;
        if (n) { *error = E_BAD_LENGTH; return 0; }
        if (b->streaming) { *error = E_STREAMING; return 0; }
        b->cal_writing = 0;
        NVM_OK(kmz_storage_retire(nvm, older)); /* the older first: an interrupted erase never brings it back */
        NVM_OK(kmz_storage_retire(nvm, (uint8_t)(1u - older)));
        b->active.valid = 0;
        return 0;
    }
    case T_RESET:
        if (n) { *error = E_BAD_LENGTH; return 0; }
        b->reset_pending = 1;
        return 0;
    case T_GET_STATE:
        if (n) { *error = E_BAD_LENGTH; return 0; }
        r[0] = b->polarity;
        put32(r + 1, (uint32_t)b->dac[0]); put32(r + 5, (uint32_t)b->dac[1]); put32(r + 9, (uint32_t)b->dac[2]);
        r[13] = (uint8_t)b->streaming;
        return 14;
    default:
        *error = E_UNKNOWN_TYPE;
        return 0;
    }
}

/* --- streaming ---------------------------------------------------------------------------- */
/* Hand the encoded frame to the UART queue; 0 when taken. */
static int hand_on(kmz_board *b)
{
    if (b->hal.send(b->hal.ctx, b->stream, b->stream_wire_length, KMZ_SEND_STREAM) != 0) return -1;
    b->stream_sent += b->stream_waiting_count;
    b->stream_waiting = 0;
    b->stream_count = 0;
    return 0;
}

/* Close the frame being filled: head, stuffing in place, then to the queue if it has room. */
static void close_frame(kmz_board *b)
{
    uint8_t *head = PAYLOAD(b->stream);
    put32(head, b->stream_first); put16(head + 4, b->stream_count);
    head[6] = b->stream_mask; head[7] = b->stream_flags; put32(head + 8, b->stream_dropped);
    b->stream_wire_length = (uint16_t)kmz_frame_encode_in_place(
        b->stream, b->stream_version, T_STREAM_DATA, flags(b), b->stream_frame_seq++,
        (uint16_t)(STREAM_HEAD + (uint32_t)b->stream_count * b->stream_size));
    b->stream_waiting = 1;
    b->stream_waiting_count = b->stream_count;
    hand_on(b);
}

/* One sample into s (stream_size bytes). */
static void take_sample(kmz_board *b, uint8_t *s)
{
    uint16_t i, k = 0;
    uint8_t clipped = 0;
    if (b->stream_flags & STREAM_FLIP) { /* one SET pulse, every axis; one RESET pulse, every axis */
        do_flip(b, 1);
        for (i = 0; i < 3; i++) {
            if (!(b->stream_mask & (1u << i))) continue;
            put32(s + k, (uint32_t)convert_sum(b, (uint8_t)i, b->stream_averaging, &clipped));
            k = (uint16_t)(k + 8u);
        }
        do_flip(b, 2);
        k = 0;
        for (i = 0; i < 3; i++) {
            if (!(b->stream_mask & (1u << i))) continue;
            put32(s + k + 4, (uint32_t)convert_sum(b, (uint8_t)i, b->stream_averaging, &clipped));
            k = (uint16_t)(k + 8u);
        }
    } else {
        for (i = 0; i < 3; i++) {
            if (!(b->stream_mask & (1u << i))) continue;
            put32(s + k, (uint32_t)convert_sum(b, (uint8_t)i, b->stream_averaging, &clipped));
            k = (uint16_t)(k + 4u);
        }
    }
    put16(s + k, (uint16_t)(int16_t)(b->hal.temperature_mdeg_c(b->hal.ctx) / 10));
}

/* At most one sample a call, so requests are served between samples. A board that fell behind
 * catches up on at most CATCH_UP_US of samples; periods missed beyond that are counted as dropped
 * (the counter still advances for them) instead of catching up without limit. */
void kmz_board_poll(kmz_board *b)
{
    uint32_t now, late;
    uint8_t *s;
    if (!b->streaming) return;
    if (b->stream_waiting) hand_on(b);
    now = b->hal.now_us(b->hal.ctx);
    if ((int32_t)(now - b->stream_next_us) >= 0) {
        late = now - b->stream_next_us;
        if (late > CATCH_UP_US) {
            late = (late - CATCH_UP_US) / b->stream_period_us + 1u;
            b->stream_counter += late;
            b->stream_dropped += late;
            b->stream_next_us += late * b->stream_period_us;
        }
        b->stream_next_us += b->stream_period_us;
        if (b->stream_sink) { /* I2C: one sample at a time into the register file's FIFO */
            s = PAYLOAD(b->stream) + STREAM_HEAD;
            take_sample(b, s);
            if (b->stream_sink(b->stream_sink_ctx, b->stream_counter, s, b->stream_size)) b->stream_sent++;
            else b->stream_dropped++;
        } else if (b->stream_waiting) {
            b->stream_dropped++; /* the transmit queue is full and this frame waits: no room */
        } else {
            if (b->stream_count == 0) {
                b->stream_first = b->stream_counter;
                b->stream_since_us = now;
            }
            take_sample(b, PAYLOAD(b->stream) + STREAM_HEAD + (uint32_t)b->stream_count * b->stream_size);
            b->stream_count++;
            if (b->stream_count >= b->stream_per_frame) close_frame(b);
        }
        b->stream_counter++;
    }
    if (b->stream_count && !b->stream_waiting && (uint32_t)(now - b->stream_since_us) >= FLUSH_US) close_frame(b);
}

/* STREAM_STOP: what the transmit queue takes is sent, what it cannot take is dropped (a reply must not
 * wait for a slow line's backlog; it overtakes the queued frames). Over I2C the samples are in the FIFO. */
static void stop_stream(kmz_board *b)
{
    if (b->stream_waiting && hand_on(b) != 0) {
        b->stream_dropped += b->stream_waiting_count;
        b->stream_waiting = 0;
        b->stream_count = 0;
    }
    if (b->stream_count) {
        close_frame(b);
        if (b->stream_waiting) {
            b->stream_dropped += b->stream_waiting_count;
            b->stream_waiting = 0;
            b->stream_count = 0;
        }
    }
    b->streaming = 0;
}

static void on_block(void *context, const uint8_t *block, size_t length, int overflowed)
{
    kmz_board *b = (kmz_board *)context;
    uint8_t *r = PAYLOAD(b->reply), error, type;
    uint16_t detail, n, payload_crc;
    kmz_frame f;
    (void)block; /* it is b->rx.buffer, which is unstuffed where it lies */
    if (overflowed || kmz_frame_decode_in_place(b->rx.buffer, length, &f) != KMZ_FRAME_OK) {
        return; /* damaged: dropped silently, the host retries */
    }
    payload_crc = kmz_crc16(f.payload, f.length, KMZ_CRC16_INIT);
    if (b->hal.reply_in_flight) { /* the reply buffer is on the wire: wait (bounded) before touching it */
        uint32_t since = b->hal.now_us(b->hal.ctx);
        while (b->hal.reply_in_flight(b->hal.ctx) && (uint32_t)(b->hal.now_us(b->hal.ctx) - since) < REPLY_WAIT_US) {
        }
    }
    if (b->have_last && f.version == b->last_version && f.type == b->last_type && f.seq == b->last_seq &&
        payload_crc == b->last_payload_crc) { /* the key: version, type, seq, payload (PROTOCOL.md 3.3) */
        send_reply(b); /* a repeat: answer again, do not redo */
        return;
    }
    if (f.version < KMZ_PROTOCOL_MIN || f.version > KMZ_PROTOCOL_MAX) { /* answered in our highest version */
        r[0] = f.type; r[1] = E_UNSUPPORTED_VERSION;
        put16(r + 2, (uint16_t)(KMZ_PROTOCOL_MIN | (KMZ_PROTOCOL_MAX << 8)));
        type = T_ERROR;
        n = 4;
        b->version = KMZ_PROTOCOL_MAX;
    } else {
        b->version = f.version; /* the reply is written in the request's version */
        n = kmz_board_execute(b, f.type, f.payload, f.length, r, &error, &detail);
        type = (uint8_t)(f.type | 0x80u);
        if (error) {
            r[0] = f.type; r[1] = error; put16(r + 2, detail);
            type = T_ERROR;
            n = 4;
        }
    }
    b->reply_length = (uint16_t)kmz_frame_encode_in_place(b->reply, b->version, type, flags(b), f.seq, n);
    b->have_last = !(type == T_ERROR && r[1] == E_BUSY); /* BUSY: not executed, never cached */
    b->last_version = f.version;
    b->last_type = f.type;
    b->last_seq = f.seq;
    b->last_payload_crc = payload_crc;
    send_reply(b);
    if (b->reset_pending) {
        if (b->hal.reset) b->hal.reset(b->hal.ctx); /* returns only when the part cannot reset */
        kmz_board_power_up(b);
    }
}

void kmz_board_receive(kmz_board *board, const uint8_t *data, size_t length)
{
    kmz_receiver_feed(&board->rx, data, length, on_block, board);
}
