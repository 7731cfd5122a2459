/* The front-end drivers (frontend.h), from the ADS1220 (SBAS501) and DAC8554 (SBAS277) datasheets. */
#include "frontend.h"

#include <avr/interrupt.h>
#include <avr/io.h>

/* --- pins (README.md, "Pin map") ----------------------------------------------------------- */
#define ADC_CS _BV(PB2)    /* Uno D10: ADS1220 CS, active low (also the SPI's SS: an output keeps the SPI master) */
#define DAC_SYNC _BV(PB1)  /* Uno D9: DAC8554 SYNC, active low */
#define SPI_MOSI _BV(PB3)
#define SPI_SCK _BV(PB5)
#define ADC_DRDY _BV(PD2)  /* Uno D2: ADS1220 DRDY, low when a result is ready */
#define FLIP_SET _BV(PD6)  /* Uno D6: the flip driver's SET gate, active high */
#define FLIP_RESET _BV(PD7) /* Uno D7: its RESET gate, active high */

/* --- ADS1220 commands and configuration --------------------------------------------------- */
#define ADS_RESET 0x06u
#define ADS_START 0x08u
#define ADS_RDATA 0x10u
#define ADS_RREG(reg, n) (uint8_t)(0x20u | ((reg) << 2) | ((n) - 1u))
#define ADS_WREG(reg, n) (uint8_t)(0x40u | ((reg) << 2) | ((n) - 1u))
#define ADS_REG0(mux) (uint8_t)(((unsigned)(mux) << 4) | 0x01u) /* gain 1, PGA bypassed: +/-2.048 V full scale */
#define ADS_REG1 0xD0u      /* DR 110 + turbo mode: 2000 SPS, single-shot, temperature sensor off, no burn-out */
#define ADS_REG1_TS 0xD2u   /* the same with the internal temperature sensor */
#define ADS_REG2 0x00u      /* internal 2.048 V reference, no 50/60 Hz filter, low-side switch open, IDACs off */
#define ADS_REG3 0x00u      /* IDACs off, data-ready on the DRDY pin only */
#define ADS_MUX_AIN0_AIN3 0x2u /* x: pre-amp x against the 2.5 V reference on AIN3 */
#define ADS_MUX_AIN1_AIN3 0x4u /* y */
#define ADS_MUX_AIN2_AIN3 0x5u /* z (KMZ51) */
#define ADS_RESET_US 100u   /* 50 us + 32 t_CLK after RESET before the next command */
#define ADS_TIMEOUT_US 2000u /* a conversion takes 0.52 ms (single-shot, turbo, 2000 SPS): four times that, no more */

/* --- DAC8554 ---------------------------------------------------------------------------------- */
#define DAC_UPDATE(channel) (uint8_t)(0x10u | ((unsigned)(channel) << 1)) /* A1A0 00, LD 01: write and update one channel */

/* --- the flip pulse ---------------------------------------------------------------------------- */
#ifdef KMZ_BROKEN_FLIP_LONG
#define FLIP_CYCLES (20u * 16u - 2u) /* a broken driver: 20 us, far outside the driver's 2..4 us */
#else
#define FLIP_CYCLES (3u * 16u - 2u)  /* 3 us at 16 MHz, less the 2 cycles of the sbi that starts it */
#endif
#define TEMPERATURE_EVERY_US 100000u

static uint8_t faults;
static int32_t temperature_mdeg;
static uint32_t temperature_at;
static uint8_t temperature_valid;

static uint8_t spi(uint8_t out)
{
    uint8_t n = 0;
    SPDR = out;
    while (!(SPSR & _BV(SPIF))) { /* 32 CPU cycles a byte at f/4: 255 polls are far more */
        if (++n == 0) {
            faults |= FRONTEND_FAULT_SPI;
            return 0xFFu;
        }
    }
    return SPDR;
}

static void adc_select(void) { PORTB &= (uint8_t)~ADC_CS; }
static void adc_release(void) { PORTB |= ADC_CS; }

static void wait_us(uint32_t us)
{
    uint32_t start = port_now_us();
    while ((uint32_t)(port_now_us() - start) < us) {
    }
}

/* Wait for DRDY to fall, at most ADS_TIMEOUT_US: 0 when it did. */
static int adc_wait_ready(void)
{
#ifdef KMZ_BROKEN_EARLY_READ
    wait_us(100u); /* a broken driver: reads at a fixed 100 us, before the 0.52 ms conversion is done */
    return 0;
#else
    uint32_t start = port_now_us();
    while (PIND & ADC_DRDY) {
        port_waiting();
        if ((uint32_t)(port_now_us() - start) > ADS_TIMEOUT_US) {
            faults |= FRONTEND_FAULT_ADC;
            return -1;
        }
    }
    return 0;
#endif
}

