/*
 * The board's parts at their pins, for kmz_simavr: what the firmware's SPI bytes and GPIO edges do
 * to a TI ADS1220 (24-bit ADC), a TI DAC8554 (quad 16-bit DAC feeding the coil drivers) and the
 * flip driver (AN00022 Figure 16, pulsed from two GPIO pins), each from its datasheet (the port's
 * README.md lists the facts used). A firmware that breaks a part's protocol gets what the real part
 * would give it, and the runner counts a violation (stderr line, status report, exit code).
 */
#ifndef KMZ_SIM_PARTS_H
#define KMZ_SIM_PARTS_H

#include <simavr/sim_avr.h>

#include "physics.h"

/* the pin map (README.md): port letter and bit */
#define PIN_ADC_CS_PORT 'B'
#define PIN_ADC_CS 2      /* PB2, Uno D10 */
#define PIN_DAC_SYNC_PORT 'B'
#define PIN_DAC_SYNC 1    /* PB1, Uno D9 */
#define PIN_DRDY_PORT 'D'
#define PIN_DRDY 2        /* PD2, Uno D2 (INT0) */
#define PIN_FLIP_PORT 'D'
#define PIN_FLIP_SET 6    /* PD6, Uno D6 */
#define PIN_FLIP_RESET 7  /* PD7, Uno D7 */

/* the flip driver's window for a pulse's width (README.md, "Flip driver") */
#define FLIP_MIN_US 2.0
#define FLIP_MAX_US 4.0

typedef struct {
    unsigned long violations, spi_bytes, conversions, dac_writes, flips;
    int adc_silent; /* fault injection: the ADC's MISO floats (0xFF) and DRDY never falls */
} parts_stats;

void parts_init(avr_t *avr, kmz_physics *physics);
parts_stats *parts_stats_get(void);
/* A violation found elsewhere in the runner (the TWI): a stderr line and a count, as the parts' own. */
void parts_violation(const char *part, const char *fmt, ...) __attribute__((format(printf, 2, 3)));

#endif
