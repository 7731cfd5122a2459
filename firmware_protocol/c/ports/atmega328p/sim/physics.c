/* The KMZ52 board's forward physics (physics.h), as mocks/physics.py has it. */
#include "physics.h"

#include <math.h>
#include <stddef.h>
#include <string.h>

#define DEG (3.14159265358979323846 / 180.0)
#define REFERENCE_C 25.0

void kmz_physics_default(kmz_physics *m)
{
    kmz_truth *p = &m->p;
    int i;
    memset(m, 0, sizeof *m);
    p->supply_v = 5.0;
    p->offset_mv_per_v[0] = 0.42; p->offset_mv_per_v[1] = -0.63; p->offset_mv_per_v[2] = 0.0;
    p->offset_drift_uv_per_v_per_k[0] = 0.5; p->offset_drift_uv_per_v_per_k[1] = -0.4;
    p->sensitivity_mv_per_v_per_ka_per_m[0] = 16.0;
    p->sensitivity_mv_per_v_per_ka_per_m[1] = 16.0 * 1.012; /* delta S 1.2 % */
    p->sensitivity_mv_per_v_per_ka_per_m[2] = 16.0;
    for (i = 0; i < 3; i++) {
        p->sensitivity_tempco_pct_per_k[i] = -0.31;
        p->coil_tempco_pct_per_k[i] = 0.01;
        p->soft_iron[i][i] = 1.0;
    }
    p->preamp_gain[0] = 100.3; p->preamp_gain[1] = 99.6; p->preamp_gain[2] = 100.0;
    p->coil_field_factor_a_per_m_per_ma[0] = p->coil_field_factor_a_per_m_per_ma[1] = 22.0;
    p->beta_deg = 0.8;
    p->sensor_directions[0][0] = 1.0;
    p->sensor_directions[1][0] = sin(p->beta_deg * DEG);
    p->sensor_directions[1][1] = cos(p->beta_deg * DEG);
    p->sensor_directions[2][2] = 1.0;
    p->hard_iron_a_per_m[0] = 1.5; p->hard_iron_a_per_m[1] = -2.0; p->hard_iron_a_per_m[2] = 0.8;
    p->noise_a_per_m = 0.02;
    p->linear_range_a_per_m = 200.0;
    p->saturation_a_per_m = 300.0;
    m->env.temperature_c = 25.0;
    m->env.earth_field_a_per_m = 48.0;
    m->env.inclination_deg = 67.0;
    m->env.sensitivity_scale = 1.0;
    for (i = 0; i < 3; i++) m->magnetisation[i] = 1;
    m->rng = 0x4B4D5A5232ULL;
}

/* earth (north, east, down) to board: R1(roll) R2(pitch) R3(heading), passive rotations */
static void attitude(const kmz_env *e, double r[3][3])
{
    double ch = cos(e->heading_deg * DEG), sh = sin(e->heading_deg * DEG);
    double cp = cos(e->pitch_deg * DEG), sp = sin(e->pitch_deg * DEG);
    double cr = cos(e->roll_deg * DEG), sr = sin(e->roll_deg * DEG);
    double r3[3][3] = {{ch, sh, 0.0}, {-sh, ch, 0.0}, {0.0, 0.0, 1.0}};
    double r2[3][3] = {{cp, 0.0, -sp}, {0.0, 1.0, 0.0}, {sp, 0.0, cp}};
    double r1[3][3] = {{1.0, 0.0, 0.0}, {0.0, cr, sr}, {0.0, -sr, cr}};
    double t[3][3];
    int i, j, k;
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++)
            for (t[i][j] = 0.0, k = 0; k < 3; k++) t[i][j] += r2[i][k] * r3[k][j];
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++)
            for (r[i][j] = 0.0, k = 0; k < 3; k++) r[i][j] += r1[i][k] * t[k][j];
}

void kmz_physics_field_at_board(const kmz_physics *m, double out[3])
{
    const kmz_env *e = &m->env;
    double r[3][3], ned[3], b[3], inc = e->inclination_deg * DEG, magnet = e->magnet_a_per_m / sqrt(2.0);
    int i, k;
    if (e->field_override) {
        memcpy(out, e->field_a_per_m, sizeof e->field_a_per_m);
        return;
    }
    ned[0] = e->earth_field_a_per_m * cos(inc); ned[1] = 0.0; ned[2] = e->earth_field_a_per_m * sin(inc);
    attitude(e, r);
    for (i = 0; i < 3; i++)
        for (b[i] = 0.0, k = 0; k < 3; k++) b[i] += r[i][k] * ned[k];
    for (i = 0; i < 3; i++) {
        for (out[i] = 0.0, k = 0; k < 3; k++) out[i] += m->p.soft_iron[i][k] * b[k];
        out[i] += m->p.hard_iron_a_per_m[i];
    }
    out[0] += magnet; out[1] += magnet; /* the magnet's direction: (1, 1, 0)/sqrt 2 */
}

