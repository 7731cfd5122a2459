/*
 * The board firmware on an 8-bit part: the ATmega328P of an Arduino Uno (16 MHz, 2 KiB SRAM, 1 KiB EEPROM),
 * tested under simavr (sim/kmz_simavr) on the very .hex a user flashes. The front end (frontend.c: an
 * ADS1220 ADC, a DAC8554 DAC, the flip driver) is described in README.md; no sensor model is linked.
 *
 * max_payload 140 (set at build time, advertised in IDENTIFY), so every frame buffer is 151 bytes; 7 stream samples a frame keep a 2 ms stream well inside the line.
 * UART0 at 250000 baud (U2X, UBRR 7; exact at 16 MHz): receive by interrupt into a ring; transmit by the data-register-empty
 * interrupt, replies straight from the board's reply buffer (no copy) before the stream queue's frames
 * (between frames). Timer1: a 1 kHz tick and a
 * 0.5 us counter. Calibration storage: the EEPROM, two slots of 16 + 464 bytes, the boot counter log and
 * the settings byte; an EEPROM byte takes 3.4 ms, so writes are queued and done by the EEPROM-ready
 * interrupt while the board answers BUSY to requests that need the memory (PROTOCOL.md 6).
 */
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <stdint.h>
#include <string.h>

#include "kmz_board.h"
#include "kmz_i2c.h"
#include "frontend.h"
#include "twi_target.h"

#define BAUD 250000u /* exact at 16 MHz (U2X, UBRR 7): twice the bytes a 115200 line carries */
#define TX_QUEUE (KMZ_FRAME_BUFFER_SIZE + 1u)
#define RX_RING 32u
#define EE_QUEUE (KMZ_MAX_PAYLOAD + 8u) /* a whole CAL_WRITE_DATA chunk and its record header */
#define SLOT 480u /* 16 + cal_capacity 464: two slots, a 32-byte log and the settings byte fit 1 KiB */
#define LOG 32u
#define STACK_PAINT 0xC5u
/* one conversion as the board sees it, the figure the stream's minimum period is built from: the ADS1220's
 * 0.52 ms and the 0.03 ms of SPI frames around it (0.55 ms measured under kmz_simavr), plus the sample's
 * share of the frame's CRC and COBS, the UART's interrupts, the host's feedback requests between samples and
 * the temperature conversion every 100 ms (a flipped two-axis stream measured 3.05 ms a sample, against the
 * 4 x 0.83 + 2 x 0.05 = 3.42 ms advertised: README.md, "Stream rate") */
#define CONVERSION_US 830u

/* --- time ------------------------------------------------------------------------------------ */
static volatile uint32_t ticks;

ISR(TIMER1_COMPA_vect) { ticks++; }

uint32_t port_now_us(void)
{
    uint32_t t;
    uint16_t c;
    uint8_t s = SREG;
    cli();
    t = ticks;
    c = TCNT1;
    if ((TIFR1 & _BV(OCF1A)) && c < 1000u) t++; /* the tick is due but not taken yet */
    SREG = s;
    return t * 1000u + c / 2u;
}

static uint32_t now_us(void *ctx)
{
    (void)ctx;
    return port_now_us();
}

static void delay_us(void *ctx, uint32_t us)
{
    uint32_t start = now_us(ctx);
    while ((uint32_t)(now_us(ctx) - start) < us) {
        port_waiting();
    }
}

/* --- UART ---------------------------------------------------------------------------------- */
typedef struct {
    uint8_t data[TX_QUEUE];
    volatile uint8_t head, tail;
} queue;

static queue frames;
static const uint8_t *volatile reply_at; /* replies go straight from the board's buffer: no copy, no queue */
static volatile uint16_t reply_left;
static uint8_t rx_ring[RX_RING];
static volatile uint8_t rx_head, rx_tail;
static volatile uint16_t rx_overrun;
static uint8_t stream_mid_frame;

static uint8_t used(const queue *q)
{
    uint8_t head = q->head, tail = q->tail;
    return (uint8_t)(tail >= head ? (unsigned)(tail - head) : (unsigned)tail + TX_QUEUE - head);
}
/* the next index in the ring: a compare, not a modulo (an 8-bit part divides in a 100-cycle routine) */
static uint8_t next_at(uint8_t i) { return (uint8_t)(i + 1u == TX_QUEUE ? 0u : i + 1u); }

