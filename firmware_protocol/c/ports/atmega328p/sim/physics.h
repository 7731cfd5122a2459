/*
 * The KMZ52 board's analogue physics for the simavr runner: the same forward model as
 * mocks/physics.py (SensorModel), in double precision, pinned to it by
 * firmware_protocol/vectors/physics.json (tests/firmware_protocol/c/test_simavr_parts.py).
 *
 * Earth field (north, east, down) at an attitude, through soft iron, plus hard iron and a magnet,
 * along each sensor's direction; plus the compensation coil's field (field factor x current, with its
 * tempco); the bridge's sensitivity (with tempco) sign-flipped by the magnetisation, its offset (with
 * drift) not; linear up to linear_range then a tanh approach to saturation; the pre-amplifier's gain;
 * Gaussian field noise per conversion. Not modelled here: hysteresis residue and upsets by strong fields.
 */
#ifndef KMZ_SIM_PHYSICS_H
#define KMZ_SIM_PHYSICS_H

#include <stdint.h>

typedef struct {
    double supply_v;
    double offset_mv_per_v[3], offset_drift_uv_per_v_per_k[3];
    double sensitivity_mv_per_v_per_ka_per_m[3], sensitivity_tempco_pct_per_k[3];
    double preamp_gain[3];
    double coil_field_factor_a_per_m_per_ma[3], coil_tempco_pct_per_k[3];
    double sensor_directions[3][3];
    double soft_iron[3][3];
    double hard_iron_a_per_m[3];
    double noise_a_per_m, linear_range_a_per_m, saturation_a_per_m;
    double beta_deg; /* y's direction: (sin beta, cos beta, 0); kept for describe */
} kmz_truth;

typedef struct {
    double heading_deg, pitch_deg, roll_deg, temperature_c, magnet_a_per_m, earth_field_a_per_m, inclination_deg,
        declination_deg, sensitivity_scale;
    int field_override;
    double field_a_per_m[3];
} kmz_env;

typedef struct {
    kmz_truth p;
    kmz_env env;
    int magnetisation[3];   /* +1 after SET, -1 after RESET */
    double coil_current_ma[3]; /* what the coil drivers drive (the DAC model sets it) */
    uint64_t rng;
} kmz_physics;

/* The runner's default board: typical offsets, sensitivities, gains, hard iron and noise (fixed, not drawn). */
void kmz_physics_default(kmz_physics *m);
void kmz_physics_field_at_board(const kmz_physics *m, double out[3]);
double kmz_physics_sensed_field(const kmz_physics *m, int axis);
/* The pre-amplifier's output for one conversion of axis, volts relative to its 2.5 V reference (noise when asked). */
double kmz_physics_preamp_v(kmz_physics *m, int axis, int with_noise);
/* "key v1 [v2 v3]" of the truth or environment (the control endpoint's set/param, the vector checker): 0 when understood */
int kmz_physics_set(kmz_physics *m, const char *key, const double *v, int n);

#endif
