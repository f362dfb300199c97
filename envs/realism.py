"""Sensing realism presets: the simulator's sensor, timing and aerodynamic imperfections as one named choice.

Two presets, each a complete `SimConfig`:

- `datasheet`: the sensor models read straight off the datasheets. The ToF's +-5 % ranging accuracy
  (ST DS13754) is independent noise in every frame, the IMU has the BMI088's white noise and biases at
  rest, the rotor drag is exact and the air still. Kept for comparison; `SimConfig()`'s own fields.
- `flight` (the default, DEFAULT_REALISM): the drone as it flies. The ToF error is split as ST defines
  ranging error, into accuracy (a systematic part: offsets, range-proportional bias and warm-up drift, fixed
  over a flight) and repeatability (a temporal part growing with range and falling with the return signal);
  returns near the detection limit flicker; each sensor sits slightly misaligned and the six are polled in turn with a
  read-out latency. The IMU adds rotor vibration through the Crazyflie firmware's filters, scale-factor,
  cross-axis and temperature errors and a lever arm; rotor drag and thrust vary per flight, and the drone
  flies through moving air.

`error_scale` multiplies every error magnitude of a preset (noise, systematic errors, misalignment, timing
jitter, aerodynamic variation, air speed): 0 is a perfect sensor on the preset's geometry and timing, 2 a
sensor twice as bad. A realism string is `NAME[-TERM...][:SCALE]`: `flight:0.5`, or `flight-vibration-air`,
the flight preset without the named imperfections (TERMS).

Each value's source is beside it. Values marked "engineering estimate" have no published figure this
project could read; they are chosen inside the band the cited datasheet allows, and their effect on the
estimators is measured in the calibration report (docs/realism.md).
"""

from __future__ import annotations

import dataclasses
import math

from envs.air import AirConfig
from envs.imu import ImuConfig
from envs.quadrotor import QuadrotorParams
from envs.simulation import SimConfig
from envs.tof import ToFConfig

REALISM_PRESETS = ("datasheet", "flight")
DEFAULT_REALISM = "flight"

# -- flight: ToF (VL53L5CX / TOFSense-M class) -----------------------------------------------------------
FLIGHT_TOF = dict(
    # Repeatability (temporal) of a white target at normal incidence: 1-sigma max(3 mm, 0.5 % of depth),
    # growing as 1 / sqrt(signal) for darker or oblique targets (shot noise; Caroleo, Albini, Maiolino,
    # "On the Characterisation of the Time-of-Flight VL53L5CX Sensor ... for Indoor Robotics Applications":
    # higher uncertainty for dark targets). Engineering estimate of the split: the datasheet's +-5 %
    # accuracy band holds the systematic terms below at about 3 sigma; what is left is repeatability.
    noise_floor_mm=3.0,
    noise_rel=0.005,
    reflectance_noise=True,
    noise_max_factor=4.0,
    # Accuracy (systematic, per flight): a per-sensor offset, a per-zone fixed pattern and a bias
    # proportional to depth (Caroleo et al.: a near-linear range-dependent bias). Engineering estimates
    # inside DS13754's +-5 % band: 8 mm, 4 mm and 1.5 % (1-sigma).
    sensor_offset_std_mm=8.0,
    zone_offset_std_mm=4.0,
    range_scale_std=0.015,
    # Warm-up drift (Caroleo et al.: a transient warm-up effect before the readings stabilise): 10 mm at
    # power-on decaying over 2 min, frame 0 up to 5 min after power-on. Engineering estimate.
    warmup_drift_mm=10.0,
    warmup_tau_s=120.0,
    warmup_elapsed_max_s=300.0,
    # Detection near the threshold: a ln(S/T) width of 0.15 (P(detect) from 12 % to 88 % over S/T 0.75 to
    # 1.35). Engineering estimate; Caroleo et al. find invalid rates below 10 % on targets in range.
    detection_softness=0.15,
    # Detection range of a white (88 %) target, dark: 4.0 m, the VL53L5CX's rated 8x8 ranging distance at
    # 15 Hz ("up to 400 cm", ST DS13754; the datasheet preset keeps ToFConfig's 3.5 m, the low end of that
    # band). Calibrated: the top of the sourced band, where the ToF path carries the motion as on the real
    # deck (the calibration's target, ToF-only at 1.1-1.6x the TIO-Former's ATE; `tio-gym calibrate-realism`).
    white_range_m=4.0,
    # Mounting: 1 deg (1-sigma per axis) of a hand-assembled six-module deck. Engineering estimate.
    misalignment_std_deg=1.0,
    # Timing: the six modules polled in turn, 8 ms apart (the driver's 6-10 ms, docs/design.md section 4); the last
    # view read out 5 ms before its timestamp (a 404-byte 8x8 frame at 921,600 baud takes 4.4 ms) with
    # 2 ms of jitter (Linux UART scheduling on the companion computer; engineering estimate).
    stagger=True,
    stagger_dt_s=0.008,
    latency_s=0.005,
    latency_jitter_s=0.002,
)

