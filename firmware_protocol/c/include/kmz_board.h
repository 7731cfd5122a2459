/*
 * The board side of the protocol: command dispatcher, streaming and calibration storage,
 * over a hardware abstraction the firmware fills in. Portable C99, no heap, no OS, 16-bit int safe.
 *
 * To port: implement the kmz_hal functions for your hardware, fill a kmz_board_config,
 * call kmz_board_init once, kmz_board_receive with every byte from the UART, and
 * kmz_board_poll often (it takes stream samples when they fall due and hands waiting frames on).
 * Sizes are set at build time: KMZ_MAX_PAYLOAD (kmz_protocol.h); the storage geometry in kmz_nvm.
 */
#ifndef KMZ_BOARD_H
#define KMZ_BOARD_H

#include "kmz_protocol.h"
#include "kmz_storage.h"

/* send() priorities: a reply overtakes stream frames that wait in the transmit queue (PROTOCOL.md 4.10) */
#define KMZ_SEND_STREAM 0
#define KMZ_SEND_REPLY 1

typedef struct {
    int32_t (*read_adc)(void *ctx, uint8_t axis);            /* one conversion of axis 0..2, ADC code */
    void (*write_dac)(void *ctx, uint8_t axis, int32_t code); /* compensation coil current */
    void (*flip_pulse)(void *ctx, uint8_t polarity);          /* 1 SET, 2 RESET: the pulse (the board waits) */
    int32_t (*temperature_mdeg_c)(void *ctx);
    int (*accel_ug)(void *ctx, int32_t out[3]);               /* 0, or -1 when none is fitted */
    void (*delay_us)(void *ctx, uint32_t us);
    uint32_t (*now_us)(void *ctx);                           /* a free-running microsecond counter */
    /* Queue a whole frame for the UART: 0 when queued, -1 when the queue has no room for all of it
     * (nothing queued). A KMZ_SEND_REPLY frame goes out before queued KMZ_SEND_STREAM frames. */
    int (*send)(void *ctx, const uint8_t *data, uint16_t length, int priority);
    /* Optional, for parts short of RAM: non-NULL when the port sends a reply straight from the board's
     * reply buffer (no copy in a queue); it returns 1 while that reply is still going out, and the board
     * builds no new reply in the buffer until it returns 0. */
    int (*reply_in_flight)(void *ctx);
    /* After the RESET reply: reboot the part (NULL: the board re-runs its power-up in software). The
     * port returns from it only when it cannot reset; it waits for the reply to leave the UART first. */
    void (*reset)(void *ctx);
    kmz_nvm nvm;                                             /* calibration storage and boot log */
    void *ctx;
    /* Optional: the port's fault bits raised since the last call, cleared (a part that did not answer within
     * a bounded wait); nonzero after a request makes the board answer ERROR HARDWARE_FAULT, detail these bits. */
    uint8_t (*fault)(void *ctx);
    /* Optional: 1 while stream frames queued earlier are still waiting for the line (NULL: never). A partly
     * filled frame then keeps filling past its 20 ms until they are out (PROTOCOL.md R4.9-partial-frame), so
     * at full line speed frames leave full and the line carries what the minimum period counts. */
    int (*stream_busy)(void *ctx);
    /* Optional, for parts short of RAM: memory the port lends an I2C stream's FIFO beside the board's stream
     * buffer (its queue for stream frames, which an I2C stream leaves idle): its size in *bytes, or NULL while
     * the port uses it (frames of a serial stream still going out). */
    uint8_t *(*stream_spare)(void *ctx, uint16_t *bytes);
} kmz_hal;

typedef struct {
    char serial_number[17];
    uint8_t firmware[3];
    uint8_t axes_mask;
    uint8_t features;
    uint8_t adc_bits;
    uint8_t dac_bits;
    float adc_full_scale_v;
    float preamp_gain;
    float sensor_supply_v;
    float dac_full_scale_ma;
    float coil_field_factor[3];
    float flip_current_a;
    uint32_t conversion_time_us;
    uint32_t flip_settle_us;
    uint32_t baud; /* the UART's bit rate: a stream's period covers its bytes on the line; 0: USB, no limit */
} kmz_board_config;