/* One single-shot conversion with reg0 and reg1 as given: the signed 24-bit result in *out, 0; -1 on a timeout. */
static int adc_convert(uint8_t reg0, uint8_t reg1, int32_t *out)
{
    uint32_t v;
    adc_select();
    spi(ADS_WREG(0u, 2u)); /* the input and the rate, then START/SYNC, in one frame */
    spi(reg0);
    spi(reg1);
    spi(ADS_START);
    adc_release();
    *out = 0;
    if (adc_wait_ready()) return -1;
    adc_select();
    spi(ADS_RDATA);
    v = (uint32_t)spi(0xFFu) << 16;
    v |= (uint32_t)spi(0xFFu) << 8;
    v |= spi(0xFFu);
    adc_release();
    if (v & 0x800000ul) v |= 0xFF000000ul; /* sign-extend the 24-bit two's complement */
    *out = (int32_t)v;
    return 0;
}

void frontend_init(void)
{
    static const uint8_t config[4] = {ADS_REG0(ADS_MUX_AIN0_AIN3), ADS_REG1, ADS_REG2, ADS_REG3};
    uint8_t i, ok = 1;
    uint8_t a;
    PORTB |= (uint8_t)(ADC_CS | DAC_SYNC); /* both parts deselected before the pins become outputs */
    DDRB |= (uint8_t)(ADC_CS | DAC_SYNC | SPI_MOSI | SPI_SCK);
    PORTD &= (uint8_t)~(FLIP_SET | FLIP_RESET);
    DDRD |= (uint8_t)(FLIP_SET | FLIP_RESET);
    DDRD &= (uint8_t)~ADC_DRDY;
    PORTD |= ADC_DRDY; /* the pull-up: a missing ADC reads "not ready" and times out */
#ifdef KMZ_BROKEN_SPI_MODE
    SPCR = (uint8_t)(_BV(SPE) | _BV(MSTR)); /* a broken driver: mode 0, the ADS1220 wants mode 1 */
#else
    SPCR = (uint8_t)(_BV(SPE) | _BV(MSTR) | _BV(CPHA)); /* mode 1 (CPOL 0, CPHA 1), MSB first, f/4 = 4 MHz */
#endif
    SPSR = 0;
    for (a = 0; a < 3u; a++) frontend_write_dac(a, 0); /* the DAC powers up at zero scale: -10 mA until this */
    adc_select();
    spi(ADS_RESET);
    adc_release();
    wait_us(ADS_RESET_US);
    adc_select();
    spi(ADS_WREG(0u, 4u));
    for (i = 0; i < 4u; i++) spi(config[i]);
    adc_release();
    adc_select();
    spi(ADS_RREG(0u, 4u));
    for (i = 0; i < 4u; i++) {
        if (spi(0xFFu) != config[i]) ok = 0;
    }
    adc_release();
    if (!ok) faults |= FRONTEND_FAULT_ADC; /* nothing there, or not an ADS1220: every conversion will say so */
}

int32_t frontend_read_adc(uint8_t axis)
{
    static const uint8_t mux[3] = {ADS_MUX_AIN0_AIN3, ADS_MUX_AIN1_AIN3, ADS_MUX_AIN2_AIN3};
    int32_t code;
    adc_convert(ADS_REG0(mux[axis]), ADS_REG1, &code);
    return code;
}

void frontend_write_dac(uint8_t axis, int32_t code)
{
    uint16_t u = (uint16_t)((uint32_t)code + 32768ul); /* offset binary: mid-scale 32768 is no current */
    PORTB &= (uint8_t)~DAC_SYNC;
    spi(DAC_UPDATE(axis));
    spi((uint8_t)(u >> 8));
    spi((uint8_t)u);
    PORTB |= DAC_SYNC;
}

void frontend_flip(uint8_t polarity)
{
    uint8_t sreg = SREG;
    cli(); /* no interrupt may stretch the pulse */
    if (polarity == 1u) {
        PORTD |= FLIP_SET;
        __builtin_avr_delay_cycles(FLIP_CYCLES);
        PORTD &= (uint8_t)~FLIP_SET;
    } else {
        PORTD |= FLIP_RESET;
        __builtin_avr_delay_cycles(FLIP_CYCLES);
        PORTD &= (uint8_t)~FLIP_RESET;
    }
    SREG = sreg;
}

int32_t frontend_temperature_mdeg_c(void)
{
    uint32_t now = port_now_us();
    if (!temperature_valid || (uint32_t)(now - temperature_at) >= TEMPERATURE_EVERY_US) {
        int32_t code;
        if (adc_convert(ADS_REG0(ADS_MUX_AIN0_AIN3), ADS_REG1_TS, &code) == 0) {
            temperature_mdeg = (code >> 10) * 125 / 4; /* 14 bits, left-justified; 0.03125 degC a code */
            temperature_at = now;
            temperature_valid = 1;
        }
    }
    return temperature_mdeg;
}

uint8_t frontend_fault(void)
{
    uint8_t f = faults;
    faults = 0;
    return f;
}
