/* The board's parts at their pins (parts.h): ADS1220, DAC8554 and the flip driver, on simavr's SPI and GPIO. */
#define _DEFAULT_SOURCE
#include "parts.h"

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <simavr/avr_ioport.h>
#include <simavr/avr_spi.h>
#include <simavr/sim_cycle_timers.h>
#include <simavr/sim_io.h>

#define SPCR 0x4Cu /* data-space addresses of the ATmega328P's SPI registers */
#define SPSR 0x4Du
#define SPCR_DORD 0x20u
#define SPCR_MSTR 0x10u
#define SPCR_CPOL 0x08u
#define SPCR_CPHA 0x04u
#define SPSR_SPI2X 0x01u
#define SPSR_SPIF 0x80u
#define SPDR 0x4Eu

static avr_t *avr;
static kmz_physics *phys;
static parts_stats stats;
static avr_irq_t *miso, *drdy;

static double now_us(void) { return (double)avr->cycle * 1e6 / (double)avr->frequency; }

void parts_violation(const char *part, const char *fmt, ...)
{
    va_list ap;
    stats.violations++;
    fprintf(stderr, "kmz_simavr: violation: %s: ", part);
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
    fprintf(stderr, " (t = %.1f us)\n", now_us());
}
#define violation parts_violation

/* The bus's mode and clock as the ATmega328P's SPI drives them now (SPCR, SPSR). */
static int spi_mode(void) { return ((avr->data[SPCR] & SPCR_CPOL) ? 2 : 0) | ((avr->data[SPCR] & SPCR_CPHA) ? 1 : 0); }
static double sck_hz(void)
{
    static const double divider[4] = {4.0, 16.0, 64.0, 128.0};
    double d = divider[avr->data[SPCR] & 3u];
    if (avr->data[SPSR] & SPSR_SPI2X) d /= 2.0;
    return (double)avr->frequency / d;
}

/* --- TI ADS1220 ----------------------------------------------------------------------------- */
enum { ADC_COMMAND, ADC_WREG, ADC_OUT };
static struct {
    int cs_low, state, left, reg_at, converting, fresh, bytes_in_frame;
    uint8_t reg[4], out[4];
    int out_at, out_n;
    int32_t result;
    avr_cycle_count_t reset_at;
    int reset_seen;
} adc;

/* single-shot conversion time, ms, by DR: normal mode, turbo mode (the ADS1220 family's conversion-time table) */
static const double ADC_MS_NORMAL[7] = {50.01, 22.27, 11.29, 5.80, 3.07, 1.71, 1.04};
static const double ADC_MS_TURBO[7] = {25.01, 11.14, 5.65, 2.90, 1.54, 0.86, 0.52};

static int drdy_level = 1; /* what the part drives on DRDY: the level outlives the MCU's resets */
static void set_drdy(int level)
{
    drdy_level = stats.adc_silent ? 1 : level;
    avr_raise_irq(drdy, (uint32_t)drdy_level);
}

/* An MCU reset (the watchdog's, as the firmware's RESET does) zeroes the I/O registers, PIND with them, but not
 * the pins: the real part's PIN register samples DRDY again on the next clock, so a DRDY the ADS1220 holds high
 * reads high. simavr keeps the pin's last level and filters a raise of the same level, so without this the
 * firmware would read DRDY low (a result ready) after every RESET until the pin next changed. */
static avr_cycle_count_t drdy_after_reset(avr_t *a, avr_cycle_count_t when, void *param)
{
    uint32_t flags = drdy->flags;
    (void)a; (void)when; (void)param;
    drdy->flags &= ~(uint32_t)IRQ_FLAG_FILTERED;
    avr_raise_irq(drdy, (uint32_t)drdy_level);
    drdy->flags = flags;
    return 0;
}

