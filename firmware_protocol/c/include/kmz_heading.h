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

/* What kmz_calibration_load says of a record. */
#define KMZ_CAL_LOADED 0
#define KMZ_CAL_UNKNOWN (-1)   /* not a record of format 1 (352 bytes), 2 (364) or 3 (388), or a code it does not know */
#define KMZ_CAL_OTHER_MODE (-2) /* made in feedback mode: this code corrects the board's open-loop readings only */

/* Load a record of PROTOCOL.md 5.1, formats 1 to 3. A format 2 or 3 record made in feedback mode
 * is refused (KMZ_CAL_OTHER_MODE): it corrects coil-current readings, not the flipped bridge output
 * this code is given, and format 3's coil tempcos belong to such a record only. */
int kmz_calibration_load(const uint8_t *record, uint32_t length, kmz_calibration *cal);

/* A little-endian IEEE-754 binary64 decoded arithmetically (what a target with a 4-byte double uses). */
double kmz_f64_by_hand(const uint8_t *p);

/* atan2(y, x) in Q16.16 degrees, -180..180. */
int32_t kmz_cordic_atan2_q16(int32_t y, int32_t x);

/* Magnetic heading 0..360 in Q16.16 degrees of a level reading (x, y in thousandths of the unit). */
int32_t kmz_heading_q16(const kmz_calibration *cal, int32_t x_milli, int32_t y_milli);

#endif
