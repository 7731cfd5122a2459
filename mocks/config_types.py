"""The simulator's configuration as a TypedDict: generated from mocks/config.py KEYS; do not edit.

Regenerate with `python -m tools.gen_mock_config`; tests/mocks/test_mock_config_types.py fails when it
drifts.
"""

from typing import TypedDict


class MockConfig(TypedDict):
    """Every key of a simulated board's configuration, with its type (mocks.config.KEYS)."""

    serial_number: str  # board serial number; empty: derived from the seed
    axes: str  # fitted field axes: xy (KMZ52) or xyz (KMZ52 + KMZ51)
    accelerometer: bool  # accelerometer fitted
    supply_v: float  # bridge supply voltage
    preamp_gain: float  # nominal pre-amplifier gain
    adc_bits: int  # ADC resolution
    adc_full_scale_v: float  # ADC input range is +/- this
    dac_bits: int  # compensation DAC resolution
    dac_full_scale_ma: float  # compensation current range is +/- this per coil
    coil_field_factor_a_per_m_per_ma: float  # compensation coil field factor at 25 degC
    coil_tempco_pct_per_k: float  # coil field factor temperature coefficient, nominal (the note's 0.01 %/K); each coil'
    flip_current_a: float  # flip pulse current
    flip_coil: str  # flip coil state: ok or dead (a flip pulse does nothing)
    conversion_time_us: int  # ADC conversion time
    flip_settle_us: int  # settling time after a flip pulse
    temperature_sensor: bool  # a temperature sensor is fitted (false: READ_TEMPERATURE is NOT_FITTED, stream samples ca
    calibration_storage: bool  # calibration storage is fitted (false: every CAL_ request is NOT_FITTED, cal_capacity 0)
    cal_capacity: int  # largest calibration record the storage holds (IDENTIFY cal_capacity); each of the two slots is
    max_payload: int  # largest payload the board sends or accepts; below 1024 the board speaks protocol version 2 only
    max_averaging: int  # averaging limit the board advertises (0: the most its ADC allows, min(65535, 2^(32-adc_bits)))
    boot_ms: float  # deaf time after power-up and after RESET: bytes sent meanwhile are lost
    reply_overtakes_stream: bool  # a reply goes out before stream frames still waiting in the transmit buffer (a priori
    sensitivity_mv_per_v_per_ka_per_m: float  # nominal bridge sensitivity at 25 degC
    sensitivity_tempco_pct_per_k: float  # bridge sensitivity temperature coefficient, nominal (the note's -0.31 %/K); e
    linear_range_a_per_m: float  # field magnitude up to which the bridge is linear
    saturation_a_per_m: float  # asymptotic sensed field beyond the linear range
    upset_field_a_per_m: float  # field against the magnetisation, along the easy axis, that flips a sensor unprompted
    hysteresis_a_per_m: float  # residual field error after an excursion beyond the linear range, until the next flip
    noise_a_per_m: float  # RMS field noise per axis per conversion
    accel_noise_g: float  # RMS accelerometer noise per axis per reading
    draw: str  # how toleranced values are drawn: uniform within, or limit (at it)
    offset_tol_mv_per_v: float  # bridge offset tolerance at 25 degC
    offset_drift_tol_uv_per_v_per_k: float  # bridge offset drift tolerance
    beta_tol_deg: float  # non-orthogonality tolerance
    delta_s_tol_pct: float  # sensitivity difference tolerance between channels
    gain_tol_pct: float  # pre-amplifier gain tolerance
    misalignment_tol_deg: float  # KMZ51 and accelerometer mounting misalignment
    hard_iron_tol_pct: float  # hard-iron field magnitude, % of the horizontal field
    sensitivity_tempco_tol_pct_per_k: float  # per-axis spread of the sensitivity tempco around sensitivity_tempco_pct_p
    coil_tempco_tol_pct_per_k: float  # per-coil spread of the coil field factor tempco around coil_tempco_pct_per_k (th
    soft_iron_tol_pct: float  # soft-iron matrix deviation from identity, %
    beta_deg: float  # non-orthogonality of the y sensor towards +x
    delta_s_pct: float  # y channel sensitivity relative to x, %
    offset_x_mv_per_v: float  # x bridge offset at 25 degC
    offset_y_mv_per_v: float  # y bridge offset at 25 degC
    offset_z_mv_per_v: float  # z bridge offset at 25 degC
    hard_iron_x_a_per_m: float  # hard-iron field, board x
    hard_iron_y_a_per_m: float  # hard-iron field, board y
    hard_iron_z_a_per_m: float  # hard-iron field, board z
    earth_field_a_per_m: float  # earth field strength (48 A/m: the note's Hamburg)
    inclination_deg: float  # earth field inclination, positive down
    declination_deg: float  # declination, east positive
    heading_deg: float  # magnetic heading, clockwise from magnetic north
    pitch_deg: float  # pitch, nose up positive
    roll_deg: float  # roll, right side down positive
    temperature_c: float  # board temperature
    magnet_a_per_m: float  # field of a magnet near the board, along board (x+y)/sqrt2
    seed: int  # random seed: chooses the board's drawn values and its noise
    simulated_time: bool  # the host that opens this port in its own process and the board share a simulated clock: boot
    nvm_file: str  # file keeping the board's non-volatile memory between runs; empty: in memory
    tx_buffer_bytes: int  # board transmit buffer (serial) or FIFO (I2C); stream samples that do not fit are dropped
    power_cut_at_byte: int  # lose power at the Nth byte programmed by the next calibration write (0: never); the board
    line_baud: int  # pace the serial output as a UART at this baud rate, 8N1 (0: as fast as the host reads)
    temperature_ramp_c_per_s: float  # the board warms (or cools) at this rate from the start, like a board in a climate
    byte_drop_rate: float  # probability that a byte on the serial line is lost (either direction)
    byte_corrupt_rate: float  # probability that a byte on the serial line has a bit flipped
    mutant: str  # a planted bug for mutation testing of the conformance checker (mocks/mutants.py; empty: none)
    control_idle_s: float  # a control connection silent this long is closed (PROTOCOL.md 8 R8-idle: 10 s)
    stall_ms: float  # every reply is delayed by this long (a slow or busy board)
    reset_every: int  # the board resets itself after every N commands (0: never)
    hang_after: int  # the firmware hangs at its Nth command (once): no answer, ever, until the board is power-cycled (0
    upset_flip_after: int  # a disturbing field flips the x sensor unprompted at the Nth reading (0: never)
    unplug_after: int  # the port goes away after N commands (0: never)
    replug_after: float  # seconds after an unplug at which the port comes back (0: never)
    board_address: int  # 7-bit I2C address the simulated board answers at
    nack_rate: float  # probability that a transfer is NACKed
    nack_at: int  # from the Nth transfer on, every transfer NACKs in its data phase (0: never)
    bit_flip_rate: float  # probability that a transferred bit is flipped (either direction)
