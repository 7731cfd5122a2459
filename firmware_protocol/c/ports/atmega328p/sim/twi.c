/* The ATmega328P's TWI at register level and the host's I2C master over TCP, for kmz_simavr (twi.h). */
#define _DEFAULT_SOURCE
#include "twi.h"

#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>

#include <simavr/sim_cycle_timers.h>
#include <simavr/sim_interrupts.h>
#include <simavr/sim_io.h>

#include "parts.h"

/* the TWI's data-space addresses and TWCR's bits (ATmega328P datasheet, 22.9) */
#define TWBR 0xB8u
#define TWSR 0xB9u
#define TWAR 0xBAu
#define TWDR 0xBBu
#define TWCR 0xBCu
#define TWAMR 0xBDu
#define TWINT 0x80u
#define TWEA 0x40u
#define TWSTA 0x20u
#define TWSTO 0x10u
#define TWWC 0x08u
#define TWEN 0x04u
#define TWIE 0x01u
#define TWI_VECTOR 24u

/* slave status codes (tables 22-4 and 22-5) */
#define SR_SLA_W 0x60u
#define SR_GENERAL 0x70u
#define SR_DATA_ACK 0x80u
#define SR_DATA_NACK 0x88u
#define SR_GENERAL_DATA_ACK 0x90u
#define SR_GENERAL_DATA_NACK 0x98u
#define SR_STOP 0xA0u
#define ST_SLA_R 0xA8u
#define ST_DATA_ACK 0xB8u
#define ST_DATA_NACK 0xC0u
#define ST_LAST_ACK 0xC8u
#define NO_STATE 0xF8u

#define SCL_HZ 400000u       /* Fast mode: the part's TWI takes it at 16 MHz (CPU clock >= 16 x SCL) */
#define CONDITION_CYCLES 10u /* a START or STOP condition's set-up and hold, about 0.6 us */
#define STRETCH_LIMIT_S 1.5  /* a target that holds SCL longer: the master gives up, below the host's 2 s */
#define SHORT_STRETCH_CYCLES 32000u /* 2 ms: a register served, not a command's work (twi_clocking) */
#define LINE 600u
#define MAX_BYTES 128u
#define GREETING "kmz-i2c 1\n"

static avr_t *avr;
static twi_stats stats;
static avr_int_vector_t vector = {
    .vector = TWI_VECTOR, .enable = AVR_IO_REGBIT(TWCR, 0), .raised = AVR_IO_REGBIT(TWCR, 7), .raise_sticky = 1};

/* --- the part's TWI, slave side ----------------------------------------------------------------- */
static struct {
    int addressed, transmitting, general;
    int ea_at_release; /* TWEA when TWINT was last cleared: whether the byte loaded then is the last */
} slave;

static uint8_t reg(uint8_t address) { return avr->data[address]; }
static int twint(void) { return (reg(TWCR) & TWINT) != 0; }

static void level(void) /* the interrupt is a level: TWINT and TWIE */
{
    if ((reg(TWCR) & (TWINT | TWIE)) == (TWINT | TWIE) && !avr_is_interrupt_pending(avr, &vector))
        avr_raise_interrupt(avr, &vector);
}

static void event(uint8_t status) /* one bus event: TWSR, TWINT, and the interrupt when enabled */
{
    avr->data[TWSR] = (uint8_t)((reg(TWSR) & 0x03u) | status);
    avr->data[TWCR] |= TWINT;
    avr_raise_interrupt(avr, &vector);
}

static void released(void); /* the master's side: SCL is free again */

static void write_twcr(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    uint8_t old = reg(TWCR), flag = old & TWINT;
    (void)a; (void)addr; (void)param;
    if (v & TWINT) flag = 0; /* written 1: cleared */
    avr->data[TWCR] = (uint8_t)((v & (uint8_t)~(TWINT | TWSTO | TWWC)) | flag | (old & TWWC));
    if (v & TWSTA) parts_violation("TWI", "TWSTA set: this board's TWI is a target only (no master mode)");
    if ((v & TWSTO) || !(v & TWEN)) slave.addressed = 0; /* recovery from an error, or the TWI switched off */
    if ((old & TWINT) && !flag) {
        avr_clear_interrupt(avr, &vector);
        slave.ea_at_release = (v & TWEA) != 0;
        released();
    }
    level();
}

