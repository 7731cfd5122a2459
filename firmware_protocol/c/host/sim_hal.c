/*
 * A simulated KMZ52 front end behind the HAL: the conformance sensor model of PROTOCOL.md 9.3, the
 * same model as the Python simulator's profile=conformance (mocks/profiles/conformance.toml), so the
 * conformance transcripts check reading values on both. At heading 0 (the model's): a 48 A/m field
 * at 67 deg inclination, S = 16 (mV/V)/(kA/m), offsets +0.4 and -0.6 mV/V, 5 V supply, gain 100, a
 * 16-bit +/-2.048 V ADC (round to nearest, clipped), coils of 22 A/m per mA on a 16-bit +/-10 mA
 * DAC, the bridge sign following the last flip (SET at power-up), temperature 25.000 degC, no noise.
 * Change nothing here without changing 9.3 and the profile.
 */
#define _DEFAULT_SOURCE
#include <errno.h>
#include <math.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "sim_hal.h"

static const double SENSITIVITY = 16.0, SUPPLY = 5.0, GAIN = 100.0, FULL_SCALE = 2.048, COIL = 22.0, DAC_MA = 10.0;

static int32_t read_adc(void *ctx, uint8_t axis)
{
    sim_hw *hw = (sim_hw *)ctx;
    double coil_ma = (double)hw->dac[axis] / 32768.0 * DAC_MA;
    double h = hw->field[axis] + COIL * coil_ma;
    double bridge = hw->magnetisation[axis] * SENSITIVITY * h / 1000.0 + hw->offset_mv_per_v[axis];
    double code = bridge / 1000.0 * SUPPLY * GAIN / (FULL_SCALE / 32768.0);
    if (code > 32767.0) code = 32767.0;
    if (code < -32768.0) code = -32768.0;
    return (int32_t)lround(code);
}

static void write_dac(void *ctx, uint8_t axis, int32_t code) { ((sim_hw *)ctx)->dac[axis] = code; }

static void flip_pulse(void *ctx, uint8_t polarity)
{
    sim_hw *hw = (sim_hw *)ctx;
    int i;
    for (i = 0; i < 3; i++) hw->magnetisation[i] = polarity == 1 ? 1 : -1;
}

static int32_t temperature(void *ctx) { (void)ctx; return 25000; }
static int accel(void *ctx, int32_t out[3]) { (void)ctx; (void)out; return -1; }

static void delay_us(void *ctx, uint32_t us) { (void)ctx; (void)us; }

static uint32_t now_us(void *ctx)
{
    struct timespec t;
    (void)ctx;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (uint32_t)((uint64_t)t.tv_sec * 1000000u + (uint64_t)t.tv_nsec / 1000u);
}

static int send_bytes(void *ctx, const uint8_t *data, uint16_t length, int priority)
{
    sim_hw *hw = (sim_hw *)ctx;
    size_t done = 0;
    while (done < length) {
        ssize_t n;
        if (hw->master < 0) return 0;
        n = write(hw->master, data + done, length - done);
        if (n < 0) {
            if (errno == EAGAIN || errno == EINTR) { usleep(200); continue; }
            return 0; /* the line is gone: what was sent is lost, as on a cable pulled */
        }
        done += (size_t)n;
    }
    (void)priority; /* a pty takes whole frames in order (it blocks when full): no queue to overtake */
    return 0;
}


void sim_hal_set_heading(sim_hw *hw, double heading_deg)
{
    double heading = heading_deg * M_PI / 180.0, horizontal = 48.0 * cos(67.0 * M_PI / 180.0);
    hw->field[0] = horizontal * cos(heading);
    hw->field[1] = -horizontal * sin(heading);
}


void sim_hal_setup(sim_hw *hw, kmz_hal *hal, kmz_board_config *cfg, double heading_deg)
{
    static const kmz_board_config config = {"C-SIM-0001", {0, 1, 0}, 0x03, 0x06, 16, 16, 2.048f, 100.0f, 5.0f,
                                            10.0f, {22.0f, 22.0f, 0.0f}, 1.0f, 100, 50, 0};
    kmz_hal h = {read_adc, write_dac, flip_pulse, temperature, accel, delay_us, now_us, send_bytes, NULL, NULL,
                 {NULL, NULL, NULL, NULL, NULL, 0, 0, 0, 0, 0}, hw, NULL, NULL, NULL};
    memset(hw, 0, sizeof *hw);
    kmz_flash_model_init(&hw->flash, hw->nvm, sizeof hw->nvm);
    kmz_flash_model_nvm(&hw->flash, &h.nvm, SIM_PAGE, 4, SIM_PAGE, 2u * SIM_PAGE);
    hw->master = -1;
    for (int i = 0; i < 3; i++) hw->magnetisation[i] = 1; /* as after SET (9.3), until the first flip */
    sim_hal_set_heading(hw, heading_deg);
    hw->field[2] = 48.0 * sin(67.0 * M_PI / 180.0);
    hw->offset_mv_per_v[0] = 0.4;
    hw->offset_mv_per_v[1] = -0.6;
    *hal = h;
    *cfg = config;
}
