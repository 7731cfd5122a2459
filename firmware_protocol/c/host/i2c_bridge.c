/*
 * The firmware on the host as an I2C target: the portable board code and its register file
 * (PROTOCOL.md 7) over the simulated hardware layer, served on a TCP port in the I2C-over-TCP
 * scheme of PROTOCOL.md 7.7, so the host tool drives it with --port i2c-tcp://127.0.0.1:PORT.
 *
 *   kmz_i2c_bridge [heading_deg] [-p PORT] [--twi]
 *
 * --twi: every transfer goes byte by byte through the ATmega328P's TWI target driver
 * (ports/atmega328p/twi_target.c) and a register-level model of the part's TWI (twi_model.c), as the
 * AVR image's TWI would take them, instead of straight to the register file.
 *
 * The first stdout line is the port string to use (PORT 0 or none: a free port is chosen); then it
 * serves until killed, one host at a time (a second is told so and closed). The board stays powered
 * between connections, as a real board on a bus does. One request a line, one answer a line:
 *   W <addr> <hex>          a write message to 7-bit address addr: the bytes after the address byte
 *                           (reg, data, CRC-16, PEC) -> "A" (ACK) or "N" (NACK)
 *   R <addr> <reg> <n>      a combined write-read: pointer reg, then n bytes read -> "D <hex>" or "N"
 * addr and reg in hex, n in decimal; a malformed line -> "E <why>". The board is polled all the
 * time, so streams advance in real time whether or not the host is asking.
 */
#define _DEFAULT_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <unistd.h>

#include "kmz_i2c.h"
#include "sim_hal.h"
#include "twi_model.h"

#define LINE_MAX_BYTES 600u
#define GREETING "kmz-i2c 1\n"

static volatile sig_atomic_t stop = 0;
static int through_twi = 0; /* --twi: every transfer through the ATmega328P's TWI driver and a model of the TWI */
static void on_signal(int sig) { (void)sig; stop = 1; }

