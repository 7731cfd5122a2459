/* Applying a stored calibration in fixed point, and the CORDIC arctangent (note section 6.2). */
#include <string.h>

#include "kmz_heading.h"

#define ITERATIONS 16
/* atan(2^-i) in Q16.16 degrees, i = 0..15 (round(degrees(atan(2**-i)) * 65536)) */
static const int32_t TABLE[ITERATIONS] = {2949120, 1740967, 919879, 466945, 234379, 117304, 58666, 29335,
                                          14668, 7334, 3667, 1833, 917, 458, 229, 115};

int32_t kmz_cordic_atan2_q16(int32_t y0, int32_t x0)
{
    int64_t x = x0, y = y0, big, t;
    int32_t angle = 0;
    int i;
    if (x == 0 && y == 0) {
        return 0;
    }
    big = (x < 0 ? -x : x) > (y < 0 ? -y : y) ? (x < 0 ? -x : x) : (y < 0 ? -y : y);
    while (big >= ((int64_t)1 << 29)) { x >>= 1; y >>= 1; big >>= 1; } /* keep every value inside int32 */
    while (big < ((int64_t)1 << 28)) { x *= 2; y *= 2; big *= 2; }
    if (x < 0) { /* fold by 180 degrees */
        x = -x;
        y = -y;
        angle = y <= 0 ? 180 * KMZ_Q16_ONE_DEG : -180 * KMZ_Q16_ONE_DEG;
    }
    for (i = 0; i < ITERATIONS; i++) {
        if (y > 0) {
            t = x + (y >> i);
            y = y - (x >> i);
            x = t;
            angle += TABLE[i];
        } else {
            t = x - (y >> i);
            y = y + (x >> i);
            x = t;
            angle -= TABLE[i];
        }
    }
    if (angle > 180 * KMZ_Q16_ONE_DEG) angle -= 360 * KMZ_Q16_ONE_DEG;
    if (angle <= -180 * KMZ_Q16_ONE_DEG) angle += 360 * KMZ_Q16_ONE_DEG;
    return angle;
}

/* An IEEE-754 binary64, little-endian, assembled from sign, exponent and mantissa: for targets whose
 * double is narrower (avr-gcc: 4 bytes), where the bits cannot be copied. */
double kmz_f64_by_hand(const uint8_t *p)
{
    uint32_t lo = (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
    uint32_t hi = (uint32_t)p[4] | ((uint32_t)p[5] << 8) | ((uint32_t)p[6] << 16) | ((uint32_t)p[7] << 24);
    int exponent = (int)((hi >> 20) & 0x7FFu);
    double mantissa, zero = 0.0;
    if (exponent == 0x7FF) { /* NaN or infinity */
        return ((hi & 0xFFFFFu) | lo) ? zero / zero : ((hi >> 31) ? -1.0 / zero : 1.0 / zero);
    }
    if (exponent == 0) return 0.0; /* zero and subnormals: below any narrower double */
    mantissa = 1.0 + (double)(hi & 0xFFFFFu) / 1048576.0 + (double)lo / 4503599627370496.0;
    exponent -= 1023;
    for (; exponent > 0; exponent--) mantissa *= 2.0;
    for (; exponent < 0; exponent++) mantissa /= 2.0;
    return (hi >> 31) ? -mantissa : mantissa;
}

/* An IEEE-754 binary64 as the record stores it: the bits copied where double is binary64. */
static double f64(const uint8_t *p)
{
    uint64_t v = 0;
    double d;
    int i;
    if (sizeof(double) != 8) return kmz_f64_by_hand(p);
    for (i = 7; i >= 0; i--) v = (v << 8) | p[i];
    memcpy(&d, &v, sizeof d);
    return d;
}

static int32_t fixed(double value, double scale)
{
    double s = value * scale;
    return (int32_t)(s < 0 ? s - 0.5 : s + 0.5);
}

int kmz_calibration_load(const uint8_t *r, uint32_t length, kmz_calibration *cal)
{
    double m[3][3], rot[3][3], combined, hd, decl;
    int i, j, k;
    unsigned format;
    /* the sizes of formats 1, 2 and 3: a record is read by its format number, never by its first bytes */
    static const uint32_t SIZES[4] = {0u, 352u, 364u, 388u};
    if (length < 4u) return KMZ_CAL_UNKNOWN;
    format = (unsigned)r[0] | ((unsigned)r[1] << 8);
    if (format < 1u || format > 3u || length != SIZES[format] || (r[3] != 2 && r[3] != 3)) {
        return KMZ_CAL_UNKNOWN;
    }
    if (format >= 2u) { /* byte 360: measurement mode (0 open_loop, 1 feedback); 361: flags, bit 0 FORCED only */
        if (r[360] > 1u || (r[361] & 0xFEu) != 0u || r[362] || r[363]) return KMZ_CAL_UNKNOWN; /* 362: reserved 0 */
        if (r[360] == 1u) return KMZ_CAL_OTHER_MODE;
    }
    if (format == 3u) { /* 364, 372, 380: the coils' tempcos, set in a feedback record only (NaN: not measured) */
        for (i = 0; i < 3; i++) {
            decl = f64(r + 364 + 8 * i);
            if (decl == decl) return KMZ_CAL_UNKNOWN; /* an open-loop record holding one is not a valid record */
        }
    }
    cal->dims = r[3];
    for (i = 0; i < 3; i++) cal->offset_milli[i] = fixed(f64(r + 4 + 8 * i), 1000.0);
    for (i = 0; i < 3; i++) {
        for (j = 0; j < 3; j++) {
            m[i][j] = f64(r + 28 + 8 * (3 * i + j));
            rot[i][j] = f64(r + 100 + 8 * (3 * i + j));
        }
    }
    for (i = 0; i < 3; i++) {
        for (j = 0; j < 3; j++) {
            combined = 0.0;
            for (k = 0; k < 3; k++) combined += rot[i][k] * m[k][j];
            cal->matrix_q16[i][j] = fixed(combined, 65536.0);
        }
    }
    hd = f64(r + 244);
    decl = f64(r + 252);
    cal->heading_offset_q16 = fixed(hd, 65536.0);
    cal->has_declination = decl == decl; /* NaN: none */
    cal->declination_q16 = cal->has_declination ? fixed(decl, 65536.0) : 0;
    return KMZ_CAL_LOADED;
}

int32_t kmz_heading_q16(const kmz_calibration *cal, int32_t x_milli, int32_t y_milli)
{
    int64_t dx = (int64_t)x_milli - cal->offset_milli[0], dy = (int64_t)y_milli - cal->offset_milli[1];
    int64_t cx = (cal->matrix_q16[0][0] * dx + cal->matrix_q16[0][1] * dy) >> 8; /* Q8 keeps the range */
    int64_t cy = (cal->matrix_q16[1][0] * dx + cal->matrix_q16[1][1] * dy) >> 8;
    int32_t heading;
    while (cx > INT32_MAX / 2 || cx < -(INT32_MAX / 2) || cy > INT32_MAX / 2 || cy < -(INT32_MAX / 2)) {
        cx /= 2;
        cy /= 2;
    }
    heading = kmz_cordic_atan2_q16((int32_t)-cy, (int32_t)cx) + cal->heading_offset_q16; /* eq. 11's sign */
    while (heading < 0) heading += 360 * KMZ_Q16_ONE_DEG;
    while (heading >= 360 * KMZ_Q16_ONE_DEG) heading -= 360 * KMZ_Q16_ONE_DEG;
    return heading;
}
