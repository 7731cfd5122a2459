/* The ATmega328P's TWI as the I2C target of PROTOCOL.md 7 (twi_target.h). */
#include <string.h>

#include "kmz_registers.h"
#include "twi_hw.h"
#include "twi_target.h"

/* TWSR status codes, slave modes (ATmega328P datasheet tables 22-4 and 22-5), prescaler bits masked */
#define SR_ADDRESSED_W 0x60u    /* own SLA+W received, ACK returned */
#define SR_ADDRESSED_W_AL 0x68u /* the same after lost arbitration as master */
#define SR_GENERAL 0x70u
#define SR_GENERAL_AL 0x78u
#define SR_DATA_ACK 0x80u       /* a data byte received, ACK returned */
#define SR_DATA_NACK 0x88u      /* a data byte received, NACK returned */
#define SR_GENERAL_DATA_ACK 0x90u
#define SR_GENERAL_DATA_NACK 0x98u
#define SR_STOP 0xA0u           /* STOP or repeated START while addressed */
#define ST_ADDRESSED_R 0xA8u    /* own SLA+R received, ACK returned: the first byte goes in TWDR */
#define ST_ADDRESSED_R_AL 0xB0u
#define ST_DATA_ACK 0xB8u       /* a byte sent, ACK received: the next one */
#define ST_DATA_NACK 0xC0u      /* a byte sent, NACK received: the master is done */
#define ST_LAST_ACK 0xC8u       /* the last byte (TWEA was 0) sent, ACK received */
#define BUS_ERROR 0x00u
#define IDLE_BYTE 0xFFu         /* past what the target drives: an idle bus (PROTOCOL.md 7.7) */

static void go_on(uint8_t ack) /* clear TWINT, ACK (or NACK) the next byte, interrupt on the next event */
{
    TWCR = (uint8_t)(_BV(TWINT) | _BV(TWEN) | _BV(TWIE) | (ack ? _BV(TWEA) : 0u));
}

void kmz_twi_init(kmz_twi *twi, kmz_i2c_target *target)
{
    memset(twi, 0, sizeof *twi);
    twi->target = target;
    TWAR = (uint8_t)(target->address << 1); /* no general call */
    TWCR = (uint8_t)(_BV(TWEN) | _BV(TWEA) | _BV(TWIE));
}

/* Whether a register takes writes (PROTOCOL.md 7.3: W or RW) */
static uint8_t writable(uint8_t reg)
{
    switch (reg) {
#define RO 0u
#define WO 1u
#define RW 1u
#define KMZ_REG_WRITABLE(name, address, size, access, variable) case address: return access;
    KMZ_REGISTERS(KMZ_REG_WRITABLE)
#undef KMZ_REG_WRITABLE
#undef RO
#undef WO
#undef RW
    default: return 0;
    }
}

/* ACK for the next byte? NACK when there is no room, after the pointer of a register that takes no writes
 * (unknown or read-only: a read's pointer is followed by a repeated START, never by data), and when a wide
 * register's CRC-16 failed with only the PEC to come. */
static uint8_t accept_next(const kmz_twi *twi)
{
    uint8_t size, n = twi->length;
    uint16_t crc;
    if (n >= KMZ_TWI_WRITE_MAX) return 0;
    if (n == 1) return writable(twi->buf[0]);
    size = kmz_i2c_register_size(twi->buf[0]);
    if (size > 1 && twi->buf[0] != 0x73u && n == 1u + size + 2u) { /* reg, data, CRC-16: the PEC is next */
        crc = kmz_crc16(twi->buf, (size_t)n - 2u, KMZ_CRC16_INIT);
        if (twi->buf[n - 2u] != (uint8_t)crc || twi->buf[n - 1u] != (uint8_t)(crc >> 8)) return 0;
    }
    return 1;
}

static void message_done(kmz_twi *twi)
{
    if (twi->length == 1) {
        twi->pointer = twi->buf[0]; /* a register pointer: the read after the repeated START */
    } else if (twi->length > 1) {
        twi->writes++;
        if (twi->refused || kmz_i2c_write(twi->target, twi->buf, twi->length) != 0) twi->refused_writes++;
    }
    twi->length = 0;
    twi->refused = 0;
}

/* PROTOCOL.md 7.3's registers that kmz_twi_deferred_plain lets through */
enum {
    REG_INFO_0 = 0x10, REG_INFO_2 = 0x12, REG_STATUS = 0x20, REG_ERROR = 0x21, REG_CONTROL = 0x22,
    REG_MEAS_CONFIG = 0x24, REG_STATE = 0x26, REG_SEQ_CONFIG = 0x30, REG_SEQ_STEPS_0 = 0x31, REG_SEQ_STEPS_3 = 0x34,
    REG_RESULT_PAGE = 0x39, REG_FIFO_CONFIG = 0x60, REG_FIFO_STATUS = 0x61, REG_FIFO_DATA = 0x62, REG_FIFO_POP = 0x63,
    REG_CAL_POINTER = 0x71
};
/* CONTROL's bits that a running stream refuses (PROTOCOL.md 7.3: FLIP_SET, FLIP_RESET, START_MEASUREMENT,
 * START_SEQUENCE, FIFO_START): refused at once, so plain then */