static void write_twdr(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    (void)a; (void)addr; (void)param;
    if (twint()) {
        avr->data[TWDR] = v;
        avr->data[TWCR] &= (uint8_t)~TWWC;
    } else {
        avr->data[TWCR] |= TWWC; /* a write collision: TWDR keeps its byte */
    }
}

static void write_twsr(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    (void)a; (void)addr; (void)param;
    avr->data[TWSR] = (uint8_t)((reg(TWSR) & 0xF8u) | (v & 0x03u)); /* the prescaler bits only */
}

static uint8_t read_raw(struct avr_t *a, avr_io_addr_t addr, void *param)
{
    (void)param;
    return a->data[addr];
}

static int matches(uint8_t address7, int read)
{
    uint8_t mask = (uint8_t)(reg(TWAMR) >> 1);
    if (!(reg(TWCR) & TWEN) || !(reg(TWCR) & TWEA)) return 0;
    if (address7 == 0u && !read && (reg(TWAR) & 1u)) return 2; /* the general call, when TWGCE is set */
    return ((address7 ^ (uint8_t)(reg(TWAR) >> 1)) & (uint8_t)~mask & 0x7Fu) == 0u;
}

/* The address byte's ninth clock: 1 when ACKed. */
static int address_byte(uint8_t byte)
{
    int read = byte & 1u, match = matches((uint8_t)(byte >> 1), read);
    if (!match) return 0;
    slave.addressed = 1;
    slave.transmitting = read;
    slave.general = match == 2;
    event(read ? ST_SLA_R : slave.general ? SR_GENERAL : SR_SLA_W);
    return 1;
}

static int data_to_slave(uint8_t byte)
{
    int ack;
    if (!slave.addressed || slave.transmitting) return 0; /* nobody pulls SDA low: NACK */
    ack = (reg(TWCR) & TWEA) != 0;
    avr->data[TWDR] = byte;
    event(slave.general ? (ack ? SR_GENERAL_DATA_ACK : SR_GENERAL_DATA_NACK) : (ack ? SR_DATA_ACK : SR_DATA_NACK));
    if (!ack) slave.addressed = 0; /* after a NACK the slave no longer listens to this transfer */
    return ack;
}

static uint8_t data_from_slave(int master_ack)
{
    uint8_t byte;
    if (!slave.addressed || !slave.transmitting) return 0xFFu; /* nobody drives SDA: an idle bus */
    byte = reg(TWDR);
    event(!master_ack ? ST_DATA_NACK : slave.ea_at_release ? ST_DATA_ACK : ST_LAST_ACK);
    if (!master_ack || !slave.ea_at_release) slave.addressed = 0;
    return byte;
}

static void stop_or_repeated_start(void)
{
    if (slave.addressed && !slave.transmitting) event(SR_STOP);
    slave.addressed = 0;
}

/* --- the host's master: one transfer at a time, each byte 9 SCL clocks ----------------------------- */
typedef enum { OP_START, OP_ADDRESS, OP_WRITE, OP_READ, OP_STOP } op_kind;
static struct {
    struct { uint8_t kind, byte; } op[MAX_BYTES + 6u];
    size_t ops, at, read_count;
    uint8_t got[MAX_BYTES];
    int active, clocking, stretched, nacked, read;
    avr_cycle_count_t stretched_since;
} bus;
static int client = -1;

static void send_line(const char *text)
{
    size_t done = 0, length = strlen(text);
    while (client >= 0 && done < length) {
        ssize_t n = send(client, text + done, length - done, MSG_NOSIGNAL);
        if (n < 0 && errno == EINTR) continue;
        if (n < 0 && errno == EAGAIN) { usleep(100); continue; }
        if (n <= 0) return;
        done += (size_t)n;
    }
}

static void finish(void)
{
    char line[2u * MAX_BYTES + 8u];
    size_t i, k;
    bus.active = 0;
    stats.transfers++;
    if (bus.nacked) {
        stats.nacked++;
        send_line("N\n");
        return;
    }
    if (!bus.read) {
        send_line("A\n");
        return;
    }
    k = (size_t)snprintf(line, sizeof line, "D ");
    for (i = 0; i < bus.read_count; i++) k += (size_t)snprintf(line + k, sizeof line - k, "%02x", bus.got[i]);
    snprintf(line + k, sizeof line - k, "\n");
    send_line(line);
}

static void advance(void);

