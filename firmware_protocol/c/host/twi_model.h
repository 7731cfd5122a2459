/* A register-level model of the ATmega328P's TWI in slave mode, driven as a bus master would drive it, for
 * host builds of the TWI target driver (ports/atmega328p/twi_target.c): the datasheet's status codes
 * (22.7.3, 22.7.4, tables 22-4 and 22-5), TWINT raised per event and cleared by writing it 1, and the ACK of
 * a received byte decided by TWEA as the driver left it before that byte. */
#ifndef KMZ_TWI_MODEL_H
#define KMZ_TWI_MODEL_H

#include <stddef.h>
#include <stdint.h>

#include "twi_target.h"

void twi_model_attach(kmz_twi *twi);       /* the driver whose service is the TWI interrupt */
int twi_model_start(uint8_t address, int read); /* (repeated) START, SLA+R/W: 1 when ACKed */
int twi_model_write(uint8_t byte);          /* a byte to the target: 1 when ACKed */
uint8_t twi_model_read(int master_ack);     /* a byte from the target; the master ACKs it or not */
void twi_model_stop(void);
/* A whole write message (the bytes after the address byte): 1 when every byte was ACKed. */
int twi_model_write_message(uint8_t address, const uint8_t *bytes, size_t n);
/* A combined write-read: pointer reg, repeated START, n bytes read (the last NACKed by the master); 1 when
 * both addresses and the pointer were ACKed. */
int twi_model_read_message(uint8_t address, uint8_t reg, uint8_t *out, size_t n);

#endif