/* AINp - AINn per the MUX field; the wiring: AIN0..2 = pre-amp x, y, z outputs (2.5 V + signal), AIN3 = 2.5 V */
static int adc_input_v(uint8_t mux, double *v)
{
    double ain[4], avdd = 5.0;
    int i;
    for (i = 0; i < 3; i++) ain[i] = 2.5 + kmz_physics_preamp_v(phys, i, 1);
    ain[3] = 2.5;
    for (i = 0; i < 3; i++) { /* the pre-amps' outputs stop at their rails */
        if (ain[i] < 0.05) ain[i] = 0.05;
        if (ain[i] > avdd - 0.05) ain[i] = avdd - 0.05;
    }
    switch (mux) {
    case 0x0: *v = ain[0] - ain[1]; return 0;
    case 0x1: *v = ain[0] - ain[2]; return 0;
    case 0x2: *v = ain[0] - ain[3]; return 0;
    case 0x3: *v = ain[1] - ain[2]; return 0;
    case 0x4: *v = ain[1] - ain[3]; return 0;
    case 0x5: *v = ain[2] - ain[3]; return 0;
    case 0x6: *v = ain[1] - ain[0]; return 0;
    case 0x7: *v = ain[3] - ain[2]; return 0;
    case 0x8: case 0x9: case 0xA: case 0xB: *v = ain[mux - 8u]; return 0;
    case 0xE: *v = 0.0; return 0; /* inputs shorted to mid-supply */
    default: return -1;           /* the supply and reference monitors: not used by this board */
    }
}

static avr_cycle_count_t adc_done(avr_t *a, avr_cycle_count_t when, void *param)
{
    uint8_t mux = (uint8_t)(adc.reg[0] >> 4), gain_code = (uint8_t)((adc.reg[0] >> 1) & 7u);
    double v = 0.0, gain = (double)(1u << gain_code), code;
    (void)a; (void)param;
    adc.converting = 0;
    stats.conversions++;
    if (adc.reg[1] & 0x02u) { /* TS: the internal temperature sensor, 14 bits left-justified, 0.03125 degC */
        long t = lround(phys->env.temperature_c / 0.03125);
        if (t > 8191) t = 8191;
        if (t < -8192) t = -8192;
        adc.result = (int32_t)(t * 1024L);
    } else {
        if (adc_input_v(mux, &v)) violation("ADS1220", "MUX 0x%X selects a monitor this board does not use", mux);
        if ((adc.reg[2] >> 6) != 0u) violation("ADS1220", "VREF 0x%X: no external reference is wired", adc.reg[2] >> 6);
        if (!(adc.reg[0] & 0x01u) || gain_code > 2u) {
            /* through the PGA: its inputs must stay 200 mV from the rails at gain > 4; modelled as ideal gain */
        }
        code = rint(v * gain / 2.048 * 8388608.0);
        if (code > 8388607.0) code = 8388607.0;
        if (code < -8388608.0) code = -8388608.0;
        adc.result = (int32_t)code;
    }
    adc.fresh = 1;
    set_drdy(0);
    if (adc.reg[1] & 0x04u) { /* CM: continuous conversion mode, the next one starts at once */
        adc.converting = 1;
        return when + (avr_cycle_count_t)(((adc.reg[1] & 0x18u) == 0x10u ? ADC_MS_TURBO : ADC_MS_NORMAL)[adc.reg[1] >> 5 > 6 ? 6 : adc.reg[1] >> 5] * 1e-3 * (double)avr->frequency);
    }
    return 0;
}

static void adc_start(void)
{
    uint8_t dr = (uint8_t)(adc.reg[1] >> 5), mode = (uint8_t)((adc.reg[1] >> 3) & 3u);
    double ms;
    if (dr == 7u) { violation("ADS1220", "DR 111 is reserved"); dr = 6u; }
    if (mode == 1u) ms = ADC_MS_NORMAL[dr] * 4.0; /* duty-cycle mode: a quarter of normal mode's rate */
    else if (mode == 2u) ms = ADC_MS_TURBO[dr];
    else {
        if (mode == 3u) violation("ADS1220", "MODE 11 is reserved");
        ms = ADC_MS_NORMAL[dr];
    }
    avr_cycle_timer_cancel(avr, adc_done, NULL);
    adc.converting = 1;
    set_drdy(1);
    avr_cycle_timer_register(avr, (avr_cycle_count_t)(ms * 1e-3 * (double)avr->frequency), adc_done, NULL);
}

