/*
 * The ATmega328P firmware under libsimavr, its UART0 on a pseudo-terminal, its front-end parts modelled
 * at their pins (parts.c: ADS1220, DAC8554, flip driver; physics.c behind them): the runner for the tests.
 *
 *   kmz_simavr [-p CONTROL_PORT] [-i I2C_PORT] [-s SCALE] firmware.hex|firmware.elf [eeprom.bin]
 *
 * The first stdout line is the pty's path (pass it to --port), the second `i2c: i2c-tcp://127.0.0.1:PORT`,
 * the part's TWI with the runner as the host's I2C master (twi.c; pass it to --port as well), the third
 * `control: 127.0.0.1:PORT`, the control endpoint (PROTOCOL.md 8; control.c). The simulated part runs at 16 MHz in
 * step with the wall clock (simavr alone runs as fast as it can, which no part does): its UART's bit
 * times, timers, the ADC's conversions and the EEPROM's 3.4 ms writes take their real time. The host's
 * bytes reach the UART at the line's rate, 250000 baud (the pty itself has no rate). simavr counts a
 * parity bit in every byte (11 bits), so its line carries 10/11 of a real one's bytes. With -s SCALE the part's
 * clock runs SCALE times slower than the wall clock (every time it keeps, its line's rate included), for a host
 * that is itself slowed by a loaded machine; `compass-bench conformance --time-scale SCALE` then holds its
 * answers to bounds as many times longer.
 * The image is the Intel HEX file a user flashes (or the .elf it was made from).
 * SIGUSR1 prints "stack_used_bytes N", "violations N" (the parts' protocol broken by the firmware)
 * and the UART's byte counts; SIGTERM ends it, saving the EEPROM to eeprom.bin when given. It exits 3
 * when the firmware broke a part's protocol (each violation is also a stderr line as it happens).
 */
#define _DEFAULT_SOURCE
#define _XOPEN_SOURCE 600
#include <errno.h>
#include <fcntl.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <simavr/avr_eeprom.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_hex.h>

#include "control.h"
#include "parts.h"
#include "physics.h"
#include "twi.h"

#define F_CPU_HZ 16000000u
#define PAINT 0xC5u
#define RAMEND 0x08FFu
#define BYTE_CYCLES (F_CPU_HZ * 11u / 250000u) /* one byte on the part's line (simavr counts 11 bits a byte) */

static volatile sig_atomic_t stop = 0, report = 0;
static void on_term(int sig) { (void)sig; stop = 1; }
static void on_usr1(int sig) { (void)sig; report = 1; }

static int master = -1;
static int xon = 1;
static uint8_t out[1 << 16];
static size_t out_used = 0;
static unsigned long bytes_in = 0, bytes_out = 0;

static void uart_out(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    bytes_out++;
    if (out_used < sizeof out) out[out_used++] = (uint8_t)value; /* the host reads; a pty buffer this big never fills */
}
static void uart_xon(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; xon = 1; }
static void uart_xoff(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; xon = 0; }

/* simavr's own sleep would usleep for the idle time; the loop below keeps the whole run in step instead */
static void no_sleep(avr_t *avr, avr_cycle_count_t how_long) { (void)avr; (void)how_long; }