double kmz_physics_sensed_field(const kmz_physics *m, int axis)
{
    double h[3], along = 0.0, dt = m->env.temperature_c - REFERENCE_C;
    double k = m->p.coil_field_factor_a_per_m_per_ma[axis] * (1.0 + m->p.coil_tempco_pct_per_k[axis] / 100.0 * dt);
    int i;
    kmz_physics_field_at_board(m, h);
    for (i = 0; i < 3; i++) along += m->p.sensor_directions[axis][i] * h[i];
    return along + k * m->coil_current_ma[axis];
}

static double saturate(const kmz_truth *p, double h)
{
    double lin = p->linear_range_a_per_m, span = p->saturation_a_per_m - lin, a = fabs(h);
    if (a <= lin) return h;
    return copysign(lin + span * tanh((a - lin) / span), h);
}

/* xorshift64* and Box-Muller: a standard normal */
static double gauss(kmz_physics *m)
{
    double u1, u2;
    uint64_t x;
    do {
        x = m->rng;
        x ^= x >> 12; x ^= x << 25; x ^= x >> 27;
        m->rng = x;
        u1 = (double)((x * 2685821657736338717ULL) >> 11) / 9007199254740992.0;
    } while (u1 <= 0.0);
    x = m->rng;
    x ^= x >> 12; x ^= x << 25; x ^= x >> 27;
    m->rng = x;
    u2 = (double)((x * 2685821657736338717ULL) >> 11) / 9007199254740992.0;
    return sqrt(-2.0 * log(u1)) * cos(2.0 * 3.14159265358979323846 * u2);
}

double kmz_physics_preamp_v(kmz_physics *m, int axis, int with_noise)
{
    const kmz_truth *p = &m->p;
    double dt = m->env.temperature_c - REFERENCE_C, h = kmz_physics_sensed_field(m, axis);
    double s = p->sensitivity_mv_per_v_per_ka_per_m[axis] * m->env.sensitivity_scale *
               (1.0 + p->sensitivity_tempco_pct_per_k[axis] / 100.0 * dt);
    double offset = p->offset_mv_per_v[axis] + p->offset_drift_uv_per_v_per_k[axis] / 1000.0 * dt;
    double bridge_mv_per_v;
    if (with_noise && p->noise_a_per_m > 0.0) h += gauss(m) * p->noise_a_per_m;
    bridge_mv_per_v = (double)m->magnetisation[axis] * s * saturate(p, h) / 1000.0 + offset;
    return bridge_mv_per_v * p->supply_v / 1000.0 * p->preamp_gain[axis];
}

typedef struct {
    const char *name;
    int count; /* numbers it takes */
    size_t truth_offset; /* into kmz_truth, or (size_t)-1 */
    size_t env_offset;   /* into kmz_env, or (size_t)-1 */
} key_spec;

#define T(field, n) {#field, n, offsetof(kmz_truth, field), (size_t)-1}
#define E(field) {#field, 1, (size_t)-1, offsetof(kmz_env, field)}
static const key_spec KEYS[] = {
    T(supply_v, 1), T(offset_mv_per_v, 3), T(offset_drift_uv_per_v_per_k, 3), T(sensitivity_mv_per_v_per_ka_per_m, 3),
    T(sensitivity_tempco_pct_per_k, 3), T(preamp_gain, 3), T(coil_field_factor_a_per_m_per_ma, 3),
    T(coil_tempco_pct_per_k, 3), T(sensor_directions, 9), T(soft_iron, 9), T(hard_iron_a_per_m, 3),
    T(noise_a_per_m, 1), T(linear_range_a_per_m, 1), T(saturation_a_per_m, 1),
    E(heading_deg), E(pitch_deg), E(roll_deg), E(temperature_c), E(magnet_a_per_m), E(earth_field_a_per_m),
    E(inclination_deg), E(declination_deg), E(sensitivity_scale),
};

int kmz_physics_set(kmz_physics *m, const char *key, const double *v, int n)
{
    size_t i;
    int j;
    for (i = 0; i < sizeof KEYS / sizeof KEYS[0]; i++) {
        const key_spec *k = &KEYS[i];
        double *to;
        if (strcmp(k->name, key) != 0) continue;
        if (n != k->count) return -1;
        for (j = 0; j < n; j++) {
            if (!isfinite(v[j])) return -1;
        }
        to = k->truth_offset != (size_t)-1 ? (double *)((char *)&m->p + k->truth_offset)
                                           : (double *)((char *)&m->env + k->env_offset);
        memcpy(to, v, (size_t)n * sizeof *v);
        if (strcmp(key, "sensor_directions") == 0) m->p.beta_deg = asin(m->p.sensor_directions[1][0]) / DEG;
        return 0;
    }
    return -1;
}
