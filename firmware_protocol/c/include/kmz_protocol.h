/*
 * KMZ52 compass board protocol, version 1: the framing layer in portable C99.
 * No heap, no operating system: every buffer is the caller's. PROTOCOL.md is normative;
 * the JSON files in ../vectors hold this code to the same bytes as the Python codec.
 */
#ifndef KMZ_PROTOCOL_H
#define KMZ_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#define KMZ_PROTOCOL_VERSION 1u
#define KMZ_HEADER_SIZE 7u
#define KMZ_CRC_SIZE 2u
/* The largest payload this build sends or accepts (PROTOCOL.md 2.4: at most 1024; IDENTIFY's
 * 74-byte reply needs at least 74). A port sets it at build time, -DKMZ_MAX_PAYLOAD=80, and the
 * board advertises it in IDENTIFY; every buffer below is sized from it. */
#ifndef KMZ_MAX_PAYLOAD
#define KMZ_MAX_PAYLOAD 1024u
#endif
#if KMZ_MAX_PAYLOAD < 74 || KMZ_MAX_PAYLOAD > 1024
#error "KMZ_MAX_PAYLOAD must be 74..1024"
#endif
/* The versions a board built from this code speaks (PROTOCOL.md 3.4): version 2 lets a board set its
 * own max_payload; version 1 requires 1024, so a smaller build speaks 2 only (unless told otherwise). */
#define KMZ_PROTOCOL_MAX 2u
#ifndef KMZ_PROTOCOL_MIN
#if KMZ_MAX_PAYLOAD == 1024
#define KMZ_PROTOCOL_MIN 1u
#else
#define KMZ_PROTOCOL_MIN 2u
#endif
#endif
#define KMZ_MAX_RAW_FRAME (KMZ_HEADER_SIZE + KMZ_MAX_PAYLOAD + KMZ_CRC_SIZE)
#define KMZ_COBS_OVERHEAD(n) (1u + (n) / 254u)
#define KMZ_MAX_ENCODED_FRAME (KMZ_MAX_RAW_FRAME + KMZ_COBS_OVERHEAD(KMZ_MAX_RAW_FRAME))
/* A frame buffer for in-place encoding: the payload is written at KMZ_FRAME_PAYLOAD_AT, the header
 * goes in front of it, the CRC after it, and the frame is stuffed in place to the buffer's start
 * (COBS output never overtakes its input when the input starts KMZ_FRAME_OFFSET bytes in). */
#define KMZ_FRAME_OFFSET KMZ_COBS_OVERHEAD(KMZ_MAX_RAW_FRAME)
#define KMZ_FRAME_PAYLOAD_AT (KMZ_FRAME_OFFSET + KMZ_HEADER_SIZE)
#define KMZ_FRAME_BUFFER_SIZE (KMZ_MAX_ENCODED_FRAME + 1u) /* with the delimiter */

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF; check value 0x29B1 over "123456789". */
uint16_t kmz_crc16(const uint8_t *data, size_t length, uint16_t crc);
#define KMZ_CRC16_INIT 0xFFFFu

/* SMBus PEC: CRC-8, poly 0x07, init 0; check value 0xF4 over "123456789". */
uint8_t kmz_crc8_smbus(const uint8_t *data, size_t length, uint8_t crc);

/* COBS. Encode: returns the encoded length (no delimiter), or 0 if out_size is too small.
 * Decode: returns the decoded length, or -1 for a malformed block or a too small buffer. */
size_t kmz_cobs_encode(const uint8_t *in, size_t length, uint8_t *out, size_t out_size);
long kmz_cobs_decode(const uint8_t *in, size_t length, uint8_t *out, size_t out_size);

typedef enum {
    KMZ_FRAME_OK = 0,
    KMZ_FRAME_COBS,     /* not a valid COBS block */
    KMZ_FRAME_SHORT,    /* fewer bytes than a header and a CRC */
    KMZ_FRAME_LENGTH,   /* the header's length disagrees with the frame */
    KMZ_FRAME_CRC,      /* CRC mismatch */
    KMZ_FRAME_OVERSIZE  /* longer than the largest frame */
} kmz_frame_status;

typedef struct {
    uint8_t version;
    uint8_t type;
    uint8_t flags;
    uint16_t seq;
    uint16_t length;
    const uint8_t *payload; /* points into the caller's decode buffer */
} kmz_frame;

/* Wire bytes of a frame, delimiter included; returns their count, or 0 if it does not fit. */
size_t kmz_frame_encode(uint8_t type, uint8_t flags, uint16_t seq, const uint8_t *payload, uint16_t length,
                        uint8_t *out, size_t out_size);

/* In place: the payload (length bytes) already sits at buffer + KMZ_FRAME_PAYLOAD_AT of a
 * KMZ_FRAME_BUFFER_SIZE buffer; returns the wire length (delimiter included) at buffer[0]. */
size_t kmz_frame_encode_in_place(uint8_t *buffer, uint8_t version, uint8_t type, uint8_t flags, uint16_t seq,
                                 uint16_t length);

/* Decode one block (the bytes between two delimiters, delimiter excluded) using `work`
 * (at least KMZ_MAX_RAW_FRAME bytes) to hold the unstuffed frame. */
kmz_frame_status kmz_frame_decode(const uint8_t *block, size_t length, uint8_t *work, size_t work_size,
                                  kmz_frame *frame);
/* The same, unstuffing the block where it lies (no second frame-sized buffer); frame->payload points into it. */
kmz_frame_status kmz_frame_decode_in_place(uint8_t *block, size_t length, kmz_frame *frame);

/* Incremental receiver: feed bytes as they arrive; a complete block is handed to `on_block`.
 * Memory is the struct itself; a run longer than the largest frame is dropped as it arrives. */
typedef void (*kmz_block_handler)(void *context, const uint8_t *block, size_t length, int overflowed);
typedef struct {
    uint8_t buffer[KMZ_MAX_ENCODED_FRAME];
    size_t used;
    int overflowed;
} kmz_receiver;

void kmz_receiver_init(kmz_receiver *rx);
void kmz_receiver_feed(kmz_receiver *rx, const uint8_t *data, size_t length, kmz_block_handler on_block,
                       void *context);

#endif