static double now_s(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

static unsigned stack_used(avr_t *avr)
{
    /* from the top of RAM down to the first 16 painted bytes in a row: never touched below that */
    unsigned addr = RAMEND, run = 0;
    for (;;) {
        if (avr->data[addr] == PAINT) {
            if (++run == 16) return RAMEND - (addr + 15u);
        } else {
            run = 0;
        }
        if (addr == 0x100u) return RAMEND - 0x100u;
        addr--;
    }
}

int main(int argc, char **argv)
{
    elf_firmware_t firmware;
    avr_t *avr;
    struct termios raw;
    int slave;
    uint8_t in[256];
    size_t in_used = 0, in_at = 0;
    double start, behind;
    avr_cycle_count_t next_in = 0;
    avr_eeprom_desc_t ee;
    uint8_t eeprom[1024];
    const char *eeprom_file, *image;
    static kmz_physics physics;
    int control_port = 0, control, i2c_port = 0, i2c, polls = 0, arg = 1;
    double scale = 1.0; /* -s: the wall clock's seconds a second of the part's */
    size_t len;
    while (argc - arg > 2 && argv[arg][0] == '-' && strchr("pis", argv[arg][1]) && argv[arg][2] == '\0') {
        if (argv[arg][1] == 's') scale = atof(argv[arg + 1]);
        else *(argv[arg][1] == 'p' ? &control_port : &i2c_port) = atoi(argv[arg + 1]);
        arg += 2;
    }
    if (argc - arg < 1 || argc - arg > 2 || !(scale >= 1.0 && scale <= 100.0)) {
        fprintf(stderr, "usage: kmz_simavr [-p CONTROL_PORT] [-i I2C_PORT] [-s SCALE 1..100] firmware.hex|firmware.elf "
                        "[eeprom.bin]\n");
        return 2;
    }
    image = argv[arg];
    eeprom_file = argc - arg > 1 ? argv[arg + 1] : NULL;
    memset(&firmware, 0, sizeof firmware);
    len = strlen(image);
    if (len > 4 && strcmp(image + len - 4, ".hex") == 0) {
        uint32_t size = 0, base = 0;
        uint8_t *code = read_ihex_file(image, &size, &base);
        if (!code || base != 0) {
            fprintf(stderr, "kmz_simavr: cannot read %s as Intel HEX flash from address 0\n", image);
            return 1;
        }
        firmware.flash = code;
        firmware.flashsize = size;
        firmware.flashbase = 0;
        strcpy(firmware.mmcu, "atmega328p");
        firmware.frequency = F_CPU_HZ;
    } else if (elf_read_firmware(image, &firmware) != 0) {
        fprintf(stderr, "kmz_simavr: cannot read %s\n", image);
        return 1;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) {
        fprintf(stderr, "kmz_simavr: simavr has no atmega328p\n");
        return 1;
    }
    avr_init(avr);
    avr->log = 0;
    avr->frequency = F_CPU_HZ;
    avr_load_firmware(avr, &firmware);
    avr->frequency = F_CPU_HZ;
    avr->sleep = no_sleep;
    avr->log = 0;
    memset(eeprom, 0xFF, sizeof eeprom);
    if (eeprom_file) {
        FILE *f = fopen(eeprom_file, "rb");
        if (f) {
            if (fread(eeprom, 1, sizeof eeprom, f) != sizeof eeprom) memset(eeprom, 0xFF, sizeof eeprom);
            fclose(f);
        }
    }
    ee.ee = eeprom; ee.offset = 0; ee.size = sizeof eeprom;
    avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &ee); /* erased (or the saved image) at power-up */
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), uart_xoff, NULL);
    kmz_physics_default(&physics);
    parts_init(avr, &physics);
    control = control_open(control_port, &physics);
    if (control < 0) {
        perror("kmz_simavr: control endpoint");
        return 1;
    }
    i2c = twi_open(avr, i2c_port);
    if (i2c < 0) {
        perror("kmz_simavr: I2C endpoint");
        return 1;
    }

    master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) || unlockpt(master)) {
        perror("pty");
        return 1;
    }
    slave = open(ptsname(master), O_RDWR | O_NOCTTY); /* kept open: the master never reads EIO */
    tcgetattr(slave, &raw);
    cfmakeraw(&raw);
    tcsetattr(slave, TCSANOW, &raw);
    fcntl(master, F_SETFL, O_NONBLOCK);
    signal(SIGTERM, on_term);
    signal(SIGINT, on_term);
    signal(SIGUSR1, on_usr1);
    printf("%s\ni2c: i2c-tcp://127.0.0.1:%d\ncontrol: 127.0.0.1:%d\n", ptsname(master), i2c, control);
    fflush(stdout);

    start = now_s();
    while (!stop) {
        int state = cpu_Running;
        avr_cycle_count_t slice = avr->cycle + BYTE_CYCLES / 2u; /* a slice of half a byte time, then the I/O */
        while (avr->cycle < slice && state != cpu_Done && state != cpu_Crashed) state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            fprintf(stderr, "kmz_simavr: the part stopped (state %d) at pc 0x%04x\n", state, avr->pc);
            return 1;
        }
        if (out_used) {
            ssize_t n = write(master, out, out_used);
            if (n > 0) {
                memmove(out, out + n, out_used - (size_t)n);
                out_used -= (size_t)n;
            }
        }
        if (in_at == in_used) {
            ssize_t n = read(master, in, sizeof in);
            in_at = 0;
            in_used = n > 0 ? (size_t)n : 0;
        }
        /* the host's bytes at the line's rate (10 bits a byte), never faster than the part's UART takes them */
        if (in_at == in_used && next_in < avr->cycle) next_in = avr->cycle; /* an idle line saves nothing up */
        while (xon && in_at < in_used && avr->cycle >= next_in) {
            avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT), in[in_at++]);
            bytes_in++;
            next_in += BYTE_CYCLES;
        }
        if (polls % 4 == 0) twi_poll(); /* every 90 us: the host's I2C transfers follow one another closely */
        if (++polls == 45) { /* about every millisecond */
            polls = 0;
            control_poll();
        }
        if (report) {
            report = 0;
            printf("stack_used_bytes %u\n", stack_used(avr));
            printf("violations %lu\n", parts_stats_get()->violations);
            printf("i2c_transfers %lu i2c_nacked %lu\n", twi_stats_get()->transfers, twi_stats_get()->nacked);
            printf("uart_bytes_in %lu uart_bytes_out %lu cycle %llu\n", bytes_in, bytes_out,
                   (unsigned long long)avr->cycle);
            fflush(stdout);
        }
        /* in step with the wall clock: never ahead of it */
        behind = (double)avr->cycle / F_CPU_HZ * scale - (now_s() - start);
        /* ahead: wait, but a host's I2C request ends the wait; while a transfer clocks bytes the part may run up to
         * 20 ms ahead, so a transfer's answer does not wait for a loaded host's oversleeping (the lead is given
         * back when the bus is idle; a target that stretches SCL for a command's work runs in step: real time) */
        if (behind > (twi_clocking() ? 0.020 : 0.0005)) {
            fd_set fds;
            /* clocking: only back under the lead's bound, not the whole lead (no request would end that wait) */
            double wait_s = twi_clocking() ? behind - 0.019 : behind;
            struct timeval tv = {0, (suseconds_t)(wait_s * 1e6)};
            int fd = twi_fd();
            FD_ZERO(&fds);
            if (fd >= 0) FD_SET(fd, &fds);
            if (select(fd + 1, &fds, NULL, NULL, &tv) > 0) twi_poll();
        }
    }
    if (eeprom_file) {
        FILE *f;
        ee.ee = eeprom; ee.offset = 0; ee.size = sizeof eeprom;
        avr_ioctl(avr, AVR_IOCTL_EEPROM_GET, &ee);
        f = fopen(eeprom_file, "wb");
        if (f) {
            fwrite(ee.ee, 1, ee.size, f);
            fclose(f);
        }
    }
    close(slave);
    close(master);
    if (parts_stats_get()->violations) {
        fprintf(stderr, "kmz_simavr: the firmware broke a part's protocol %lu times\n", parts_stats_get()->violations);
        return 3;
    }
    return 0;
}