# -- flight: IMU (BMI088 on the Crazyflie 2.1) ------------------------------------------------------------
FLIGHT_IMU = dict(
    # Scale factor and cross-axis sensitivity, 0.5 % (1-sigma): the order of the BMI088's sensitivity
    # tolerance and cross-axis figures (Bosch BST-BMI088-DS001; the firmware rescales the accelerometer's
    # norm to 1 g at rest, sensors_bmi088_bmp3xx.c, which leaves the per-axis spread). Engineering estimate.
    gyro_scale_std=0.005,
    acc_scale_std=0.005,
    gyro_cross_axis_std=0.005,
    acc_cross_axis_std=0.005,
    # Offset temperature coefficients, 1-sigma per axis: 0.015 deg/s/K and 0.2 mg/K, the order of the
    # BMI088's TCO figures (BST-BMI088-DS001), with the board warming 8 K over 2 min from the motors and
    # regulator once they run (engineering estimate).
    gyro_temp_coeff_std=math.radians(0.015),
    acc_temp_coeff_std=0.2e-3 * 9.80665,
    warmup_delta_k=8.0,
    warmup_tau_s=120.0,
    # IMU 5 mm above the centre of mass (the battery hangs under the board; Bitcraze does not publish the
    # offset, crazyflie-firmware issue #897). Engineering estimate.
    lever_arm_m=(0.0, 0.0, 0.005),
    # Rotor vibration: the firmware reads the BMI088 at 1 kHz and low-passes the gyro at 80 Hz and the
    # accelerometer at 30 Hz with a 2nd-order Butterworth (crazyflie-firmware sensors_bmi088_bmp3xx.c:
    # SENSORS_READ_RATE_HZ, GYRO_LPF_CUTOFF_FREQ, ACCEL_LPF_CUTOFF_FREQ; filter.c lpf2p). The unfiltered
    # once-per-revolution amplitude per rotor at hover (4 m/s^2, 0.2 rad/s; 50 % lognormal spread between
    # propellers) is an engineering estimate, set by the calibration (docs/realism.md).
    vibration_acc_mps2=4.0,
    vibration_gyro_rad_s=0.2,
    vibration_spread=0.5,
    vibration_axial_ratio=0.5,
    sensor_rate_hz=1000.0,
    acc_lpf_hz=30.0,
    gyro_lpf_hz=80.0,
)

# -- flight: aerodynamics ---------------------------------------------------------------------------------
FLIGHT_QUAD = dict(
    # Rotor drag varies with the propellers' condition and flapping: 15 % (1-sigma, lognormal) per flight
    # around Forster 2015's identification; each rotor's thrust and torque coefficient 3 % (brushed
    # 7 x 16 mm motors and 45 mm propellers). Engineering estimates.
    drag_scale_std=0.15,
    thrust_spread_std=0.03,
)
# Air currents: 0.1 m/s (1-sigma per horizontal axis), so that 95 % of the time the air moves under the
# 0.2 m/s draught limit of ASHRAE 55 / ISO 7730 for occupied offices; 5 s correlation time (engineering
# estimate for room-scale ventilation and the drone's own recirculating downwash).
FLIGHT_AIR = dict(speed_std_mps=0.1, vertical_ratio=0.5, tau_s=5.0)

