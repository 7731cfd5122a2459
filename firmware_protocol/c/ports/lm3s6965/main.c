/*
 * The board firmware on a Cortex-M3: the TI/Luminary LM3S6965 as QEMU's lm3s6965evb emulates it.
 *
 * UART0 (the protocol): receive by interrupt into a ring; transmit from two queues, replies before
 * stream frames (switching only between frames), paced by the 1 kHz SysTick at the configured baud rate
 * (QEMU's UART sends at once, a real one at 115200 does not: pacing here makes a fast stream overrun
 * and drop as on the real part). UART1: a console for the emulated sensor ("heading 30") and the
 * memory figures ("stack"). Calibration flash: a RAM model that enforces page erase and word programming.
 */
#include <stdint.h>
#include <string.h>

#include "flash_model.h"
#include "kmz_board.h"
#include "port.h"
#include "sensor_model.h"

#define REG(a) (*(volatile uint32_t *)(uintptr_t)(a))
#define UART0 0x4000C000u
#define UART1 0x4000D000u
#define UART_DR 0x000u
#define UART_FR 0x018u
#define UART_IBRD 0x024u
#define UART_FBRD 0x028u
#define UART_LCRH 0x02Cu
#define UART_CTL 0x030u
#define UART_IM 0x038u
#define UART_ICR 0x044u
#define FR_RXFE 0x10u
#define FR_TXFF 0x20u
#define SYSCTL_RCGC1 0x400FE104u
#define NVIC_ISER0 0xE000E100u
#define SYST_CSR 0xE000E010u
#define SYST_RVR 0xE000E014u
#define SYST_CVR 0xE000E018u
#define SCB_AIRCR 0xE000ED0Cu

#define SYSCLK_HZ 12500000u /* QEMU's model at reset: 200 MHz PLL / 16 (RCC SYSDIV) */
#define TICK_HZ 1000u
#define BAUD 115200u
#define UART_FIFO 16u /* bytes of the LM3S6965 UART's transmit FIFO */

#ifndef TX_QUEUE
#define TX_QUEUE (KMZ_FRAME_BUFFER_SIZE + 1u) /* each queue holds one largest frame */
#endif
#ifndef RX_RING
#define RX_RING 128u
#endif

/* --- time ------------------------------------------------------------------------------------ */
static volatile uint32_t ticks;

static uint32_t now_us(void *ctx)
{
    uint32_t t, v;
    (void)ctx;
    do {
        t = ticks;
        v = REG(SYST_CVR);
    } while (t != ticks);
    return t * (1000000u / TICK_HZ) + (SYSCLK_HZ / TICK_HZ - 1u - v) / (SYSCLK_HZ / 1000000u);
}

/* Between two readings of SysTick a few instructions in RAM: a device register costs the emulator far more
 * than an instruction (under QEMU's instruction counter most of all), a few cycles cost the part at most 2 us. */
static void delay_us(void *ctx, uint32_t us)
{
    uint32_t start = now_us(ctx);
    volatile uint32_t spin;
    while ((uint32_t)(now_us(ctx) - start) < us) {
        for (spin = 0; spin < 4u; spin++) {
        }
    }
}

/* --- UART0: receive ring, two transmit queues ---------------------------------------------------- */
typedef struct {
    uint8_t data[TX_QUEUE];
    volatile uint16_t head, tail; /* head: the pacer's, tail: send()'s */
} queue;

static queue replies, frames;
static uint8_t rx_ring[RX_RING];
static volatile uint16_t rx_head, rx_tail;
static volatile uint32_t rx_held; /* the receive interrupt is off because the ring was full */
static uint32_t tx_credit;        /* bytes the line could have carried, times 10 * TICK_HZ */
static uint8_t stream_mid_frame;  /* a stream frame is half on the wire: finish it first */
static volatile uint32_t tx_bytes;

static uint16_t used(const queue *q) { return (uint16_t)((q->tail + TX_QUEUE - q->head) % TX_QUEUE); }

static int send(void *ctx, const uint8_t *data, uint16_t length, int priority)
{
    queue *q = priority == KMZ_SEND_REPLY ? &replies : &frames;
    uint16_t tail = q->tail, i;
    (void)ctx;
    if ((uint32_t)used(q) + length > TX_QUEUE - 1u) return -1; /* no room: nothing queued */
    for (i = 0; i < length; i++) {
        q->data[tail] = data[i];
        tail = (uint16_t)((tail + 1u) % TX_QUEUE);
    }
    q->tail = tail; /* published after the bytes */
    return 0;
}