static int send(void *ctx, const uint8_t *data, uint16_t length, int priority)
{
    queue *q = &frames;
    uint8_t tail = q->tail;
    uint16_t i;
    (void)ctx;
    if (priority == KMZ_SEND_REPLY) {
        if (reply_left) return -1; /* the last one is still going out */
        cli();
        reply_at = data;
        reply_left = length;
        UCSR0B |= _BV(UDRIE0);
        sei();
        return 0;
    }
    if ((uint16_t)used(q) + length > TX_QUEUE - 1u) return -1;
    for (i = 0; i < length; i++) {
        q->data[tail] = data[i];
        tail = next_at(tail);
    }
    q->tail = tail;
    UCSR0B |= _BV(UDRIE0);
    return 0;
}

ISR(USART_UDRE_vect)
{
    queue *q = &frames;
    uint8_t byte;
    if (!stream_mid_frame && reply_left) {
        UDR0 = *reply_at;
        reply_at = reply_at + 1;
        reply_left--;
        return;
    }
    if (frames.head == frames.tail) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    byte = q->data[q->head];
    q->head = next_at(q->head);
    if (q == &frames) stream_mid_frame = byte != 0;
    UDR0 = byte;
}

/* An I2C stream's FIFO may use the stream-frame queue while no frame waits in it (kmz_hal.stream_spare) */
static uint8_t *stream_spare(void *ctx, uint16_t *bytes)
{
    (void)ctx;
    if (frames.head != frames.tail || stream_mid_frame) return NULL;
    *bytes = sizeof frames.data;
    return frames.data;
}

static int reply_in_flight(void *ctx)
{
    (void)ctx;
    return reply_left != 0;
}

ISR(USART_RX_vect)
{
    uint8_t byte = UDR0, next = (uint8_t)((rx_tail + 1u) % RX_RING);
    if (next == rx_head) { rx_overrun++; return; } /* the loop fell behind: the byte is lost, as on the part */
    rx_ring[rx_tail] = byte;
    rx_tail = next;
}

/* --- EEPROM: queued writes --------------------------------------------------------------------- */
static uint8_t ee_queue[EE_QUEUE]; /* records: address (2 bytes), length, bytes */
static volatile uint8_t ee_head, ee_tail;
static uint16_t ee_address;
static uint8_t ee_left;

static uint8_t ee_used(void) { return (uint8_t)((ee_tail + EE_QUEUE - ee_head) % EE_QUEUE); }
static uint8_t ee_take(void)
{
    uint8_t v = ee_queue[ee_head];
    ee_head = (uint8_t)((ee_head + 1u) % EE_QUEUE);
    return v;
}

/* Start the next queued byte's write, or note that the memory is idle. Interrupts are off. */
static volatile uint8_t ee_writing;
static void ee_next(void)
{
    uint8_t value;
    for (;;) {
        if (!ee_left) {
            if (ee_head == ee_tail) {
                EECR &= (uint8_t)~_BV(EERIE);
                ee_writing = 0;
                return;
            }
            ee_address = ee_take();
            ee_address = (uint16_t)(ee_address | (uint16_t)((uint16_t)ee_take() << 8));
            ee_left = ee_take();
            continue;
        }
        value = ee_take();
        ee_left--;
        EEAR = ee_address++;
        EECR |= _BV(EERE);
        if (EEDR == value) continue; /* already there: no write, no wear */
        EEDR = value;
        EECR = (uint8_t)(_BV(EERIE) | _BV(EEMPE)); /* erase and write, 3.4 ms; the timed sequence holds with */
        EECR |= _BV(EEPE);                         /* interrupts off */
        ee_writing = 1;
        return;
    }
}

ISR(EE_READY_vect) { ee_next(); } /* the last write is done */

static int ee_busy(void *ctx)
{
    (void)ctx;
    return ee_head != ee_tail || ee_left || ee_writing;
}

/* Every wait for the EEPROM bounded: the whole queue drains in EE_QUEUE x 3.4 ms = 0.5 s; twice that, and a
 * memory that never signals ready is a STORAGE_ERROR, not a hang. */
#define EE_WAIT_US 1000000ul

