/* The command dispatcher: every request of PROTOCOL.md 4, answered over the HAL.
 * Requests are unstuffed where they arrived (the receiver's buffer), replies and stream frames are
 * built and stuffed where they will be sent from: no frame-sized buffer on the stack. */
#include <string.h>

#include "kmz_board.h"
#include "kmz_ids.h"

/* The dispatch table is constant: in flash on the AVR (read with memcpy_P), where .rodata would be RAM */
#if defined(__AVR__)
#include <avr/pgmspace.h>
#define KMZ_IN_FLASH PROGMEM
#define kmz_flash_copy memcpy_P
#else
#define KMZ_IN_FLASH
#define kmz_flash_copy memcpy
#endif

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

/* Whether the memory holds a valid record (CAL_VALID): under BUSY-and-poll a commit's header may still be
 * on its way to the memory, and until it is there the record before it is what the memory holds
 * (PROTOCOL.md 6, R6-busy-commit). */
uint8_t kmz_board_cal_valid(const kmz_board *b)
{
    const kmz_nvm *nvm = &b->hal.nvm;
    if (b->cal_committing && nvm->busy && nvm->busy(nvm->ctx)) return b->cal_valid_before;
    return (uint8_t)b->active.valid;
}

static uint8_t flags(const kmz_board *b)
{
    uint8_t f = 0;
    if (b->reset_flag) f |= FLAG_RESET;
    if (b->streaming) f |= FLAG_STREAMING;
    if (kmz_board_cal_valid(b)) f |= FLAG_CAL_VALID;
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
    b->cal_committing = 0;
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
    if (b->cfg.baud) { /* a full frame's bytes on the line, its header, CRC, stuffing and delimiter shared by its samples */
        uint32_t per = (KMZ_MAX_PAYLOAD - STREAM_HEAD) / size;
        uint32_t raw = KMZ_HEADER_SIZE + STREAM_HEAD + per * size + KMZ_CRC_SIZE;
        uint32_t millibits = ((raw + KMZ_COBS_OVERHEAD(raw) + 1u) * 10000u + per - 1u) / per; /* 8N1: 10 bits a byte */
        line = (millibits * 1000u + b->cfg.baud - 1u) / b->cfg.baud;
    }
    conversions = conversions > line ? conversions : line;
    return conversions ? conversions : 1u;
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

/* --- the requests, one handler each (PROTOCOL.md 4) ----------------------------------------- */
/* A request being answered: its payload, the reply payload being built, and the outcome. */
typedef struct {
    const uint8_t *p; /* the request's payload, n bytes */
    uint16_t n;
    uint8_t *r;       /* the reply's payload (KMZ_MAX_PAYLOAD bytes) */
    uint8_t error;    /* 0, or the ERROR reply's code ... */
    uint16_t detail;  /* ... and its detail */
} request;

/* An ERROR answer: returns the reply length 0 */
static uint16_t fail(request *q, uint8_t error, uint16_t detail)
{
    q->error = error;
    q->detail = detail;
    return 0;
}

#define NVM_OK(call) do { if ((call) != 0) return fail(q, E_STORAGE_ERROR, 0); } while (0)

/* PROTOCOL.md 4: an axes mask is BAD_ARGUMENT (empty, bits above 2) before NOT_FITTED; detail: the mask */
static int axes_ok(const kmz_board *b, uint8_t mask, request *q)
{
    if (mask == 0 || (mask & ~7u)) { fail(q, E_BAD_ARGUMENT, mask); return 0; }
    if (mask & ~b->cfg.axes_mask) { fail(q, E_NOT_FITTED, mask); return 0; }
    return 1;
}

/* An averaging count 1..max_averaging, else BAD_ARGUMENT with the maximum as detail */
static int averaging_ok(const kmz_board *b, uint16_t averaging, request *q)
{
    if (averaging >= 1 && averaging <= max_averaging(b)) return 1;
    fail(q, E_BAD_ARGUMENT, (uint16_t)max_averaging(b));
    return 0;
}

static uint16_t on_ping(kmz_board *b, request *q)
{
    (void)b;
    memcpy(q->r, q->p, q->n);
    return q->n;
}

static uint16_t on_identify(kmz_board *b, request *q)
{
    uint8_t *r = q->r;
    size_t serial = strlen(b->cfg.serial_number);
    r[0] = b->version; r[1] = b->cfg.firmware[0]; r[2] = b->cfg.firmware[1]; r[3] = b->cfg.firmware[2];
    memset(r + 4, 0, 16);
    memcpy(r + 4, b->cfg.serial_number, serial > 16 ? 16 : serial);
    put32(r + 20, b->boot_counter);
    r[24] = b->cfg.axes_mask; r[25] = b->cfg.features; r[26] = b->cfg.adc_bits; r[27] = b->cfg.dac_bits;
    putf(r + 28, b->cfg.adc_full_scale_v); putf(r + 32, b->cfg.preamp_gain); putf(r + 36, b->cfg.sensor_supply_v);
    putf(r + 40, b->cfg.dac_full_scale_ma);
    putf(r + 44, b->cfg.coil_field_factor[0]); putf(r + 48, b->cfg.coil_field_factor[1]);
    putf(r + 52, b->cfg.coil_field_factor[2]); putf(r + 56, b->cfg.flip_current_a);
    put32(r + 60, b->cfg.conversion_time_us); put32(r + 64, b->cfg.flip_settle_us);
    put16(r + 68, KMZ_MAX_PAYLOAD); put16(r + 70, (uint16_t)max_averaging(b));
    put16(r + 72, KMZ_STORAGE_CAPACITY(&b->hal.nvm));
    b->reset_flag = 0;
    return 74;
}

static uint16_t on_flip(kmz_board *b, request *q)
{
    if (q->p[0] != 1 && q->p[0] != 2) return fail(q, E_BAD_ARGUMENT, q->p[0]);
    do_flip(b, q->p[0]);
    q->r[0] = q->p[0];
    return 1;
}

static uint16_t on_set_compensation(kmz_board *b, request *q)
{
    int32_t code, half = (int32_t)((uint32_t)1 << (b->cfg.dac_bits - 1u));
    uint8_t axis = q->p[0];
    if (axis > 2) return fail(q, E_BAD_ARGUMENT, axis);
    if (!(b->cfg.axes_mask & (1u << axis))) return fail(q, E_NOT_FITTED, axis);
    code = (int32_t)get32(q->p + 1);
#ifndef KMZ_MUTANT_DAC_CODE_UNCHECKED /* a planted bug for the checker's mutation test (EXTRA_CFLAGS only) */
    if (code < -half || code >= half) return fail(q, E_BAD_ARGUMENT, 0);
#else
    (void)half;
#endif
    b->dac[axis] = code;
    b->hal.write_dac(b->hal.ctx, axis, code);
    memcpy(q->r, q->p, 5);
    return 5;
}

static uint16_t on_read_raw(kmz_board *b, request *q)
{
    uint8_t mask = q->p[0], clipped = 0, *r = q->r;
    uint16_t avg = get16(q->p + 1), i, k = 5;
#ifdef KMZ_MUTANT_READ_RAW_AVERAGING_FIRST /* planted: the averaging checked before the mask */
    if (!averaging_ok(b, avg, q) || !axes_ok(b, mask, q)) return 0;
#else
    if (!axes_ok(b, mask, q) || !averaging_ok(b, avg, q)) return 0;
#endif
    r[0] = mask; put16(r + 1, avg); r[3] = b->polarity;
    for (i = 0; i < 3; i++) {
        if (mask & (1u << i)) { put32(r + k, (uint32_t)convert_sum(b, (uint8_t)i, avg, &clipped)); k += 4; }
    }
    r[4] = clipped;
    return k;
}

static uint16_t on_read_temperature(kmz_board *b, request *q)
{
    if (!(b->cfg.features & FEATURE_TEMPERATURE)) return fail(q, E_NOT_FITTED, 0);
    put32(q->r, (uint32_t)b->hal.temperature_mdeg_c(b->hal.ctx));
    return 4;
}

/* the mean of `averaging` readings, 1..1024 (PROTOCOL.md 4.7) */
static uint16_t on_read_accel(kmz_board *b, request *q)
{
    int32_t a[3];
    int64_t total[3] = {0, 0, 0};
    uint16_t i, avg;
    if (b->hal.accel_ug(b->hal.ctx, a) != 0) return fail(q, E_NOT_FITTED, 0);
    avg = get16(q->p);
    if (avg < 1 || avg > 1024) return fail(q, E_BAD_ARGUMENT, 1024);
    for (i = 0; i < avg; i++) {
        if (i && b->hal.accel_ug(b->hal.ctx, a) != 0) return fail(q, E_NOT_FITTED, 0);
        total[0] += a[0]; total[1] += a[1]; total[2] += a[2];
    }
    for (i = 0; i < 3; i++) {
        int64_t mean = total[i] >= 0 ? (total[i] + avg / 2) / avg : -((-total[i] + avg / 2) / avg);
        put32(q->r + 4u * i, (uint32_t)(int32_t)mean);
    }
    return 12;
}

#define STEP_FLIP 1u
#define STEP_DELAY 2u
#define STEP_CONVERT 3u

/* RUN_SEQUENCE's steps checked before any runs: each convert step's mask goes to r[3...]; 0 when refused */
static int sequence_ok(kmz_board *b, uint16_t repeat, uint8_t steps, request *q)
{
    uint16_t size;
    uint8_t s, masks = 0;
    for (s = 0; s < steps; s++) {
        const uint8_t *st = q->p + 3 + 4 * s;
        if (st[0] == STEP_FLIP) {
            if (st[1] != 1 && st[1] != 2) { fail(q, E_BAD_ARGUMENT, st[1]); return 0; }
        } else if (st[0] == STEP_CONVERT) {
            if (!axes_ok(b, st[1], q) || !averaging_ok(b, get16(st + 2), q)) return 0;
            q->r[3 + masks++] = st[1];
        } else if (st[0] != STEP_DELAY) {
            fail(q, E_BAD_ARGUMENT, st[0]);
            return 0;
        }
    }
    size = (uint16_t)(3u + masks);
    for (s = 0; s < steps; s++) {
        const uint8_t *st = q->p + 3 + 4 * s;
        if (st[0] != STEP_CONVERT) continue;
        if ((uint32_t)size + (uint32_t)repeat * (2u + 4u * bits3(st[1])) > KMZ_MAX_PAYLOAD) {
            fail(q, E_PAYLOAD_TOO_LARGE, KMZ_MAX_PAYLOAD);
            return 0;
        }
        size = (uint16_t)(size + repeat * (2u + 4u * bits3(st[1])));
    }
    return 1;
}

/* One convert step's sample at r + k: polarity, clipped mask, a sum per axis; returns the new k */
static uint16_t sequence_sample(kmz_board *b, const uint8_t *st, uint8_t *r, uint16_t k)
{
    uint8_t clipped = 0, *head = r + k;
    uint16_t i;
    head[0] = b->polarity;
    k = (uint16_t)(k + 2u);
    for (i = 0; i < 3; i++) {
        if (st[1] & (1u << i)) {
            put32(r + k, (uint32_t)convert_sum(b, (uint8_t)i, get16(st + 2), &clipped));
            k = (uint16_t)(k + 4u);
        }
    }
    head[1] = clipped;
    return k;
}

static uint16_t on_run_sequence(kmz_board *b, request *q)
{
    uint16_t repeat = get16(q->p), rep, k;
    uint8_t steps = q->p[2], s, masks = 0;
    if (q->n != 3u + 4u * steps) return fail(q, E_BAD_LENGTH, 0);
    if (b->streaming) return fail(q, E_STREAMING, 0);
    if (repeat < 1 || steps < 1 || steps > 16) return fail(q, E_BAD_ARGUMENT, 0);
    if (!sequence_ok(b, repeat, steps, q)) return 0;
    for (s = 0; s < steps; s++) masks = (uint8_t)(masks + (q->p[3 + 4 * s] == STEP_CONVERT));
    put16(q->r, repeat); q->r[2] = masks;
    k = (uint16_t)(3u + masks);
    for (rep = 0; rep < repeat; rep++) {
        for (s = 0; s < steps; s++) {
            const uint8_t *st = q->p + 3 + 4 * s;
            if (st[0] == STEP_FLIP) do_flip(b, st[1]);
            else if (st[0] == STEP_DELAY) b->hal.delay_us(b->hal.ctx, get16(st + 2));
            else k = sequence_sample(b, st, q->r, k);
        }
    }
    return k;
}

static uint16_t on_stream_start(kmz_board *b, request *q)
{
    const uint8_t *p = q->p;
    uint16_t avg = get16(p + 2);
    uint32_t minimum;
    if (!axes_ok(b, p[0], q)) return 0;
    if (p[1] & ~STREAM_FLIP) return fail(q, E_BAD_ARGUMENT, p[1]);
    if (!averaging_ok(b, avg, q)) return 0;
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
    b->stream_starts++;
    put16(q->r, b->stream_size); put16(q->r + 2, b->stream_per_frame);
    put32(q->r + 4, b->stream_period_us);
    return 8;
}

/* the same over serial and I2C: the partial frame goes out, the stream ends */
static uint16_t on_stream_stop(kmz_board *b, request *q)
{
    if (!b->streaming) { put32(q->r, 0); put32(q->r + 4, 0); return 8; }
    stop_stream(b);
#ifdef KMZ_MUTANT_FLIP_STREAM_ENDS_SET /* planted: a FLIP stream puts the polarity back to SET */
    do_flip(b, 1);
#endif
    put32(q->r, b->stream_sent); put32(q->r + 4, b->stream_dropped);
    return 8;
}

static uint16_t on_cal_info(kmz_board *b, request *q)
{
    const kmz_slot_info *a = &b->active;
    uint8_t *r = q->r;
    r[0] = (uint8_t)a->valid; r[1] = a->valid ? a->slot : 0xFF;
    put32(r + 2, a->valid ? a->generation : 0); put16(r + 6, a->valid ? a->length : 0);
    put16(r + 8, a->valid ? a->record_crc : 0); put16(r + 10, a->valid ? a->format : 0);
    put16(r + 12, KMZ_STORAGE_CAPACITY(&b->hal.nvm));
    return 14;
}

static uint16_t on_cal_read(kmz_board *b, request *q)
{
    const kmz_nvm *nvm = &b->hal.nvm;
    uint16_t off = get16(q->p), len = get16(q->p + 2);
    if (!b->active.valid) return fail(q, E_NO_CALIBRATION, 0);
    if (len > CAL_CHUNK || (uint32_t)off + len > b->active.length) return fail(q, E_BAD_ARGUMENT, b->active.length);
    put16(q->r, off);
#ifdef KMZ_MUTANT_CAL_READ_OPEN_WRITE /* planted: during an open write, the slot being written is read */
    NVM_OK(nvm->read(nvm->ctx, record_address(b, b->cal_writing ? b->cal_slot : b->active.slot) + off, q->r + 2,
                     len));
#else
    NVM_OK(nvm->read(nvm->ctx, record_address(b, b->active.slot) + off, q->r + 2, len));
#endif
    return (uint16_t)(2u + len);
}

static uint16_t on_cal_write_begin(kmz_board *b, request *q)
{
    const kmz_nvm *nvm = &b->hal.nvm;
    uint16_t length = get16(q->p);
    if (length < 1 || length > KMZ_STORAGE_CAPACITY(nvm)) return fail(q, E_BAD_ARGUMENT, KMZ_STORAGE_CAPACITY(nvm));
    b->cal_writing = 0;
    b->cal_committing = 0; /* the memory is idle (MEMORY_IDLE): an earlier commit is in it */
    b->cal_slot = b->active.valid ? (uint8_t)(1u - b->active.slot) : 0u;
    /* rewritable memory needs only the header made invalid; flash needs every word erased */
    NVM_OK(kmz_storage_erase(nvm, KMZ_STORAGE_SLOT(nvm, b->cal_slot), nvm->rewritable ? 1u : nvm->slot_size));
    b->cal_length = length; b->cal_crc = get16(q->p + 2); b->cal_format = get16(q->p + 4);
    b->cal_written = 0; b->cal_last_offset = 0; b->cal_tail_used = 0;
    b->cal_writing = 1;
    return 0;
}

static uint16_t on_cal_write_data(kmz_board *b, request *q)
{
    uint16_t off = get16(q->p), len = (uint16_t)(q->n - 2u);
    if (!b->cal_writing) return fail(q, E_WRITE_SEQUENCE, 0);
    if (off == b->cal_written) {
        if ((uint32_t)off + len > b->cal_length) return fail(q, E_BAD_ARGUMENT, b->cal_length);
        if (cal_append(b, q->p + 2, len)) { b->cal_writing = 0; return fail(q, E_STORAGE_ERROR, 0); }
        b->cal_written = (uint16_t)(off + len);
        b->cal_last_offset = off;
    } else if (off != b->cal_last_offset || (uint32_t)off + len != b->cal_written ||
               !cal_same(b, off, q->p + 2, len, &q->error)) {
        if (q->error) return 0;
        return fail(q, E_WRITE_SEQUENCE, b->cal_written); /* a gap, or a resend that differs */
    }
    put16(q->r, off); put16(q->r + 2, len);
    return 4;
}

static uint16_t on_cal_write_commit(kmz_board *b, request *q)
{
    const kmz_nvm *nvm = &b->hal.nvm;
    uint8_t header[KMZ_SLOT_HEADER_SIZE];
    uint32_t generation;
    uint16_t crc;
    if (!b->cal_writing) return fail(q, E_WRITE_SEQUENCE, 0); /* none open (a COMMIT repeated): detail 0 */
    if (b->cal_written != b->cal_length) return fail(q, E_WRITE_SEQUENCE, b->cal_written);
    b->cal_writing = 0;
    if (b->cal_tail_used) { /* the last partial word, padded as erased */
        uint8_t pad = (uint8_t)(nvm->word_size - b->cal_tail_used);
        memset(b->cal_tail + b->cal_tail_used, 0xFF, pad);
        NVM_OK(nvm->program(nvm->ctx, record_address(b, b->cal_slot) + b->cal_written - b->cal_tail_used,
                            b->cal_tail, nvm->word_size));
        b->cal_tail_used = 0;
    }
    NVM_OK(kmz_storage_crc(nvm, record_address(b, b->cal_slot), b->cal_length, &crc));
    if (crc != b->cal_crc) return fail(q, E_CRC_MISMATCH, crc);
    if (b->active.valid && b->active.generation >= 0xFFFFFFFEu) return fail(q, E_STORAGE_ERROR, 0); /* 5: erase first */
    generation = b->active.valid ? b->active.generation + 1u : 1u;
    kmz_storage_header(generation, b->cal_format, b->cal_length, b->cal_crc, header);
    NVM_OK(nvm->program(nvm->ctx, KMZ_STORAGE_SLOT(nvm, b->cal_slot), header, KMZ_SLOT_HEADER_SIZE)); /* last */
    if (b->active.valid) NVM_OK(kmz_storage_retire(nvm, b->active.slot)); /* the new one wins already */
    if (nvm->busy) { /* still being written: what it will hold, committed once the memory is idle (R6-busy-commit) */
        b->cal_valid_before = (uint8_t)b->active.valid;
        b->cal_committing = 1;
        b->active.valid = 1; b->active.slot = b->cal_slot; b->active.generation = generation;
        b->active.format = b->cal_format; b->active.length = b->cal_length; b->active.record_crc = b->cal_crc;
    } else {
        NVM_OK(kmz_storage_parse(nvm, b->cal_slot, &b->active));
        if (!b->active.valid) return fail(q, E_STORAGE_ERROR, 0); /* programmed, but does not read back */
    }
    put32(q->r, generation);
    return 4;
}

static uint16_t on_cal_erase(kmz_board *b, request *q)
{
    const kmz_nvm *nvm = &b->hal.nvm;
    uint8_t older = b->active.valid ? (uint8_t)(1u - b->active.slot) : 0u;
    b->cal_writing = 0;
    b->cal_committing = 0;
    NVM_OK(kmz_storage_retire(nvm, older)); /* the older first: an interrupted erase never brings it back */
    NVM_OK(kmz_storage_retire(nvm, (uint8_t)(1u - older)));
    b->active.valid = 0;
    return 0;
}

static uint16_t on_reset(kmz_board *b, request *q)
{
    (void)q;
    b->reset_pending = 1;
    return 0;
}

static uint16_t on_get_state(kmz_board *b, request *q)
{
    uint8_t *r = q->r;
    r[0] = b->polarity;
    put32(r + 1, (uint32_t)b->dac[0]); put32(r + 5, (uint32_t)b->dac[1]); put32(r + 9, (uint32_t)b->dac[2]);
    r[13] = (uint8_t)b->streaming;
    return 14;
}

/* --- the dispatch table ---------------------------------------------------------------------- */
/* What the dispatcher checks before a handler runs, in this order (PROTOCOL.md 4, 6):
 * NEEDS_STORAGE: on a board without calibration storage, BAD_LENGTH (detail 0) or NOT_FITTED;
 * MEMORY_IDLE: BUSY while slow memory still writes (every CAL_ request, CAL_INFO included: not executed,
 * the host resends);
 * then the length (BAD_LENGTH; detail CAL_CHUNK with LENGTH_TELLS_CHUNK, else 0);
 * NOT_STREAMING: STREAMING while a stream runs. */
#define NEEDS_STORAGE 0x01u
#define MEMORY_IDLE 0x02u
#define NOT_STREAMING 0x04u
#define LENGTH_TELLS_CHUNK 0x08u

typedef uint16_t (*handler)(kmz_board *b, request *q);
typedef struct {
    handler run;
    uint16_t min_length, max_length; /* payload bytes */
    uint8_t checks;
} command;

#define ANY_LENGTH 0xFFFFu
#define CAL (NEEDS_STORAGE | MEMORY_IDLE)
/* Indexed by message type - 1 (types 0x01..0x12); a hole is an unknown type. On the AVR in flash. */
static const command commands[] KMZ_IN_FLASH = {
    [T_PING - 1] = {on_ping, 0, 64, 0},
    [T_IDENTIFY - 1] = {on_identify, 0, 0, 0},
    [T_FLIP - 1] = {on_flip, 1, 1, NOT_STREAMING},
    [T_SET_COMPENSATION - 1] = {on_set_compensation, 5, 5, 0},
    [T_READ_RAW - 1] = {on_read_raw, 3, 3, NOT_STREAMING},
    [T_READ_TEMPERATURE - 1] = {on_read_temperature, 0, 0, 0},
    [T_READ_ACCEL - 1] = {on_read_accel, 2, 2, 0},
    [T_RUN_SEQUENCE - 1] = {on_run_sequence, 3, ANY_LENGTH, 0}, /* the exact length follows the step count */
    [T_STREAM_START - 1] = {on_stream_start, 8, 8, NOT_STREAMING},
    [T_STREAM_STOP - 1] = {on_stream_stop, 0, 0, 0},
    [T_CAL_INFO - 1] = {on_cal_info, 0, 0, CAL},
    [T_CAL_READ - 1] = {on_cal_read, 4, 4, CAL},
    [T_CAL_WRITE_BEGIN - 1] = {on_cal_write_begin, 6, 6, CAL | NOT_STREAMING},
    [T_CAL_WRITE_DATA - 1] = {on_cal_write_data, 2, 2u + CAL_CHUNK, CAL | LENGTH_TELLS_CHUNK},
    [T_CAL_WRITE_COMMIT - 1] = {on_cal_write_commit, 0, 0, CAL},
    [T_CAL_ERASE - 1] = {on_cal_erase, 0, 0, CAL | NOT_STREAMING},
    [T_RESET - 1] = {on_reset, 0, 0, 0},
    [T_GET_STATE - 1] = {on_get_state, 0, 0, 0},
};
#define COMMANDS (sizeof commands / sizeof commands[0])

/* The table entry of a type, copied out of flash where it lives there; NULL for an unknown type. */
static const command *command_of(uint8_t type, command *copy)
{
    if (type < 1u || type > COMMANDS) return NULL;
    kmz_flash_copy(copy, &commands[type - 1u], sizeof *copy);
    return copy->run ? copy : NULL;
}

/* The checks every request of a kind shares (see the table): 0 when the request may run. */
uint8_t kmz_board_memory_busy(const kmz_board *b)
{
    const kmz_nvm *nvm = &b->hal.nvm;
    return (b->cfg.features & FEATURE_CAL_STORAGE) && nvm->busy && nvm->busy(nvm->ctx);
}

static int admitted(const kmz_board *b, const command *c, request *q)
{
    int bad_length = q->n < c->min_length || q->n > c->max_length;
    if ((c->checks & NEEDS_STORAGE) && !(b->cfg.features & FEATURE_CAL_STORAGE)) {
        fail(q, bad_length ? E_BAD_LENGTH : E_NOT_FITTED, 0);
        return 0;
    }
    if ((c->checks & MEMORY_IDLE) && kmz_board_memory_busy(b)) {
        fail(q, E_BUSY, 0); /* the memory still writes: not executed, the host resends (PROTOCOL.md 6) */
        return 0;
    }
    if (bad_length) {
        fail(q, E_BAD_LENGTH, (uint16_t)((c->checks & LENGTH_TELLS_CHUNK) ? CAL_CHUNK : 0u));
        return 0;
    }
    if ((c->checks & NOT_STREAMING) && b->streaming) {
        fail(q, E_STREAMING, 0);
        return 0;
    }
    return 1;
}

/* One request: fills reply (payload) and returns its length, or sets *error. */
uint16_t kmz_board_execute(kmz_board *b, uint8_t type, const uint8_t *p, uint16_t n, uint8_t *r, uint8_t *error,
                           uint16_t *detail)
{
    command copy;
    const command *c = command_of(type, &copy);
    request q;
    uint16_t length = 0;
    q.p = p; q.n = n; q.r = r; q.error = 0; q.detail = 0;
    if (c == NULL) fail(&q, E_UNKNOWN_TYPE, 0);
    else if (admitted(b, c, &q)) {
        if (b->hal.fault) b->hal.fault(b->hal.ctx); /* a fault of an earlier moment is not this request's */
        length = c->run(b, &q);
        if (b->hal.fault) {
            uint8_t parts = b->hal.fault(b->hal.ctx);
            if (parts && !q.error) length = fail(&q, E_HARDWARE_FAULT, parts); /* its readings would be wrong */
        }
    }
    *error = q.error;
    *detail = q.detail;
    return length;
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
static void poll_stream(kmz_board *b);
void kmz_board_poll(kmz_board *b)
{
    if (b->polling) return;
    b->polling = 1;
    poll_stream(b);
    b->polling = 0;
}

static void poll_stream(kmz_board *b)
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
            s = b->stream_sink(b->stream_sink_ctx, b->stream_counter, b->stream_size);
            if (s) {
                take_sample(b, s);
                b->stream_sink_done(b->stream_sink_ctx);
                b->stream_sent++;
            } else {
                b->stream_dropped++;
            }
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
    if (b->stream_count && !b->stream_waiting && (uint32_t)(now - b->stream_since_us) >= FLUSH_US &&
        !(b->hal.stream_busy && b->hal.stream_busy(b->hal.ctx)))
        close_frame(b);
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
#ifdef KMZ_MUTANT_UNKNOWN_TYPE_DROPPED /* planted: a frame of type 0x40 or above is dropped, not answered */
    if (f.type >= 0x40u) return;
#endif
    payload_crc = kmz_crc16(f.payload, f.length, KMZ_CRC16_INIT);
    if (b->hal.reply_in_flight) { /* the reply buffer is on the wire: wait (bounded) before touching it */
        uint32_t since = b->hal.now_us(b->hal.ctx);
        while (b->hal.reply_in_flight(b->hal.ctx) && (uint32_t)(b->hal.now_us(b->hal.ctx) - since) < REPLY_WAIT_US) {
        }
    }
#ifdef KMZ_MUTANT_RETRY_EXECUTED_AGAIN /* planted: no reply cache, a retry runs again */
    b->have_last = 0;
#endif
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
        if (f.type == T_STREAM_START && !b->streaming) b->stream_sink = NULL; /* a serial stream sends frames */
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
