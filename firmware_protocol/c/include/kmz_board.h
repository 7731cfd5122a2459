/*
 * The board side of the protocol: command dispatcher, streaming and calibration storage,
 * over a hardware abstraction the firmware fills in. Portable C99, no heap, no OS.
 *
 * To port: implement the kmz_hal functions for your hardware, fill a kmz_board_config,
 * call kmz_board_init once, kmz_board_receive with every byte from the UART, and
 * kmz_board_poll often (it takes stream samples when they fall due).
 */
#ifndef KMZ_BOARD_H
#define KMZ_BOARD_H

#include "kmz_protocol.h"
#include "kmz_storage.h"

typedef struct {
    int32_t (*read_adc)(void *ctx, uint8_t axis);            /* one conversion of axis 0..2, ADC code */
    void (*write_dac)(void *ctx, uint8_t axis, int32_t code); /* compensation coil current */
    void (*flip_pulse)(void *ctx, uint8_t polarity);          /* 1 SET, 2 RESET: pulse, then settle */
    int32_t (*temperature_mdeg_c)(void *ctx);
    int (*accel_ug)(void *ctx, int32_t out[3]);               /* 0, or -1 when none is fitted */
    int (*nvm_read)(void *ctx, uint32_t address, uint8_t *data, uint32_t length);
    int (*nvm_write)(void *ctx, uint32_t address, const uint8_t *data, uint32_t length);
    int (*nvm_erase)(void *ctx, uint32_t address, uint32_t length);
    void (*delay_us)(void *ctx, uint32_t us);
    uint32_t (*now_us)(void *ctx);                           /* a free-running microsecond counter */
    void (*send)(void *ctx, const uint8_t *data, size_t length); /* bytes to the UART */
    void *ctx;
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
} kmz_board_config;

#define KMZ_BOOT_COUNTER_ADDRESS KMZ_STORAGE_SIZE

typedef struct {
    kmz_hal hal;
    kmz_board_config cfg;
    kmz_receiver rx;
    uint8_t polarity;
    int32_t dac[3];
    uint32_t boot_counter;
    int reset_flag;
    int reset_pending;
    /* the last request and its reply: a repeat is answered again, not executed again */
    uint8_t last_version;
    uint8_t last_type;
    uint16_t last_seq;
    uint16_t last_payload_crc;
    int have_last;
    uint8_t last_reply[KMZ_MAX_ENCODED_FRAME + 1];
    size_t last_reply_length;
    /* streaming */
    int streaming;
    uint8_t stream_mask, stream_flags;
    uint16_t stream_averaging;
    uint32_t stream_period_us, stream_next_us, stream_counter, stream_sent, stream_dropped, stream_first;
    uint16_t stream_count, stream_frame_seq;
    uint32_t stream_since_us;
    uint8_t stream_payload[KMZ_MAX_PAYLOAD];
    size_t stream_used;
    /* I2C: stream samples go to the register file's FIFO instead of frames (returns 0 when full) */
    int (*stream_sink)(void *ctx, uint32_t counter, const uint8_t *sample, uint16_t size);
    void *stream_sink_ctx;
    /* a calibration write in progress */
    int cal_writing;
    uint8_t cal_slot;
    uint16_t cal_length, cal_crc, cal_format, cal_written;
} kmz_board;

void kmz_board_init(kmz_board *board, const kmz_hal *hal, const kmz_board_config *config);
void kmz_board_receive(kmz_board *board, const uint8_t *data, size_t length);
void kmz_board_poll(kmz_board *board);
/* For other front ends (the I2C register file): run one request; reply payload length, or *error set. */
uint16_t kmz_board_execute(kmz_board *board, uint8_t type, const uint8_t *payload, uint16_t length, uint8_t *reply,
                           uint8_t *error, uint16_t *detail);
void kmz_board_power_up(kmz_board *board);

#endif