# The imperfections of the flight preset by name, each the fields that turn it off: `flight-NAME` is the
# flight preset without it (the calibration report's sensitivity table).
TERMS: dict[str, dict[str, dict]] = {
    "tof_noise": {"tof": dict(noise_floor_mm=0.0, noise_rel=0.0)},
    "tof_bias": {"tof": dict(sensor_offset_std_mm=0.0, zone_offset_std_mm=0.0, range_scale_std=0.0,
                             warmup_drift_mm=0.0)},
    "detection": {"tof": dict(detection_softness=0.0)},
    "mounting": {"tof": dict(misalignment_std_deg=0.0)},
    "timing": {"tof": dict(stagger=False, latency_s=0.0, latency_jitter_s=0.0)},
    "vibration": {"imu": dict(vibration_acc_mps2=0.0, vibration_gyro_rad_s=0.0)},
    "imu_sensitivity": {"imu": dict(gyro_scale_std=0.0, acc_scale_std=0.0, gyro_cross_axis_std=0.0,
                                    acc_cross_axis_std=0.0)},
    "imu_temperature": {"imu": dict(gyro_temp_coeff_std=0.0, acc_temp_coeff_std=0.0)},
    "lever_arm": {"imu": dict(lever_arm_m=(0.0, 0.0, 0.0))},
    "drag_variation": {"quad": dict(drag_scale_std=0.0, thrust_spread_std=0.0)},
    "air": {"air": dict(speed_std_mps=0.0)},
}

# The magnitudes error_scale multiplies, per sub-config.
_TOF_ERRORS = ("noise_floor_mm", "noise_rel", "sensor_offset_std_mm", "zone_offset_std_mm", "range_scale_std",
               "warmup_drift_mm", "misalignment_std_deg", "latency_jitter_s")
_IMU_ERRORS = ("noise_scale", "gyro_scale_std", "acc_scale_std", "gyro_cross_axis_std", "acc_cross_axis_std",
               "gyro_temp_coeff_std", "acc_temp_coeff_std")
_QUAD_ERRORS = ("drag_scale_std", "thrust_spread_std")
_AIR_ERRORS = ("speed_std_mps",)


def parse_realism(text: str) -> tuple[str, float, tuple[str, ...]]:
    """`NAME[-TERM...][:SCALE]` -> (preset name, error scale, terms turned off); raises ValueError naming the
    problem. Terms (TERMS) apply to the flight preset only."""
    if not isinstance(text, str):
        raise ValueError(f"realism={text!r}: expected a string such as 'flight', 'flight:0.5' or 'flight-air'")
    head, _, scale_text = text.partition(":")
    name, *off = head.split("-")
    if name not in REALISM_PRESETS:
        raise ValueError(f"realism={text!r}: unknown preset {name!r}; expected one of {', '.join(REALISM_PRESETS)}")
    for term in off:
        if term not in TERMS:
            raise ValueError(f"realism={text!r}: unknown term {term!r}; expected one of {', '.join(TERMS)}")
    if off and name != "flight":
        raise ValueError(f"realism={text!r}: terms can be turned off only in the flight preset")
    scale = 1.0
    if scale_text:
        try:
            scale = float(scale_text)
        except ValueError:
            raise ValueError(f"realism={text!r}: error scale {scale_text!r} is not a number") from None
        if not (math.isfinite(scale) and 0.0 <= scale <= 4.0):
            raise ValueError(f"realism={text!r}: error scale {scale} must be in [0, 4]")
    return name, scale, tuple(off)


def _scaled(config, names: tuple[str, ...], factor: float):
    return dataclasses.replace(config, **{n: getattr(config, n) * factor for n in names})


def sim_config(realism: str = DEFAULT_REALISM, base: SimConfig | None = None) -> SimConfig:
    """The SimConfig of a realism string (module docstring), built on `base`'s clocks (default SimConfig()).

    The preset replaces every sensor, vehicle and air field it names; `base`'s other fields stay."""
    name, scale, off = parse_realism(realism)
    base = base if base is not None else SimConfig()
    if name == "datasheet":
        parts = dict(tof=ToFConfig(), imu=ImuConfig(), quad=QuadrotorParams(), air=AirConfig())
    else:
        fields = {"tof": dict(FLIGHT_TOF), "imu": dict(FLIGHT_IMU), "quad": dict(FLIGHT_QUAD), "air": dict(FLIGHT_AIR)}
        for term in off:
            for part, values in TERMS[term].items():
                fields[part].update(values)
        parts = dict(tof=ToFConfig(**fields["tof"]), imu=ImuConfig(**fields["imu"]),
                     quad=QuadrotorParams(**fields["quad"]), air=AirConfig(**fields["air"]))
    if scale != 1.0:
        for part, names in (("tof", _TOF_ERRORS), ("imu", _IMU_ERRORS), ("quad", _QUAD_ERRORS), ("air", _AIR_ERRORS)):
            parts[part] = _scaled(parts[part], names, scale)
    label = "-".join((name, *off)) + ("" if scale == 1.0 else f":{scale:g}")
    return dataclasses.replace(base, realism=label, **parts)
