/* Frames: header, payload, CRC, stuffed and delimited (PROTOCOL.md 2). */
#include "kmz_protocol.h"

size_t kmz_frame_encode(uint8_t type, uint8_t flags, uint16_t seq, const uint8_t *payload, uint16_t length,
                        uint8_t *out, size_t out_size)
{
    uint8_t raw[KMZ_MAX_RAW_FRAME];
    size_t n, i, encoded;
    uint16_t crc;
    if (length > KMZ_MAX_PAYLOAD) {
        return 0;
    }
    raw[0] = (uint8_t)KMZ_PROTOCOL_VERSION;
    raw[1] = type;
    raw[2] = flags;
    raw[3] = (uint8_t)(seq & 0xFFu);
    raw[4] = (uint8_t)(seq >> 8);
    raw[5] = (uint8_t)(length & 0xFFu);
    raw[6] = (uint8_t)(length >> 8);
    for (i = 0; i < length; i++) {
        raw[KMZ_HEADER_SIZE + i] = payload[i];
    }
    n = KMZ_HEADER_SIZE + length;
    crc = kmz_crc16(raw, n, KMZ_CRC16_INIT);
    raw[n++] = (uint8_t)(crc & 0xFFu);
    raw[n++] = (uint8_t)(crc >> 8);
    if (out_size < 2) {
        return 0;
    }
    encoded = kmz_cobs_encode(raw, n, out, out_size - 1);
    if (encoded == 0) {
        return 0;
    }
    out[encoded] = 0;
    return encoded + 1;
}

kmz_frame_status kmz_frame_decode(const uint8_t *block, size_t length, uint8_t *work, size_t work_size,
                                  kmz_frame *frame)
{
    long n;
    uint16_t payload_length, crc;
    if (length > KMZ_MAX_ENCODED_FRAME) {
        return KMZ_FRAME_OVERSIZE;
    }
    n = kmz_cobs_decode(block, length, work, work_size);
    if (n < 0) {
        return KMZ_FRAME_COBS;
    }
    if ((size_t)n < KMZ_HEADER_SIZE + KMZ_CRC_SIZE) {
        return KMZ_FRAME_SHORT;
    }
    payload_length = (uint16_t)(work[5] | (work[6] << 8));
    if ((size_t)n != KMZ_HEADER_SIZE + payload_length + KMZ_CRC_SIZE) {
        return KMZ_FRAME_LENGTH;
    }
    crc = (uint16_t)(work[n - 2] | (work[n - 1] << 8));
    if (kmz_crc16(work, (size_t)n - KMZ_CRC_SIZE, KMZ_CRC16_INIT) != crc) {
        return KMZ_FRAME_CRC;
    }
    frame->version = work[0];
    frame->type = work[1];
    frame->flags = work[2];
    frame->seq = (uint16_t)(work[3] | (work[4] << 8));
    frame->length = payload_length;
    frame->payload = work + KMZ_HEADER_SIZE;
    return KMZ_FRAME_OK;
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
