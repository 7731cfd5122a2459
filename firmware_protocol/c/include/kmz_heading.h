/*
 * Fixed-point heading for boards that report one themselves: a stored calibration record
 * (PROTOCOL.md 5.1) applied in integers, and a CORDIC arctangent (shifts, adds, a table).
 */
#ifndef KMZ_HEADING_H
#define KMZ_HEADING_H

#include <stdint.h>

#define KMZ_Q16_ONE_DEG 65536

typedef struct {
    uint8_t dims;
    int32_t offset_milli[3];  /* hard iron, thousandths of the record's unit */
    int32_t matrix_q16[3][3]; /* rotation x matrix, Q16.16 */
    int32_t heading_offset_q16; /* degrees, Q16.16 */
    int32_t declination_q16;
    int has_declination;
} kmz_calibration;

/* Load a record (352 bytes, format 1); returns 0, or -1 for a record this code cannot use. */
int kmz_calibration_load(const uint8_t *record, uint32_t length, kmz_calibration *cal);

/* A little-endian IEEE-754 binary64 decoded arithmetically (what a target with a 4-byte double uses). */
double kmz_f64_by_hand(const uint8_t *p);

/* atan2(y, x) in Q16.16 degrees, -180..180. */
int32_t kmz_cordic_atan2_q16(int32_t y, int32_t x);

/* Magnetic heading 0..360 in Q16.16 degrees of a level reading (x, y in thousandths of the unit). */
int32_t kmz_heading_q16(const kmz_calibration *cal, int32_t x_milli, int32_t y_milli);

#endif
