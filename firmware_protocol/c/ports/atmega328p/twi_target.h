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
 */
#ifndef KMZ_TWI_TARGET_H
#define KMZ_TWI_TARGET_H

#include "kmz_i2c.h"

#define KMZ_TWI_MESSAGE 36u /* the longest transfer: a 28-byte register, its CRC-16 and PEC, and the reg */

typedef struct {
    kmz_i2c_target *target;
    uint8_t buf[KMZ_TWI_MESSAGE];
    uint8_t length;  /* bytes of the write message received so far */
    uint8_t pointer; /* the register pointer the last write message of one byte set, for a read */
    uint8_t at, count; /* the read reply being clocked out */
    uint8_t refused; /* a byte of this write was NACKed: it is not handed on */
    uint16_t writes, refused_writes, reads;
} kmz_twi;

void kmz_twi_init(kmz_twi *twi, kmz_i2c_target *target); /* TWAR from the target's address, TWI enabled */
void kmz_twi_service(kmz_twi *twi);                      /* TWINT is set: one step of the target */

#endif
