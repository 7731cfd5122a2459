/*
 * The board's front end on the ATmega328P's own peripherals (README.md has the parts, pins and wiring):
 * a TI ADS1220 24-bit ADC and a TI DAC8554 16-bit DAC on the SPI (mode 1, 4 MHz), the flip driver of
 * AN00022 Figure 16 pulsed from two GPIO pins. Register-level, no Arduino core; every wait bounded:
 * a part that does not answer sets a fault bit (frontend_fault) and the board answers an ERROR.
 */
#ifndef KMZ_FRONTEND_H
#define KMZ_FRONTEND_H

#include <stdint.h>

#define FRONTEND_FAULT_ADC 0x01u /* the ADS1220 did not read back its registers or signal data-ready in time */
#define FRONTEND_FAULT_SPI 0x02u /* the SPI never finished a byte */

/* Pins and the SPI set up, the DAC at mid-scale (no coil current), the ADC reset and configured. */
void frontend_init(void);
/* One conversion of axis 0..2 (x, y, z), a signed 24-bit code; 0 with the fault set when the ADC fails. */
int32_t frontend_read_adc(uint8_t axis);
/* The compensation coil current of axis 0..2 as a signed 16-bit code (-32768 .. 32767 = -10 .. +10 mA). */
void frontend_write_dac(uint8_t axis, int32_t code);
/* A flip pulse: 1 SET (+1 A), 2 RESET (-1 A), 3 us with interrupts off. */
void frontend_flip(uint8_t polarity);
/* The ADS1220's internal sensor, milli-degC (a conversion at most every 100 ms; the last one between). */
int32_t frontend_temperature_mdeg_c(void);
/* The fault bits raised since the last call; they are cleared. */
uint8_t frontend_fault(void);

/* the port's free-running microsecond clock (main.c) */
uint32_t port_now_us(void);
/* called while the front end waits for a part (main.c): the host's FIFO reads are served meanwhile */
void port_waiting(void);

#endif