static int ee_queue_write(uint16_t address, const uint8_t *data, uint8_t length, uint8_t fill)
{
    uint8_t i;
    uint32_t since = port_now_us();
    if ((uint16_t)length + 3u > EE_QUEUE - 1u) return -1; /* never fits */
    while ((uint16_t)ee_used() + length + 3u > EE_QUEUE - 1u) { /* the interrupt makes room */
        if ((uint32_t)(port_now_us() - since) > EE_WAIT_US) return -1;
    }
    {
        uint8_t t = ee_tail;
        ee_queue[t] = (uint8_t)address; t = (uint8_t)((t + 1u) % EE_QUEUE);
        ee_queue[t] = (uint8_t)(address >> 8); t = (uint8_t)((t + 1u) % EE_QUEUE);
        ee_queue[t] = length; t = (uint8_t)((t + 1u) % EE_QUEUE);
        for (i = 0; i < length; i++) {
            ee_queue[t] = data ? data[i] : fill;
            t = (uint8_t)((t + 1u) % EE_QUEUE);
        }
        ee_tail = t;
    }
    {
        uint8_t sreg = SREG;
        cli();
        if (!ee_writing) ee_next(); /* idle: start it here (the ready interrupt comes when a write ends) */
        SREG = sreg;
    }
    return 0;
}

static int ee_read(void *ctx, uint32_t address, uint8_t *data, uint16_t length)
{
    uint32_t since = port_now_us();
    if (address + length > 1024u) return -1;
    while (ee_busy(ctx)) { /* reads see every queued write */
        if ((uint32_t)(port_now_us() - since) > EE_WAIT_US) return -1;
    }
    eeprom_read_block(data, (const void *)(uintptr_t)address, length);
    return 0;
}

static int ee_erase(void *ctx, uint32_t address)
{
    (void)ctx;
    if (address >= 1024u) return -1;
    return ee_queue_write((uint16_t)address, NULL, 1, 0xFF);
}

static int ee_program(void *ctx, uint32_t address, const uint8_t *data, uint16_t length)
{
    (void)ctx;
    if (address + length > 1024u) return -1;
    while (length) {
        uint8_t n = (uint8_t)(length > EE_QUEUE - 4u ? EE_QUEUE - 4u : length); /* what one queue record holds */
        if (ee_queue_write((uint16_t)address, data, n, 0)) return -1;
        address += n; data += n; length = (uint16_t)(length - n);
    }
    return 0;
}

/* --- the front end (frontend.c) ----------------------------------------------------------------- */
static int32_t read_adc(void *ctx, uint8_t axis) { (void)ctx; return frontend_read_adc(axis); }
static void write_dac(void *ctx, uint8_t axis, int32_t code) { (void)ctx; frontend_write_dac(axis, code); }
static void flip_pulse(void *ctx, uint8_t polarity) { (void)ctx; frontend_flip(polarity); }
static int32_t temperature(void *ctx) { (void)ctx; return frontend_temperature_mdeg_c(); }
static int accel(void *ctx, int32_t out[3]) { (void)ctx; (void)out; return -1; }
static uint8_t fault(void *ctx) { (void)ctx; return frontend_fault(); }

/* Set before the watchdog RESET: the boot after it does not repaint the stack, so the painted
 * high-water mark the runner reads keeps the peaks of every boot (a RESET must not hide one).
 * In .noinit (not zeroed at start-up); a power-up leaves it random, and a false match only overstates. */
#define KEEP_STACK_MARK 0x6B6D7A31ul
__attribute__((section(".noinit"))) static uint32_t keep_stack_mark;

static void reset(void *ctx)
{
    uint32_t since = now_us(ctx);
    frames.head = frames.tail;
    while ((reply_left || ee_busy(ctx)) && (uint32_t)(now_us(ctx) - since) < 2000000u) {
    }
    delay_us(ctx, 200u); /* the last byte leaves the shift register */
    keep_stack_mark = KEEP_STACK_MARK;
    wdt_enable(WDTO_15MS);
    for (;;) {
    }
}

static kmz_board board;
static kmz_i2c_target i2c; /* PROTOCOL.md 7 on the TWI (PC4 SDA, PC5 SCL): the same board as an I2C target */
static kmz_twi twi;

ISR(TWI_vect) { kmz_twi_interrupt(&twi); }

/* While a stream sample converts, the host's plain register transfers (STATUS, the FIFO, the configuration
 * registers: no part, no storage, no command's work) are served: a stream's samples are drained while the next
 * one converts. Only then: inside a request's waits a nested one would take that request's fault bits. */
void port_waiting(void)
{
    if (board.polling && kmz_twi_deferred_plain(&twi)) kmz_twi_service(&twi);
}