/* stream frames queued earlier still wait for the line: a partly filled frame keeps filling */
static int stream_busy(void *ctx)
{
    (void)ctx;
    return frames.head != frames.tail;
}

static int next_byte(uint8_t *byte)
{
    queue *q;
    if (!stream_mid_frame && replies.head != replies.tail) q = &replies;
    else if (frames.head != frames.tail) q = &frames;
    else return 0;
    *byte = q->data[q->head];
    q->head = (uint16_t)((q->head + 1u) % TX_QUEUE);
    if (q == &frames) stream_mid_frame = *byte != 0;
    return 1;
}

void systick_handler(void)
{
    uint8_t byte;
    ticks++;
    tx_credit += BAUD; /* per tick the line carries BAUD / 10 / TICK_HZ bytes */
    while (tx_credit >= 10u * TICK_HZ && !(REG(UART0 + UART_FR) & FR_TXFF)) {
        if (!next_byte(&byte)) {
            /* an idle line saves nothing up beyond the UART's FIFO, which keeps the line busy while the next
             * frame is handed on: the pacer sends once a tick, the part's FIFO drains in between */
            tx_credit = tx_credit > UART_FIFO * 10u * TICK_HZ ? UART_FIFO * 10u * TICK_HZ : tx_credit;
            break;
        }
        REG(UART0 + UART_DR) = byte;
        tx_credit -= 10u * TICK_HZ;
        tx_bytes++;
    }
}

void uart0_handler(void)
{
    uint16_t next;
    while (!(REG(UART0 + UART_FR) & FR_RXFE)) {
        next = (uint16_t)((rx_tail + 1u) % RX_RING);
        if (next == rx_head) { /* full: leave the rest in the UART's FIFO until the loop has read */
            REG(UART0 + UART_IM) = 0;
            rx_held++;
            break;
        }
        rx_ring[rx_tail] = (uint8_t)REG(UART0 + UART_DR);
        rx_tail = next;
    }
    REG(UART0 + UART_ICR) = 0x7F0u;
}

static uint16_t rx_take(uint8_t *out, uint16_t size)
{
    uint16_t n = 0;
    while (n < size && rx_head != rx_tail) {
        out[n++] = rx_ring[rx_head];
        rx_head = (uint16_t)((rx_head + 1u) % RX_RING);
    }
    if (n) REG(UART0 + UART_IM) = 0x50u; /* RX and RX-timeout interrupts (again) */
    return n;
}


/* --- the sensor and its HAL -------------------------------------------------------------------- */
static kmz_sensor_model sensor;
static uint32_t conversion_us = 100u;

static int32_t read_adc(void *ctx, uint8_t axis)
{
    delay_us(ctx, conversion_us); /* a conversion takes its time */
    return kmz_sensor_model_convert(&sensor, axis);
}

static void write_dac(void *ctx, uint8_t axis, int32_t code) { (void)ctx; sensor.dac[axis] = code; }
static void flip_pulse(void *ctx, uint8_t polarity) { (void)ctx; sensor.magnetisation = polarity == 1 ? 1 : -1; }
static int32_t temperature(void *ctx) { (void)ctx; return (int32_t)sensor.temperature_cdeg * 10; }
static int accel(void *ctx, int32_t out[3]) { (void)ctx; (void)out; return -1; }

static void reset(void *ctx)
{
    uint32_t since = now_us(ctx);
    frames.head = frames.tail; /* the stream is over; the RESET reply goes out first */
    while (replies.head != replies.tail && (uint32_t)(now_us(ctx) - since) < 200000u) {
    }
    delay_us(ctx, 200u); /* the last byte leaves the shift register */
    port_keep_stack_mark(); /* the stack is repainted at boot: its peak so far is kept */
    REG(SCB_AIRCR) = 0x05FA0004u; /* SYSRESETREQ */
    for (;;) {
    }
}

/* 1 KiB pages, 4-byte words: slot 0, slot 1, a two-page boot log, the settings page */
#define PAGE 1024u
__attribute__((section(".flash_model"))) static uint8_t flash_memory[5u * PAGE + 8u];
static kmz_flash_model flash;

/* --- console (UART1, polled) --------------------------------------------------------------------- */
static char line[48];
static uint8_t line_used;

static void console_write(const char *s)
{
    while (*s) {
        while (REG(UART1 + UART_FR) & FR_TXFF) {
        }
        REG(UART1 + UART_DR) = (uint8_t)*s++;
    }
}