#define REFUSED_WHILE_STREAMING 0x4Fu

uint8_t kmz_twi_deferred_plain(const kmz_twi *twi)
{
    uint8_t status, reg;
    /* deferred first: once it is set the interrupt is off and TWSR and the buffer stay; read before it, they
     * could be an earlier byte's while the interrupt defers a new step (a FIFO_STOP taken for a FIFO read) */
    if (!twi->deferred) return 0;
    __asm__ __volatile__("" ::: "memory"); /* and the buffer read after it, not hoisted above */
    status = (uint8_t)(TWSR & 0xF8u);
    reg = twi->length == 1u ? twi->buf[0] : twi->pointer;
    if (status == SR_STOP) { /* a write message */
        reg = twi->buf[0];
        if (reg == REG_CONTROL) return twi->target->board->streaming && !(twi->buf[1] & ~REFUSED_WHILE_STREAMING);
        return reg == REG_FIFO_POP || reg == REG_MEAS_CONFIG || reg == REG_SEQ_CONFIG || reg == REG_RESULT_PAGE ||
               (reg >= REG_SEQ_STEPS_0 && reg <= REG_SEQ_STEPS_3) || reg == REG_FIFO_CONFIG || reg == REG_CAL_POINTER;
    }
    return reg == REG_STATUS || reg == REG_ERROR || reg == REG_FIFO_STATUS || reg == REG_FIFO_DATA ||
           reg == REG_STATE || (reg >= REG_INFO_0 && reg <= REG_INFO_2); /* IDENTIFY, GET_STATE: the board's data */
}

void kmz_twi_interrupt(kmz_twi *twi)
{
    uint8_t status = (uint8_t)(TWSR & 0xF8u);
    if ((status == SR_STOP && twi->length > 1u) || status == ST_ADDRESSED_R || status == ST_ADDRESSED_R_AL) {
        TWCR = (uint8_t)(TWCR & (uint8_t)~(_BV(TWINT) | _BV(TWIE) | _BV(TWSTA) | _BV(TWSTO))); /* TWINT stays set */
        twi->deferred = 1;
        return;
    }
    kmz_twi_service(twi);
}

void kmz_twi_service(kmz_twi *twi)
{
    uint8_t status = (uint8_t)(TWSR & 0xF8u);
    long n;
    twi->deferred = 0;
    switch (status) {
    case SR_ADDRESSED_W: case SR_ADDRESSED_W_AL: case SR_GENERAL: case SR_GENERAL_AL:
        twi->length = 0;
        twi->refused = 0;
        go_on(1);
        break;
    case SR_DATA_ACK: case SR_DATA_NACK: case SR_GENERAL_DATA_ACK: case SR_GENERAL_DATA_NACK:
        if (twi->length < sizeof twi->buf) twi->buf[twi->length++] = TWDR;
        if (status == SR_DATA_NACK || status == SR_GENERAL_DATA_NACK) twi->refused = 1;
        go_on(accept_next(twi));
        break;
    case SR_STOP:
        message_done(twi);
        go_on(1);
        break;
    case ST_ADDRESSED_R: case ST_ADDRESSED_R_AL:
        message_done(twi); /* the pointer write, if 0xA0 did not end it already (then nothing is left) */
        twi->reads++;
        n = kmz_i2c_read(twi->target, twi->pointer, twi->buf, sizeof twi->buf);
        twi->count = n > 0 ? (uint8_t)n : 0u; /* an unknown register: the bus stays idle (0xFF), PEC fails */
        twi->at = 0;
        TWDR = twi->at < twi->count ? twi->buf[twi->at++] : IDLE_BYTE;
        go_on(twi->at < twi->count);
        break;
    case ST_DATA_ACK:
        TWDR = twi->at < twi->count ? twi->buf[twi->at++] : IDLE_BYTE;
        go_on(twi->at < twi->count);
        break;
    case ST_DATA_NACK: case ST_LAST_ACK:
        twi->count = 0;
        go_on(1);
        break;
    case BUS_ERROR:
        twi->length = 0;
        TWCR = (uint8_t)(_BV(TWSTO) | _BV(TWINT) | _BV(TWEN) | _BV(TWEA) | _BV(TWIE)); /* release the bus */
        break;
    default:
        go_on(1);
        break;
    }
}
