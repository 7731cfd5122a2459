/* A register-level model of the ATmega328P's TWI in slave mode (twi_model.h). */
#include "twi_model.h"

#include <stdio.h>

#include "twi_hw.h"

volatile uint8_t twi_model_twcr, twi_model_twsr, twi_model_twdr, twi_model_twar;

static kmz_twi *driver;
static int addressed, transmitting;

void twi_model_attach(kmz_twi *twi) { driver = twi; }

/* One event: TWSR set, TWINT raised; the interrupt (the driver's service) ends by writing TWINT 1. */
static void event(uint8_t status)
{
    twi_model_twsr = status;
    twi_model_twcr |= (uint8_t)_BV(TWINT);
    kmz_twi_service(driver);
    if (!(twi_model_twcr & _BV(TWINT))) fprintf(stderr, "twi model: the driver left TWINT set\n");
    twi_model_twcr &= (uint8_t)~_BV(TWINT);
}

static int listening(void) { return (twi_model_twcr & _BV(TWEA)) && (twi_model_twcr & _BV(TWEN)); }

int twi_model_start(uint8_t address, int read)
{
    if (addressed && !transmitting) event(0xA0); /* a repeated START while addressed as receiver */
    addressed = transmitting = 0;
    if (address != (twi_model_twar >> 1) || !listening()) return 0; /* not ours, or not listening: NACK */
    addressed = 1;
    transmitting = read;
    event(read ? 0xA8 : 0x60);
    return 1;
}

int twi_model_write(uint8_t byte)
{
    int ack;
    if (!addressed || transmitting) return 0;
    ack = listening();
    twi_model_twdr = byte;
    event(ack ? 0x80 : 0x88);
    if (!ack) addressed = 0; /* after a NACK the TWI is no longer addressed: the rest goes unheard */
    return ack;
}

uint8_t twi_model_read(int master_ack)
{
    uint8_t byte;
    int more;
    if (!addressed || !transmitting) return 0xFF; /* an idle bus */
    byte = twi_model_twdr;
    more = listening(); /* TWEA 0 while the byte was loaded: it was the last */
    event(!master_ack ? 0xC0 : more ? 0xB8 : 0xC8);
    if (!master_ack || !more) addressed = 0;
    return byte;
}

void twi_model_stop(void)
{
    if (addressed && !transmitting) event(0xA0);
    addressed = transmitting = 0;
}

int twi_model_write_message(uint8_t address, const uint8_t *bytes, size_t n)
{
    size_t i;
    int all = twi_model_start(address, 0);
    for (i = 0; all && i < n; i++) all = twi_model_write(bytes[i]);
    twi_model_stop();
    return all;
}

int twi_model_read_message(uint8_t address, uint8_t reg, uint8_t *out, size_t n)
{
    size_t i;
    if (!twi_model_start(address, 0) || !twi_model_write(reg) || !twi_model_start(address, 1)) {
        twi_model_stop();
        return 0;
    }
    for (i = 0; i < n; i++) out[i] = twi_model_read(i + 1 < n);
    twi_model_stop();
    return 1;
}
