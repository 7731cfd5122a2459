/* Frames: header, payload, CRC, stuffed and delimited (PROTOCOL.md 2). No frame-sized stack buffer:
 * encoding and decoding work in the caller's buffer. */
#include <string.h>

#include "kmz_protocol.h"

static uint16_t get16(const uint8_t *p) { return (uint16_t)((unsigned)p[0] | ((unsigned)p[1] << 8)); }

/* Header and CRC around the payload at raw + KMZ_HEADER_SIZE; returns the unstuffed length. */
static size_t wrap(uint8_t *raw, uint8_t version, uint8_t type, uint8_t flags, uint16_t seq, uint16_t length)
{
    size_t n = KMZ_HEADER_SIZE + (size_t)length;
    uint16_t crc;
    raw[0] = version;
    raw[1] = type;
    raw[2] = flags;
    raw[3] = (uint8_t)(seq & 0xFFu);
    raw[4] = (uint8_t)(seq >> 8);
    raw[5] = (uint8_t)(length & 0xFFu);
    raw[6] = (uint8_t)(length >> 8);
    crc = kmz_crc16(raw, n, KMZ_CRC16_INIT);
    raw[n++] = (uint8_t)(crc & 0xFFu);
    raw[n++] = (uint8_t)(crc >> 8);
    return n;
}

/* Stuff the n bytes at buffer + offset to buffer[0..]; offset >= KMZ_COBS_OVERHEAD(n) keeps every write
 * at or behind the byte being read. */
static size_t stuff(uint8_t *buffer, size_t offset, size_t n, size_t size)
{
    size_t encoded = kmz_cobs_encode(buffer + offset, n, buffer, size - 1u);
    if (encoded == 0) {
        return 0;
    }
    buffer[encoded] = 0;
    return encoded + 1u;
}

size_t kmz_frame_encode(uint8_t type, uint8_t flags, uint16_t seq, const uint8_t *payload, uint16_t length,
                        uint8_t *out, size_t out_size)
{
    size_t n = KMZ_HEADER_SIZE + (size_t)length + KMZ_CRC_SIZE, offset = KMZ_COBS_OVERHEAD(n);
    if (length > KMZ_MAX_PAYLOAD || out_size < offset + n + 1u) {
        return 0;
    }
    memmove(out + offset + KMZ_HEADER_SIZE, payload, length);
    return stuff(out, offset, wrap(out + offset, (uint8_t)KMZ_PROTOCOL_VERSION, type, flags, seq, length), out_size);
}

size_t kmz_frame_encode_in_place(uint8_t *buffer, uint8_t version, uint8_t type, uint8_t flags, uint16_t seq,
                                 uint16_t length)
{
    if (length > KMZ_MAX_PAYLOAD) {
        return 0;
    }
    return stuff(buffer, KMZ_FRAME_OFFSET, wrap(buffer + KMZ_FRAME_OFFSET, version, type, flags, seq, length),
                 KMZ_FRAME_BUFFER_SIZE);
}

kmz_frame_status kmz_frame_decode(const uint8_t *block, size_t length, uint8_t *work, size_t work_size,
                                  kmz_frame *frame)
{
    long n;
    uint16_t payload_length, crc;
    if (length > KMZ_MAX_ENCODED_FRAME) {
        return KMZ_FRAME_OVERSIZE;
    }
    n = kmz_cobs_decode(block, length, work, work_size); /* unstuffing never overtakes: work may be block */
    if (n < 0) {
        return KMZ_FRAME_COBS;
    }
    if ((size_t)n < KMZ_HEADER_SIZE + KMZ_CRC_SIZE) {
        return KMZ_FRAME_SHORT;
    }
    payload_length = get16(work + 5);
    if ((size_t)n != KMZ_HEADER_SIZE + (size_t)payload_length + KMZ_CRC_SIZE) {
        return KMZ_FRAME_LENGTH;
    }
    crc = get16(work + n - 2);
    if (kmz_crc16(work, (size_t)n - KMZ_CRC_SIZE, KMZ_CRC16_INIT) != crc) {
        return KMZ_FRAME_CRC;
    }
    frame->version = work[0];
    frame->type = work[1];
    frame->flags = work[2];
    frame->seq = get16(work + 3);
    frame->length = payload_length;
    frame->payload = work + KMZ_HEADER_SIZE;
    return KMZ_FRAME_OK;
}

kmz_frame_status kmz_frame_decode_in_place(uint8_t *block, size_t length, kmz_frame *frame)
{
    return kmz_frame_decode(block, length, block, length, frame);
}

void kmz_receiver_init(kmz_receiver *rx)
{
    rx->used = 0;
    rx->overflowed = 0;
}

void kmz_receiver_feed(kmz_receiver *rx, const uint8_t *data, size_t length, kmz_block_handler on_block,
                       void *context)
{
    size_t i;
    for (i = 0; i < length; i++) {
        if (data[i] == 0) {
            if (rx->overflowed || rx->used) {
                on_block(context, rx->buffer, rx->used, rx->overflowed);
            }
            rx->used = 0;
            rx->overflowed = 0;
        } else if (rx->used < sizeof rx->buffer) {
            rx->buffer[rx->used++] = data[i];
        } else {
            rx->overflowed = 1; /* bounded memory: the over-long run is dropped */
        }
    }
}
