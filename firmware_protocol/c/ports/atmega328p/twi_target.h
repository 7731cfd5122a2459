/*
 * The ATmega328P's TWI as the I2C target of PROTOCOL.md 7: each write message goes to kmz_i2c_write at
 * its STOP (or repeated START), each read is answered with kmz_i2c_read's bytes for the register pointer
 * written before it. Register-level C over TWCR, TWSR, TWDR and TWAR (ATmega328P datasheet, 22.7.3-22.7.4:
 * the slave receiver and slave transmitter status codes); kmz_twi_service is the TWI interrupt's body.
 *
 * The part's limit: the TWI returns ACK or NACK for a received byte from TWEA as it was *before* the byte
 * arrived, so the target cannot NACK the PEC byte because of that byte's value. What it can check before the
 * PEC arrives, it does: a wide register's CRC-16 (the two bytes before the PEC) that fails makes it NACK the
 * PEC byte; a bad PEC alone is ACKed on the wire and the write discarded (kmz_i2c_write refuses it).
 * In a host build twi_hw.h maps the registers onto a register-level model (tests/test_twi_target.c).
 *
 * On the part the TWI interrupt calls kmz_twi_interrupt: the byte-level steps are done there, but the two that
 * run the register file (a write message's end, which may start a measurement, and a read's first byte) are
 * left to the main loop, because the board's waits need the timer's and the UART's interrupts: the interrupt
 * clears TWIE and leaves TWINT set, so the TWI holds SCL low (the master waits) until the main loop calls
 * kmz_twi_service. The host build's model calls kmz_twi_service for every step.
 */
#ifndef KMZ_TWI_TARGET_H
#define KMZ_TWI_TARGET_H

#include "kmz_i2c.h"

/* the longest write message (a 28-byte register, its CRC-16, PEC and the reg: 32) and the read buffer
 * kmz_i2c_read builds its reply in (IDENTIFY's 74 bytes for INFO_0..2: one buffer for both) */
#define KMZ_TWI_MESSAGE KMZ_I2C_READ_BUFFER
#define KMZ_TWI_WRITE_MAX 36u /* bytes of a write message ACKed at most (the longest is 32) */

typedef struct {
    kmz_i2c_target *target;
    uint8_t buf[KMZ_TWI_MESSAGE];
    uint8_t length;  /* bytes of the write message received so far */
    uint8_t pointer; /* the register pointer the last write message of one byte set, for a read */
    uint8_t at, count; /* the read reply being clocked out */
    uint8_t refused; /* a byte of this write was NACKed: it is not handed on */
    volatile uint8_t deferred; /* kmz_twi_interrupt left a step for kmz_twi_service (SCL held low meanwhile) */
    uint16_t writes, refused_writes, reads;
} kmz_twi;

void kmz_twi_init(kmz_twi *twi, kmz_i2c_target *target); /* TWAR from the target's address, TWI enabled */
void kmz_twi_service(kmz_twi *twi);                      /* TWINT is set: one step of the target */
void kmz_twi_interrupt(kmz_twi *twi); /* the TWI interrupt's body: a cheap step now, or deferred (above) */
/* 1 when the deferred step touches no part and no memory: a read of STATUS, ERROR, INFO, STATE or the FIFO, a
 * write of FIFO_POP or of a configuration register, or a CONTROL command a running stream refuses at once. The
 * port may serve it while a stream sample converts (the board's poll does not nest), so a host draining the
 * FIFO, or asking what streaming refuses, is not held a sample's time. */
uint8_t kmz_twi_deferred_plain(const kmz_twi *twi);

#endif
