/* The emulated ports' sensor (sensor_model.h): single precision, no libm. */
#include "sensor_model.h"

#define PI_F 3.14159265f

/* sin and cos of x radians, |x| <= pi, by a short Taylor series after folding (no libm needed) */
static float sin_small(float x)
{
    float x2 = x * x;
    return x * (1.0f - x2 / 6.0f * (1.0f - x2 / 20.0f * (1.0f - x2 / 42.0f * (1.0f - x2 / 72.0f * (1.0f - x2 / 110.0f)))));
}

static void sincos_deg(float deg, float *s, float *c)
{
    float x;
    while (deg > 180.0f) deg -= 360.0f;
    while (deg < -180.0f) deg += 360.0f;
    x = deg * PI_F / 180.0f;
    *s = sin_small(x);
    x = x + PI_F / 2.0f; /* cos x = sin(x + pi/2) */
    if (x > PI_F) x -= 2.0f * PI_F;
    *c = sin_small(x);
}

void kmz_sensor_model_init(kmz_sensor_model *m)
{
    int i;
    for (i = 0; i < 3; i++) {
        m->sensitivity[i] = 16.0f;
        m->dac[i] = 0;
        m->coil_a_per_m_per_ma[i] = i < 2 ? 22.0f : 0.0f;
    }
    m->offset_mv_per_v[0] = 0.4f;
    m->offset_mv_per_v[1] = -0.6f;
    m->offset_mv_per_v[2] = 0.0f;
    m->supply_v = 5.0f;
    m->gain = 100.0f;
    m->adc_full_scale_v = 2.048f;
    m->dac_full_scale_ma = 10.0f;
    m->magnetisation = 1;
    m->noise_state = 0xACE1u;
    m->temperature_cdeg = 2500;
    kmz_sensor_model_heading(m, 0.0f);
}

void kmz_sensor_model_heading(kmz_sensor_model *m, float heading_deg)
{
    float s, c, sd, cd;
    sincos_deg(67.0f, &sd, &cd);
    sincos_deg(heading_deg, &s, &c);
    m->field_a_per_m[0] = 48.0f * cd * c;
    m->field_a_per_m[1] = -48.0f * cd * s;
    m->field_a_per_m[2] = 48.0f * sd;
}

static int8_t noise(kmz_sensor_model *m)
{
    /* 16-bit Galois LFSR; two bits give -1, 0, 0, +1: about half a code RMS */
    uint16_t lsb = (uint16_t)(m->noise_state & 1u);
    m->noise_state = (uint16_t)(m->noise_state >> 1);
    if (lsb) m->noise_state ^= 0xB400u;
    return (int8_t)((int8_t)(m->noise_state & 1u) - (int8_t)((m->noise_state >> 1) & 1u));
}

int32_t kmz_sensor_model_convert(kmz_sensor_model *m, uint8_t axis)
{
    float coil_ma = (float)m->dac[axis] / 32768.0f * m->dac_full_scale_ma;
    float h = m->field_a_per_m[axis] + m->coil_a_per_m_per_ma[axis] * coil_ma; /* the coil's field adds */
    float bridge_mv_per_v = (float)m->magnetisation * m->sensitivity[axis] * h / 1000.0f + m->offset_mv_per_v[axis];
    float code = bridge_mv_per_v / 1000.0f * m->supply_v * m->gain / (m->adc_full_scale_v / 32768.0f);
    int32_t c = (int32_t)(code < 0.0f ? code - 0.5f : code + 0.5f) + noise(m);
    if (c > 32767) c = 32767;
    if (c < -32768) c = -32768;
    return c;
}

/* a decimal number: [-]digits[.digits] */
static const char *number(const char *p, float *out)
{
    float v = 0.0f, scale = 1.0f;
    int negative = 0, digits = 0;
    while (*p == ' ') p++;
    if (*p == '-') { negative = 1; p++; }
    while (*p >= '0' && *p <= '9') { v = v * 10.0f + (float)(*p++ - '0'); digits++; }
    if (*p == '.') {
        p++;
        while (*p >= '0' && *p <= '9') { scale /= 10.0f; v += scale * (float)(*p++ - '0'); digits++; }
    }
    if (!digits) return 0;
    *out = negative ? -v : v;
    return p;
}

static int starts(const char *line, const char *word, const char **rest)
{
    while (*word) {
        if (*line++ != *word++) return 0;
    }
    *rest = line;
    return 1;
}

int kmz_sensor_model_command(kmz_sensor_model *m, const char *line)
{
    const char *p;
    float v[3];
    int i;
    if (starts(line, "heading", &p)) {
        if (!(p = number(p, &v[0]))) return -1;
        kmz_sensor_model_heading(m, v[0]);
        return 0;
    }
    if (starts(line, "field", &p) || starts(line, "offset", &p)) {
        for (i = 0; i < 3; i++) {
            if (!(p = number(p, &v[i]))) return -1;
        }
        for (i = 0; i < 3; i++) {
            if (line[0] == 'f') m->field_a_per_m[i] = v[i];
            else m->offset_mv_per_v[i] = v[i];
        }
        return 0;
    }
    return -1;
}