static void adc_command(uint8_t c)
{
    if (adc.reset_seen && (double)(avr->cycle - adc.reset_at) * 1e6 / (double)avr->frequency < 50.0 + 32.0 / 4.096) {
        violation("ADS1220", "command 0x%02X within 50 us + 32 tCLK of RESET (ignored)", c);
        return;
    }
    if ((c & 0xFEu) == 0x06u) { /* RESET */
        memset(adc.reg, 0, sizeof adc.reg);
        avr_cycle_timer_cancel(avr, adc_done, NULL);
        adc.converting = 0;
        adc.fresh = 0;
        adc.reset_at = avr->cycle;
        adc.reset_seen = 1;
        set_drdy(1);
    } else if ((c & 0xFEu) == 0x08u) { /* START/SYNC */
        adc_start();
    } else if ((c & 0xFEu) == 0x02u) { /* POWERDOWN: the running conversion completes first */
    } else if ((c & 0xF0u) == 0x10u) { /* RDATA: the latest result into the output shift register */
        if (adc.converting || !adc.fresh)
            violation("ADS1220", "RDATA before DRDY fell: the part gives the previous result (%ld)", (long)adc.result);
        adc.out[0] = (uint8_t)((uint32_t)adc.result >> 16);
        adc.out[1] = (uint8_t)((uint32_t)adc.result >> 8);
        adc.out[2] = (uint8_t)adc.result;
        adc.out_at = 0; adc.out_n = 3;
        adc.state = ADC_OUT;
        adc.fresh = 0;
        set_drdy(1);
    } else if ((c & 0xF0u) == 0x20u) { /* RREG rrnn */
        int rr = (c >> 2) & 3, nn = c & 3, i;
        for (i = 0; i <= nn; i++) adc.out[i] = adc.reg[(rr + i) & 3];
        adc.out_at = 0; adc.out_n = nn + 1;
        adc.state = ADC_OUT;
    } else if ((c & 0xF0u) == 0x40u) { /* WREG rrnn */
        adc.reg_at = (c >> 2) & 3;
        adc.left = (c & 3) + 1;
        adc.state = ADC_WREG;
    } else {
        violation("ADS1220", "0x%02X is no command", c);
    }
}

static uint8_t adc_byte(uint8_t mosi)
{
    uint8_t out = 0xFF;
    int mode = spi_mode();
    double hz = sck_hz();
    adc.bytes_in_frame++;
    if (mode != 1) violation("ADS1220", "SPI mode %d: the part samples DIN on SCLK's falling edge, mode 1 only", mode);
    if (avr->data[SPCR] & SPCR_DORD) violation("ADS1220", "LSB first: the part shifts MSB first");
    if (hz > 1e9 / 150.0) violation("ADS1220", "SCLK %.1f MHz: above the part's 6.67 MHz (150 ns period)", hz / 1e6);
    if (mode != 1 || (avr->data[SPCR] & SPCR_DORD)) return (uint8_t)(mosi ^ 0x5Au); /* garbled: bits shifted wrongly */
    switch (adc.state) {
    case ADC_OUT:
        out = adc.out[adc.out_at++];
        if (adc.out_at >= adc.out_n) adc.state = ADC_COMMAND;
        return out;
    case ADC_WREG:
        if (adc.converting) { /* a write during a conversion restarts it */
            adc.reg[adc.reg_at] = mosi;
            adc_start();
        } else {
            adc.reg[adc.reg_at] = mosi;
        }
        adc.reg_at = (adc.reg_at + 1) & 3;
        if (--adc.left == 0) adc.state = ADC_COMMAND;
        return out;
    default:
        adc_command(mosi);
        return out;
    }
}