static avr_cycle_count_t clocked(struct avr_t *a, avr_cycle_count_t when, void *param)
{
    uint8_t kind = bus.op[bus.at].kind, byte = bus.op[bus.at].byte;
    (void)a; (void)when; (void)param;
    bus.clocking = 0;
    if (kind == OP_ADDRESS || kind == OP_WRITE) {
        if (!(kind == OP_ADDRESS ? address_byte(byte) : data_to_slave(byte))) { /* NACK: straight to the STOP */
            bus.nacked = 1;
            bus.at = bus.ops - 1u;
            advance();
            return 0;
        }
    } else if (kind == OP_READ) {
        bus.got[bus.read_count++] = data_from_slave(byte);
    }
    bus.at++;
    advance();
    return 0;
}

/* The next operation, when SCL is free: TWINT set means the part holds SCL low and the master waits. */
static void advance(void)
{
    while (bus.active) {
        uint8_t kind;
        if (bus.at == bus.ops) { finish(); return; }
        if (twint()) {
            if (!bus.stretched) bus.stretched_since = avr->cycle;
            bus.stretched = 1;
            return;
        }
        bus.stretched = 0;
        kind = bus.op[bus.at].kind;
        if (kind == OP_START || kind == OP_STOP) { /* a condition: no clocks */
            stop_or_repeated_start();
            bus.at++;
            continue;
        }
        bus.clocking = 1;
        avr_cycle_timer_register(avr, 9u * (avr->frequency / SCL_HZ) + CONDITION_CYCLES, clocked, NULL);
        return;
    }
}

static avr_cycle_count_t resume(struct avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a; (void)when; (void)param;
    if (bus.active && !bus.clocking) advance();
    return 0;
}

static void released(void)
{
    if (bus.active && bus.stretched) avr_cycle_timer_register(avr, 1, resume, NULL); /* after this store */
}

static void add(uint8_t kind, uint8_t byte)
{
    bus.op[bus.ops].kind = kind;
    bus.op[bus.ops].byte = byte;
    bus.ops++;
}

static void begin(uint8_t address7, const uint8_t *bytes, size_t n, int read_reg, size_t read_n)
{
    size_t i;
    memset(&bus, 0, sizeof bus);
    bus.active = 1;
    add(OP_START, 0);
    add(OP_ADDRESS, (uint8_t)(address7 << 1));
    for (i = 0; i < n; i++) add(OP_WRITE, bytes[i]);
    if (read_reg >= 0) {
        bus.read = 1;
        add(OP_WRITE, (uint8_t)read_reg);
        add(OP_START, 0); /* repeated START */
        add(OP_ADDRESS, (uint8_t)((address7 << 1) | 1u));
        for (i = 0; i < read_n; i++) add(OP_READ, i + 1u < read_n); /* the master NACKs the last byte */
    }
    add(OP_STOP, 0);
    advance();
}

/* An MCU reset (the watchdog's): the I/O registers are zeroed, the cycle timers dropped; SCL is released */
static void mcu_reset(avr_io_t *io)
{
    (void)io;
    memset(&slave, 0, sizeof slave);
    avr->data[TWSR] = NO_STATE;
    avr->data[TWAR] = 0xFEu;
    avr->data[TWDR] = 0xFFu;
    if (bus.active) { /* the transfer goes on against a TWI that is off: what is left is NACKed */
        bus.clocking = 0;
        bus.stretched = 0;
        avr_cycle_timer_register(avr, 1, resume, NULL);
    }
}
static avr_io_t twi_io = {.kind = "kmz_twi", .reset = mcu_reset};

/* --- the host's lines (PROTOCOL.md 7.7) ------------------------------------------------------------ */
static int listener = -1;
static char line[LINE + 1u];
static size_t held;