static void console_number(uint32_t v)
{
    char digits[11];
    int n = 0;
    do { digits[n++] = (char)('0' + v % 10u); v /= 10u; } while (v);
    while (n) {
        char s[2] = {digits[--n], 0};
        console_write(s);
    }
}

static kmz_board board;

static void console_poll(void)
{
    char c;
    while (!(REG(UART1 + UART_FR) & FR_RXFE)) {
        c = (char)REG(UART1 + UART_DR);
        if (c == '\r') continue;
        if (c != '\n') {
            if (line_used < sizeof line - 1u) line[line_used++] = c;
            continue;
        }
        line[line_used] = 0;
        line_used = 0;
        if (strcmp(line, "stack") == 0) {
            console_write("stack_used_bytes ");
            console_number(port_stack_high_water());
            console_write("\n");
        } else if (strcmp(line, "stats") == 0) {
            console_write("tx_bytes ");
            console_number(tx_bytes);
            console_write(" rx_held ");
            console_number(rx_held);
            console_write(" flash_refused ");
            console_number(flash.refused);
            console_write(" now_us ");
            console_number(now_us(NULL)); /* the part's clock: against the host's, how far QEMU's time falls behind */
            console_write("\n");
        } else if (strncmp(line, "flash_fail ", 11) == 0) { /* the flash controller refuses from the Nth call on */
            uint32_t n = 0;
            const char *d = line + 11;
            while (*d >= '0' && *d <= '9') n = n * 10u + (uint32_t)(*d++ - '0');
            flash.fail_after = flash.operations + n;
            console_write("ok\n");
        } else if (strcmp(line, "flash_ok") == 0) {
            flash.fail_after = 0;
            console_write("ok\n");
        } else if (kmz_sensor_model_command(&sensor, line) == 0) {
            console_write("ok\n");
        } else {
            console_write("error: heading DEG | field X Y Z | offset X Y Z | flash_fail N | flash_ok | stack | stats\n");
        }
    }
}

static void uart_init(uint32_t base)
{
    REG(base + UART_CTL) = 0;
    REG(base + UART_IBRD) = SYSCLK_HZ / (16u * BAUD);                                  /* 6 */
    REG(base + UART_FBRD) = ((SYSCLK_HZ % (16u * BAUD)) * 64u + 8u * BAUD) / (16u * BAUD); /* 50 */
    REG(base + UART_LCRH) = 0x70u; /* 8N1, FIFOs on */
    REG(base + UART_CTL) = 0x301u; /* RXE, TXE, UARTEN */
}

int main(void)
{
    static const kmz_board_config config = {"LM3S-QEMU-0001", {0, 2, 0}, 0x03, 0x06, 16, 16, 2.048f, 100.0f, 5.0f,
                                            10.0f, {22.0f, 22.0f, 0.0f}, 1.0f, 100, 50, BAUD};
    kmz_hal hal;
    uint8_t bytes[16];
    uint16_t n;
    REG(SYSCTL_RCGC1) |= 0x3u; /* UART0, UART1 clocks */
    uart_init(UART0);
    uart_init(UART1);
    REG(UART0 + UART_IM) = 0x50u;
    REG(NVIC_ISER0) = 1u << 5;
    REG(SYST_RVR) = SYSCLK_HZ / TICK_HZ - 1u;
    REG(SYST_CVR) = 0;
    REG(SYST_CSR) = 0x7u; /* processor clock, interrupt, enable */
    kmz_sensor_model_init(&sensor);
    kmz_flash_model_init(&flash, flash_memory, sizeof flash_memory);
    memset(&hal, 0, sizeof hal);
    hal.read_adc = read_adc;
    hal.write_dac = write_dac;
    hal.flip_pulse = flip_pulse;
    hal.temperature_mdeg_c = temperature;
    hal.accel_ug = accel;
    hal.delay_us = delay_us;
    hal.now_us = now_us;
    hal.send = send;
    hal.stream_busy = stream_busy;
    hal.reset = reset;
    kmz_flash_model_nvm(&flash, &hal.nvm, PAGE, 4, PAGE, 2u * PAGE);
    kmz_board_init(&board, &hal, &config);
    console_write("kmz board ready\n");
    for (;;) {
        n = rx_take(bytes, sizeof bytes);
        if (n) kmz_board_receive(&board, bytes, n);
        kmz_board_poll(&board);
        console_poll();
        if (!n && rx_head == rx_tail) __asm__ volatile("wfi"); /* the next tick or byte wakes us */
    }
}