static void adc_cs(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    if (adc.cs_low == !value) return;
    adc.cs_low = !value;
    if (!adc.cs_low) {
        if (adc.state != ADC_COMMAND)
            violation("ADS1220", "CS rose in the middle of a command (%d bytes into the frame)", adc.bytes_in_frame);
        adc.state = ADC_COMMAND; /* CS high resets the serial interface */
    }
    adc.bytes_in_frame = 0;
}

/* --- TI DAC8554 ----------------------------------------------------------------------------- */
static struct {
    int sync_low, bytes;
    uint32_t shift;
    uint16_t temp[4], code[4];
} dac;

static void dac_output(void)
{
    int ch;
    for (ch = 0; ch < 3; ch++) /* V = 2.5 V code/65536; I = (2 V - 2.5 V)/250 ohm: -10 .. +10 mA */
        phys->coil_current_ma[ch] = ((double)dac.code[ch] - 32768.0) / 32768.0 * 10.0;
}

static void dac_execute(uint32_t word)
{
    unsigned address = (word >> 22) & 3u, load = (word >> 20) & 3u, channel = (word >> 17) & 3u, pd = (word >> 16) & 1u;
    uint16_t data = (uint16_t)word;
    int ch;
    stats.dac_writes++;
    if (address != 0u) { violation("DAC8554", "address A1A0 %u: this board ties A1 and A0 low (write ignored)", address); return; }
    if (pd) violation("DAC8554", "PD0 set: channel %c powered down", 'A' + channel);
    dac.temp[channel] = pd ? 0u : data;
    if (load == 1u) dac.code[channel] = dac.temp[channel];
    else if (load == 2u) for (ch = 0; ch < 4; ch++) dac.code[ch] = dac.temp[ch];
    else if (load == 3u) { violation("DAC8554", "broadcast update: not used by this board"); return; }
    dac_output();
}

static void dac_byte(uint8_t mosi)
{
    int mode = spi_mode();
    if (mode != 1 && mode != 2) violation("DAC8554", "SPI mode %d: the part takes DIN on SCLK's falling edge (mode 1 or 2)", mode);
    if (avr->data[SPCR] & SPCR_DORD) violation("DAC8554", "LSB first: the part shifts MSB first");
    if (++dac.bytes > 3) { violation("DAC8554", "more than 24 bits in one SYNC frame"); return; }
    dac.shift = (dac.shift << 8) | mosi;
    if (dac.bytes == 3 && (mode == 1 || mode == 2)) dac_execute(dac.shift & 0xFFFFFFu);
}

static void dac_sync(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    if (dac.sync_low == !value) return;
    dac.sync_low = !value;
    if (!dac.sync_low && dac.bytes > 0 && dac.bytes < 3)
        violation("DAC8554", "SYNC rose after %d bits: the write is ignored (a SYNC interrupt)", dac.bytes * 8);
    dac.bytes = 0;
    dac.shift = 0;
}

/* --- the bus ------------------------------------------------------------------------------- */
/* Debian's simavr 1.6 sends an SPI byte 100 us after SPDR is written, whatever the clock, and never
 * clears SPIF. The runner keeps the part's timing instead: writing SPDR clears SPIF, the byte takes
 * 8 SCK periods (SPCR/SPSR's divider), then SPIF is set and SPDR holds what MISO carried. simavr's own
 * late output is not listened to (its SPIF, long after, finds no byte in flight). */
static uint8_t spi_reply;

static avr_cycle_count_t spi_done(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a; (void)when; (void)param;
    avr_raise_irq(miso, spi_reply); /* SPDR's read value, and SPIF */
    return 0;
}