/* The configuration built here, not kept as initialised data: a const struct would sit in RAM twice. */
static void __attribute__((noinline)) start_board(const kmz_hal *hal)
{
    kmz_board_config c;
    memset(&c, 0, sizeof c);
    memcpy(c.serial_number, "M328P-SIM-0001", 15);
    c.firmware[1] = 2;
    c.axes_mask = 0x03;
    c.features = 0x06; /* temperature sensor, calibration storage */
    /* the figures follow from the parts (README.md) */
    c.adc_bits = 24;                /* ADS1220 */
    c.dac_bits = 16;                /* DAC8554 */
    c.adc_full_scale_v = 2.048f;    /* its internal reference, gain 1 */
    c.preamp_gain = 100.0f;         /* INA333, R_G 1.01 kOhm: 1 + 100 kOhm / R_G */
    c.sensor_supply_v = 5.0f;
    c.dac_full_scale_ma = 10.0f;    /* 2.5 V reference, x2 - 2.5 V, 250 Ohm sense resistor: +/-10 mA */
    c.coil_field_factor[0] = c.coil_field_factor[1] = 22.0f; /* KMZ52 compensation coil, (A/m)/mA typical */
    c.flip_current_a = 1.0f;        /* the flip driver's current limit */
    c.conversion_time_us = CONVERSION_US;
    c.flip_settle_us = 50;
    c.baud = BAUD;
    kmz_board_init(&board, hal, &c);
}

/* The hardware layer and both links, built here: the hal is copied into the board, so main's frame (on every
 * path's stack) does not keep it. */
static void __attribute__((noinline)) start_links(void)
{
    kmz_hal hal;
    memset(&hal, 0, sizeof hal);
    hal.read_adc = read_adc;
    hal.write_dac = write_dac;
    hal.flip_pulse = flip_pulse;
    hal.temperature_mdeg_c = temperature;
    hal.accel_ug = accel;
    hal.delay_us = delay_us;
    hal.now_us = now_us;
    hal.send = send;
    hal.reply_in_flight = reply_in_flight;
    hal.stream_spare = stream_spare;
    hal.reset = reset;
    hal.fault = fault;
    hal.nvm.read = ee_read;
    hal.nvm.erase_page = ee_erase;
    hal.nvm.program = ee_program;
    hal.nvm.busy = ee_busy;
    hal.nvm.page_size = 1;
    hal.nvm.word_size = 1;
    hal.nvm.rewritable = 1;
    hal.nvm.slot_size = SLOT;
    hal.nvm.log_size = LOG;
    start_board(&hal);
    kmz_i2c_init(&i2c, &board, KMZ_I2C_DEFAULT_ADDRESS);
    kmz_twi_init(&twi, &i2c);
}

int main(void)
{
    uint8_t bytes[8], n;
    extern uint8_t __heap_start;
    uint8_t *p;
    MCUSR = 0; /* a watchdog reset leaves the watchdog running (15 ms: long enough to get here) */
    wdt_disable();
    if (keep_stack_mark != KEEP_STACK_MARK) { /* a power-up: paint; after a RESET the old marks stay */
        for (p = &__heap_start; p < (uint8_t *)SP - 32; p++) *p = STACK_PAINT; /* the runner reads the high-water mark */
    }
    keep_stack_mark = 0;
    UCSR0A = _BV(U2X0); /* before UBRR0: simavr takes the rate when UBRR0 is written */
    UCSR0C = (uint8_t)(_BV(UCSZ01) | _BV(UCSZ00));
    UBRR0 = 7; /* 16 MHz / (8 * 8) = 250000 baud exactly */
    UCSR0B = (uint8_t)(_BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0));
    TCCR1A = 0;
    TCCR1B = (uint8_t)(_BV(WGM12) | _BV(CS11)); /* CTC, 2 MHz */
    OCR1A = 1999;
    TIMSK1 = _BV(OCIE1A);
    sei();
    frontend_init();
    start_links();
    SMCR = 0; /* sleep mode: idle (the UART and Timer1 run and wake the part) */
    for (;;) {
        n = 0;
        while (n < sizeof bytes && rx_head != rx_tail) {
            bytes[n++] = rx_ring[rx_head];
            rx_head = (uint8_t)((rx_head + 1u) % RX_RING);
        }
        if (n) kmz_board_receive(&board, bytes, n);
        if (twi.deferred) kmz_twi_service(&twi); /* a write message to run or a read to load: SCL is held meanwhile */
        kmz_board_poll(&board);
        cli();
        if (rx_head == rx_tail && !twi.deferred) {
            sleep_enable();
            sei();
            sleep_cpu(); /* the next tick, byte or TWI event wakes us */
            sleep_disable();
        }
        sei();
    }
}
