/*
 * The ATmega328P's TWI at register level, for kmz_simavr, with the runner as the host's I2C master (twi.c).
 *
 * simavr's own TWI model cannot be driven from outside as a master faithfully, so the runner takes its I/O
 * addresses over (TWBR 0xB8, TWSR 0xB9, TWAR 0xBA, TWDR 0xBB, TWCR 0xBC, TWAMR 0xBD) and the TWI vector (24),
 * and plays the part's slave receiver and slave transmitter from the ATmega328P datasheet (22.7.3, 22.7.4,
 * tables 22-4 and 22-5): the status codes, TWINT raised per bus event and cleared by writing it 1, SCL held
 * low (the master waits) while TWINT is set, the ACK of a received byte decided by TWEA as it stood when
 * the byte came, the address matched through TWAMR. The master is a 400 kHz Fast-mode one, each byte 9 SCL
 * clocks of simulated time, serving PROTOCOL.md 7.7's I2C-over-TCP lines as the host build's
 * kmz_i2c_bridge does, so `--port i2c-tcp://127.0.0.1:PORT` reaches the firmware's TWI target.
 */
#ifndef KMZ_SIM_TWI_H
#define KMZ_SIM_TWI_H

#include <simavr/sim_avr.h>

/* Take the TWI over (after avr_init) and listen on 127.0.0.1:port (0: a free one); the port, or -1. */
int twi_open(avr_t *avr, int port);
/* Serve the host's lines (non-blocking): a request starts a transfer on the simulated bus when it is idle. */
void twi_poll(void);
/* The descriptor a host's next request arrives on (the connection, or the listener while none), -1 while a
 * transfer is on the bus: the runner's wait for the wall clock ends when it is readable. */
int twi_fd(void);
/* 1 while a transfer clocks bytes or the target holds SCL briefly (under 2 ms, serving a register; not while
 * it stretches longer, doing a command's work) */
int twi_clocking(void);

typedef struct {
    unsigned long transfers, nacked, stretched_too_long;
} twi_stats;
const twi_stats *twi_stats_get(void);

#endif