static int unhex(const char *s, uint8_t *out, size_t max)
{
    size_t n = 0;
    unsigned v;
    while (s[0] && s[1] && s[0] != '\r') {
        if (n >= max || sscanf(s, "%2x", &v) != 1) return -1;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return s[0] && s[0] != '\r' ? -1 : (int)n;
}

static void request(const char *text)
{
    uint8_t bytes[MAX_BYTES];
    unsigned address, reg_, count;
    int consumed = 0, n;
    if (text[0] == 'W' && sscanf(text + 1, " %x %n", &address, &consumed) == 1 && consumed > 0 && address <= 0x7Fu) {
        n = unhex(text + 1 + consumed, bytes, sizeof bytes);
        if (n <= 0) { send_line("E a write needs its bytes in hex\n"); return; }
        begin((uint8_t)address, bytes, (size_t)n, -1, 0);
        return;
    }
    if (text[0] == 'R' && sscanf(text + 1, " %x %x %u", &address, &reg_, &count) == 3 && address <= 0x7Fu) {
        if (count == 0 || count > MAX_BYTES || reg_ > 0xFFu) {
            send_line("E a read is 1..128 bytes from a register 00..ff\n");
            return;
        }
        begin((uint8_t)address, NULL, 0, (int)reg_, count);
        return;
    }
    send_line("E expected 'W <addr> <hex>' or 'R <addr> <reg> <n>'\n");
}

int twi_open(avr_t *a, int port)
{
    static const uint8_t taken[] = {TWSR, TWDR, TWCR};
    struct sockaddr_in where;
    socklen_t size = sizeof where;
    int one = 1;
    size_t i;
    avr = a;
    for (i = 0; i < sizeof taken; i++) { /* simavr's TWI model lets go of them: this one answers instead */
        avr->io[AVR_DATA_TO_IO(taken[i])].r.c = read_raw;
        avr->io[AVR_DATA_TO_IO(taken[i])].r.param = NULL;
    }
    avr->io[AVR_DATA_TO_IO(TWCR)].w.c = write_twcr;
    avr->io[AVR_DATA_TO_IO(TWDR)].w.c = write_twdr;
    avr->io[AVR_DATA_TO_IO(TWSR)].w.c = write_twsr;
    for (i = 0; i < sizeof taken; i++) avr->io[AVR_DATA_TO_IO(taken[i])].w.param = NULL;
    avr_register_vector(avr, &vector);
    avr_register_io(avr, &twi_io);
    mcu_reset(&twi_io);
    listener = socket(AF_INET, SOCK_STREAM, 0);
    if (listener < 0) return -1;
    setsockopt(listener, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    memset(&where, 0, sizeof where);
    where.sin_family = AF_INET;
    where.sin_port = htons((uint16_t)port);
    where.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (bind(listener, (struct sockaddr *)&where, sizeof where) || listen(listener, 2) ||
        getsockname(listener, (struct sockaddr *)&where, &size)) {
        close(listener);
        return -1;
    }
    fcntl(listener, F_SETFL, O_NONBLOCK);
    return ntohs(where.sin_port);
}

static void serve_host(void);

static void accept_host(void)
{
    int other = accept(listener, NULL, NULL);
    if (other < 0) return;
    if (client >= 0) {
        const char *busy = "E the board is in use by another host\n";
        if (send(other, busy, strlen(busy), MSG_NOSIGNAL) < 0) { /* nothing more to tell */ }
        close(other);
        return;
    }
    client = other;
    fcntl(client, F_SETFL, O_NONBLOCK);
    held = 0;
    send_line(GREETING);
}

void twi_poll(void)
{
    serve_host();
    if (listener >= 0) accept_host(); /* after serve_host: a host that has just hung up is not "another host" */
}

static void serve_host(void)
{
    char *end;
    ssize_t n;
    if (bus.active && bus.stretched &&
        (double)(avr->cycle - bus.stretched_since) > STRETCH_LIMIT_S * (double)avr->frequency) {
        stats.stretched_too_long++;
        parts_violation("TWI", "SCL held low (TWINT set) for more than 1.5 s: the master gave up");
        bus.nacked = 1;
        bus.active = 0;
        send_line("N\n");
    }
    if (client < 0 || bus.active) return; /* one transfer at a time: the host waits for its answer */
    end = memchr(line, '\n', held);
    if (end == NULL) {
        n = recv(client, line + held, LINE - held, 0);
        if (n == 0 || (n < 0 && errno != EAGAIN && errno != EINTR)) {
            close(client);
            client = -1;
            return;
        }
        if (n > 0) held += (size_t)n;
        end = memchr(line, '\n', held);
        if (end == NULL && held == LINE) { close(client); client = -1; return; } /* not a host of the scheme */
    }
    if (end != NULL) {
        size_t length = (size_t)(end - line) + 1u;
        *end = '\0';
        request(line);
        memmove(line, line + length, held - length);
        held -= length;
    }
}

int twi_clocking(void)
{
    return bus.active && (!bus.stretched || avr->cycle - bus.stretched_since < SHORT_STRETCH_CYCLES);
}

int twi_fd(void)
{
    if (bus.active) return -1;
    return client >= 0 ? client : listener;
}

const twi_stats *twi_stats_get(void) { return &stats; }
