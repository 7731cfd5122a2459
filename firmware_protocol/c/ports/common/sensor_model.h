/*
 * A small, physically honest KMZ52 front end for the emulated ports (QEMU, simavr): the earth's
 * field at a heading, plus each compensation coil's field (factor x coil current), seen by bridges
 * whose sign follows the flip state, with bridge offsets that do not flip, a preamplifier and a
 * 16-bit ADC that clips, and a little conversion noise. Forward physics only.
 */
#ifndef KMZ_SENSOR_MODEL_H
#define KMZ_SENSOR_MODEL_H

#include <stdint.h>

typedef struct {
    float field_a_per_m[3];     /* the earth's field in the board frame */
    float offset_mv_per_v[3];   /* bridge offsets (they do not flip) */
    float sensitivity[3];       /* (mV/V)/(kA/m) */
    float coil_a_per_m_per_ma[3];
    float supply_v, gain, adc_full_scale_v, dac_full_scale_ma;
    int8_t magnetisation;       /* +1 after SET, -1 after RESET */
    int32_t dac[3];
    uint16_t noise_state;       /* LFSR */
    int16_t temperature_cdeg;
} kmz_sensor_model;

/* Nominal parts: 16 (mV/V)/(kA/m), 5 V, gain 100, +-2.048 V, coils 22 (A/m)/mA on x and y, +-10 mA. */
void kmz_sensor_model_init(kmz_sensor_model *m);
/* The field of a level board at a heading (degrees clockwise from magnetic north): 48 A/m at 67 deg dip. */
void kmz_sensor_model_heading(kmz_sensor_model *m, float heading_deg);
int32_t kmz_sensor_model_convert(kmz_sensor_model *m, uint8_t axis);
/* "heading 30", "field 10 -5 40", "offset 0.4 -0.6 0": a console line; 0 when understood. */
int kmz_sensor_model_command(kmz_sensor_model *m, const char *line);

#endif
