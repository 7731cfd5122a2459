/* The TWI's registers: the part's own on the AVR, a register-level model's in a host build (test_twi_target.c). */
#ifndef KMZ_TWI_HW_H
#define KMZ_TWI_HW_H

#if defined(__AVR__)
#include <avr/io.h>
#else
#include <stdint.h>
extern volatile uint8_t twi_model_twcr, twi_model_twsr, twi_model_twdr, twi_model_twar;
#define TWCR twi_model_twcr
#define TWSR twi_model_twsr
#define TWDR twi_model_twdr
#define TWAR twi_model_twar
#define TWINT 7
#define TWEA 6
#define TWSTA 5
#define TWSTO 4
#define TWWC 3
#define TWEN 2
#define TWIE 0
#define _BV(bit) (1u << (bit))
#endif

#endif