static void spdr_write(struct avr_t *a, avr_io_addr_t addr, uint8_t value, void *param)
{
    uint8_t reply = 0xFF; /* MISO pulled up: no part drives it */
    (void)a; (void)addr; (void)param;
    avr->data[SPSR] &= (uint8_t)~SPSR_SPIF;
    if (!(avr->data[SPCR] & 0x40u) || !(avr->data[SPCR] & SPCR_MSTR)) return; /* SPI off, or a slave: no clock */
    stats.spi_bytes++;
    if (getenv("KMZ_SPI_DEBUG")) fprintf(stderr, "w %02x %llu\n", value, (unsigned long long)avr->cycle);
    if (adc.cs_low && dac.sync_low) violation("SPI", "ADS1220 CS and DAC8554 SYNC both low");
    if (adc.cs_low) {
        reply = adc_byte(value);
        if (stats.adc_silent) reply = 0xFF;
    }
    if (dac.sync_low) dac_byte(value);
    spi_reply = reply;
    avr_cycle_timer_cancel(avr, spi_done, NULL);
    avr_cycle_timer_register(avr, (avr_cycle_count_t)(8.0 * (double)avr->frequency / sck_hz()), spi_done, NULL);
}

/* --- the flip driver (AN00022 Figure 16) --------------------------------------------------- */
static struct {
    int high[2];
    avr_cycle_count_t since[2];
} flip;

static void flip_pin(int which, uint32_t value)
{
    static const char *name[2] = {"SET (PD6)", "RESET (PD7)"};
    double width;
    if (flip.high[which] == (int)value) return;
    flip.high[which] = (int)value;
    if (value) {
        flip.since[which] = avr->cycle;
        if (flip.high[!which]) violation("flip driver", "%s and %s on at once: shoot-through", name[0], name[1]);
        return;
    }
    width = (double)(avr->cycle - flip.since[which]) * 1e6 / (double)avr->frequency;
    stats.flips++;
    if (width < FLIP_MIN_US || width > FLIP_MAX_US)
        violation("flip driver", "%s pulse %.2f us, outside the driver's %.1f..%.1f us", name[which], width, FLIP_MIN_US,
                  FLIP_MAX_US);
    if (width >= 1.0) { /* long enough for the current to reach the ~1 A that re-magnetises the sensors */
        int i;
        for (i = 0; i < 3; i++) phys->magnetisation[i] = which == 0 ? 1 : -1;
    }
}

static void flip_set(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)param; flip_pin(0, value); }
static void flip_reset(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)param; flip_pin(1, value); }

parts_stats *parts_stats_get(void) { return &stats; }

/* The parts see an MCU reset only at their pins: re-apply DRDY once the reset's I/O clearing is done (a cycle on). */
static void parts_mcu_reset(avr_io_t *io)
{
    (void)io;
    avr_cycle_timer_register(avr, 1, drdy_after_reset, NULL);
}

static avr_io_t parts_io = {.kind = "kmz_parts", .reset = parts_mcu_reset};

void parts_init(avr_t *a, kmz_physics *physics)
{
    avr = a;
    phys = physics;
    memset(&adc, 0, sizeof adc);
    memset(&dac, 0, sizeof dac); /* DAC8554 power-on reset: zero scale (-10 mA until the firmware writes) */
    memset(&flip, 0, sizeof flip);
    dac_output();
    miso = avr_io_getirq(avr, AVR_IOCTL_SPI_GETIRQ(0), SPI_IRQ_INPUT);
    avr_register_io_write(avr, SPDR, spdr_write, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(PIN_ADC_CS_PORT), PIN_ADC_CS), adc_cs, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(PIN_DAC_SYNC_PORT), PIN_DAC_SYNC), dac_sync, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(PIN_FLIP_PORT), PIN_FLIP_SET), flip_set, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(PIN_FLIP_PORT), PIN_FLIP_RESET), flip_reset, NULL);
    drdy = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(PIN_DRDY_PORT), PIN_DRDY);
    adc.cs_low = 0;
    dac.sync_low = 0;
    set_drdy(1);
    avr_register_io(avr, &parts_io);
}