static int unhex(const char *s, uint8_t *out, size_t max)
{
    size_t n = 0;
    unsigned v;
    while (s[0] && s[1] && s[0] != '\n' && s[0] != '\r') {
        if (n >= max || sscanf(s, "%2x", &v) != 1) return -1;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return (int)n;
}

static void send_all(int fd, const char *text)
{
    size_t done = 0, length = strlen(text);
    while (done < length) {
        ssize_t n = send(fd, text + done, length - done, MSG_NOSIGNAL);
        if (n < 0 && errno == EINTR) continue;
        if (n <= 0) return; /* the host hung up: nothing to tell */
        done += (size_t)n;
    }
}

/* One request line to its answer line (without the newline). */
static void answer(kmz_i2c_target *target, const char *line, char *out, size_t out_size)
{
    uint8_t buffer[128];
    unsigned addr, reg, count;
    int consumed = 0;
    if (line[0] == 'W' && sscanf(line + 1, " %x %n", &addr, &consumed) == 1 && consumed > 0) {
        int n = unhex(line + 1 + consumed, buffer, sizeof buffer);
        if (n <= 0) { snprintf(out, out_size, "E a write needs its bytes in hex"); return; }
        if (through_twi) {
            snprintf(out, out_size, addr <= 0x7Fu && twi_model_write_message((uint8_t)addr, buffer, (size_t)n) ? "A" : "N");
            return;
        }
        snprintf(out, out_size, addr == target->address && kmz_i2c_write(target, buffer, (size_t)n) == 0 ? "A" : "N");
        return;
    }
    if (line[0] == 'R' && sscanf(line + 1, " %x %x %u", &addr, &reg, &count) == 3) {
        long got;
        size_t i, at;
        if (count == 0 || count > sizeof buffer || reg > 0xFFu) {
            snprintf(out, out_size, "E a read is 1..%u bytes from a register 00..ff", (unsigned)sizeof buffer);
            return;
        }
        if (through_twi) { /* the TWI clocks out what the driver loads: past its reply, an idle bus */
            if (addr > 0x7Fu || !twi_model_read_message((uint8_t)addr, (uint8_t)reg, buffer, count)) {
                snprintf(out, out_size, "N");
                return;
            }
            got = (long)count;
        } else if (addr != target->address) {
            snprintf(out, out_size, "N");
            return;
        } else {
            got = kmz_i2c_read(target, (uint8_t)reg, buffer, sizeof buffer);
        }
        if (got < 0) { snprintf(out, out_size, "N"); return; }
        at = (size_t)snprintf(out, out_size, "D ");
        for (i = 0; i < count && at + 3 < out_size; i++) /* bytes past the reply read as an idle bus: 0xFF */
            at += (size_t)snprintf(out + at, out_size - at, "%02x", i < (size_t)got ? buffer[i] : 0xFFu);
        return;
    }
    snprintf(out, out_size, "E expected 'W <addr> <hex>' or 'R <addr> <reg> <n>'");
}

static int listen_on(unsigned port)
{
    struct sockaddr_in where;
    socklen_t size = sizeof where;
    int fd = socket(AF_INET, SOCK_STREAM, 0), one = 1;
    if (fd < 0) return -1;
    setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    memset(&where, 0, sizeof where);
    where.sin_family = AF_INET;
    where.sin_port = htons((uint16_t)port);
    where.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (bind(fd, (struct sockaddr *)&where, sizeof where) || listen(fd, 2) ||
        getsockname(fd, (struct sockaddr *)&where, &size)) {
        close(fd);
        return -1;
    }
    printf("i2c-tcp://127.0.0.1:%u\n", (unsigned)ntohs(where.sin_port));
    fflush(stdout);
    return fd;
}

/* Bytes from the host: whole lines answered, a partial line kept. Returns 0, or -1 when the host left. */
static int serve(kmz_i2c_target *target, int client, char *line, size_t *held)
{
    char reply[2 * 128 + 16];
    ssize_t n = recv(client, line + *held, LINE_MAX_BYTES - *held, 0);
    char *end;
    if (n < 0 && errno == EINTR) return 0;
    if (n <= 0) return -1;
    *held += (size_t)n;
    while ((end = memchr(line, '\n', *held)) != NULL) {
        size_t length = (size_t)(end - line) + 1u;
        *end = '\0';
        kmz_board_poll(target->board);
        answer(target, line, reply, sizeof reply);
        strcat(reply, "\n");
        send_all(client, reply);
        memmove(line, line + length, *held - length);
        *held -= length;
    }
    if (*held == LINE_MAX_BYTES) return -1; /* no line is this long: not a host speaking the scheme */
    return 0;
}

int main(int argc, char **argv)
{
    static sim_hw hw;
    static kmz_board board;
    static kmz_i2c_target target;
    static kmz_twi twi;
    kmz_hal hal;
    kmz_board_config cfg;
    char line[LINE_MAX_BYTES + 1];
    size_t held = 0;
    double heading = 0.0;
    unsigned port = 0;
    int i, listener, client = -1;
    for (i = 1; i < argc; i++) {
        if (strcmp(argv[i], "-p") == 0 && i + 1 < argc) port = (unsigned)strtoul(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--twi") == 0) through_twi = 1;
        else heading = atof(argv[i]);
    }
    sim_hal_setup(&hw, &hal, &cfg, heading);
    kmz_board_init(&board, &hal, &cfg);
    kmz_i2c_init(&target, &board, KMZ_I2C_DEFAULT_ADDRESS);
    kmz_twi_init(&twi, &target);
    twi_model_attach(&twi);
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    listener = listen_on(port);
    if (listener < 0) {
        perror("kmz_i2c_bridge: cannot listen");
        return 1;
    }
    while (!stop) {
        fd_set fds;
        struct timeval tv = {0, 1000};
        int top = listener > client ? listener : client;
        FD_ZERO(&fds);
        FD_SET(listener, &fds);
        if (client >= 0) FD_SET(client, &fds);
        if (select(top + 1, &fds, NULL, NULL, &tv) > 0) {
            if (client >= 0 && FD_ISSET(client, &fds) && serve(&target, client, line, &held) < 0) {
                close(client); /* first: a host that has just hung up is not "another host" to the next */
                client = -1;
            }
            if (FD_ISSET(listener, &fds)) {
                int other = accept(listener, NULL, NULL);
                if (other >= 0 && client >= 0) {
                    send_all(other, "E the board is in use by another host\n");
                    close(other);
                } else if (other >= 0) {
                    client = other;
                    held = 0;
                    send_all(client, GREETING);
                }
            }
        }
        kmz_board_poll(&board);
    }
    if (client >= 0) close(client);
    close(listener);
    return 0;
}