typedef struct {
    kmz_hal hal;
    kmz_board_config cfg;
    kmz_receiver rx; /* a request is unstuffed where it arrived */
    uint8_t polarity;
    int32_t dac[3];
    uint32_t boot_counter;
    uint8_t reset_flag, reset_pending;
    kmz_slot_info active; /* the active record, kept: frames carry CAL_VALID without reading storage */
    /* the last request and its reply, encoded where it was built: a repeat is answered again, not executed again */
    uint8_t version; /* of the request being answered */
    uint8_t last_version, last_type, have_last;
    uint16_t last_seq, last_payload_crc;
    uint8_t reply[KMZ_FRAME_BUFFER_SIZE];
    uint16_t reply_length;
    /* streaming: samples go straight into the frame buffer; a frame the queue had no room for waits */
    uint8_t streaming, stream_mask, stream_flags, stream_waiting, stream_version;
    uint16_t stream_averaging, stream_size, stream_per_frame;
    uint32_t stream_period_us, stream_next_us, stream_counter, stream_sent, stream_dropped, stream_first;
    uint16_t stream_count, stream_frame_seq, stream_wire_length, stream_waiting_count;
    uint32_t stream_since_us;
    uint8_t stream[KMZ_FRAME_BUFFER_SIZE];
    /* I2C: stream samples go to the register file's FIFO instead of frames: where the sample of this counter
     * goes (size bytes), or NULL when the FIFO is full (the sample is dropped). Set by an I2C stream's start;
     * a serial STREAM_START takes it away. */
    uint8_t *(*stream_sink)(void *ctx, uint32_t counter, uint16_t size);
    void (*stream_sink_done)(void *ctx); /* the sample is written: the FIFO may hand it out */
    void *stream_sink_ctx;
    uint8_t polling; /* in kmz_board_poll: a poll from inside it (a register read the port serves while a
                      * sample converts) returns at once */
    uint16_t stream_starts; /* streams started since power-up: what else kept in stream[] knows it is gone */
    /* a calibration write in progress; bytes short of a whole word wait in cal_tail */
    uint8_t cal_writing, cal_slot, cal_tail_used;
    uint8_t cal_tail[KMZ_MAX_WORD];
    uint16_t cal_length, cal_crc, cal_format, cal_written, cal_last_offset;
    /* a commit answered while slow memory (nvm.busy) still writes its header: until the memory is idle,
     * CAL_VALID tells what the memory holds, cal_valid_before (PROTOCOL.md 6, R6-busy-commit) */
    uint8_t cal_committing, cal_valid_before;
} kmz_board;

void kmz_board_init(kmz_board *board, const kmz_hal *hal, const kmz_board_config *config);
void kmz_board_receive(kmz_board *board, const uint8_t *data, size_t length);
void kmz_board_poll(kmz_board *board);
/* For other front ends (the I2C register file): run one request; reply payload length, or *error set.
 * reply must hold KMZ_MAX_PAYLOAD bytes. */
uint16_t kmz_board_execute(kmz_board *board, uint8_t type, const uint8_t *payload, uint16_t length, uint8_t *reply,
                           uint8_t *error, uint16_t *detail);
void kmz_board_power_up(kmz_board *board);
/* Whether the memory holds a valid record now (CAL_VALID; a commit whose header slow memory still writes
 * does not count yet: PROTOCOL.md 6, R6-busy-commit). */
uint8_t kmz_board_cal_valid(const kmz_board *board);
/* Whether a request that needs the memory idle would be answered BUSY now (PROTOCOL.md 6: STATUS.BUSY) */
uint8_t kmz_board_memory_busy(const kmz_board *board);
/* The stream's minimum period: conversions and flip settling, and the sample's bytes on the UART. */
uint32_t kmz_board_min_period_us(const kmz_board *board, uint8_t mask, uint8_t stream_flags, uint16_t averaging);

#endif
