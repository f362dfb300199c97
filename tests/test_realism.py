"""Sensing realism: presets, the ToF error split, detection flicker, mounting, IMU vibration through the
firmware filter, lever arm, sensitivity errors, air currents and read-out latency."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from envs.air import AirConfig, AirCurrent
from envs.imu import Imu, ImuConfig
from envs.realism import parse_realism, sim_config
from envs.scenes import build_scene
from envs.simulation import SimConfig, Simulation
from envs.tof import STATUS_NEW, ToFArray, ToFConfig

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
QUIET_IMU = dict(gyro_noise_density=0.0, acc_noise_density=0.0, gyro_bias_random_walk=0.0,
                 acc_bias_random_walk=0.0, gyro_turn_on_bias_std=0.0, acc_turn_on_bias_std=0.0)


def test_datasheet_preset_is_the_default_configuration():
    assert sim_config("datasheet") == SimConfig()
    assert sim_config("flight").realism == "flight"
    assert sim_config("flight:0.5").realism == "flight:0.5"


def test_a_term_turned_off_changes_only_its_fields():
    full, off = sim_config("flight"), sim_config("flight-vibration-air")
    assert off.realism == "flight-vibration-air"
    assert off.imu.vibration_acc_mps2 == 0.0 and off.air.speed_std_mps == 0.0
    assert dataclasses.replace(off.imu, vibration_acc_mps2=full.imu.vibration_acc_mps2,
                               vibration_gyro_rad_s=full.imu.vibration_gyro_rad_s) == full.imu
    assert off.tof == full.tof and off.quad == full.quad


@pytest.mark.parametrize("text", ["lab", "flight:x", "flight:-1", "flight:9", "", "flight-gremlins",
                                  "datasheet-air"])
def test_bad_realism_strings_are_rejected_with_the_string_named(text):
    with pytest.raises(ValueError, match="realism"):
        parse_realism(text)


def test_error_scale_multiplies_every_error_and_zero_keeps_the_timing():
    full, half, zero = sim_config("flight"), sim_config("flight:0.5"), sim_config("flight:0")
    assert half.tof.zone_offset_std_mm == pytest.approx(0.5 * full.tof.zone_offset_std_mm)
    assert half.imu.noise_scale == pytest.approx(0.5)
    assert half.air.speed_std_mps == pytest.approx(0.5 * full.air.speed_std_mps)
    assert zero.tof.noise_rel == 0.0 and zero.imu.acc_scale_std == 0.0 and zero.quad.drag_scale_std == 0.0
    assert zero.tof.stagger and zero.tof.latency_s == full.tof.latency_s


def _static_front_wall(pb_client, cfg: ToFConfig, flights: int, frames: int) -> np.ndarray:
    """Front-view centre-zone depths [mm] (flights, frames, 8, 8), 1.5 m from a white wall."""
    scene = build_scene("empty_room", pb_client, seed=0, size=(6.0, 6.0, 3.0))
    tof = ToFArray(cfg)
    rng = np.random.default_rng(3)
    out = np.zeros((flights, frames, 8, 8))
    for f in range(flights):
        tof.reset(rng)
        for k in range(frames):
            out[f, k] = tof.capture(pb_client, scene, [1.5, 0.0, 1.5], IDENTITY, rng, t_s=100.0)[0][0]
    return out


def test_systematic_error_is_fixed_within_a_flight_and_temporal_noise_is_repeatability(pb_client):
    cfg = ToFConfig(noise_floor_mm=3.0, noise_rel=0.002, sensor_offset_std_mm=8.0, zone_offset_std_mm=4.0,
                    range_scale_std=0.0, warmup_drift_mm=0.0)
    depth = _static_front_wall(pb_client, cfg, flights=24, frames=40)  # wall depth 1480 mm
    temporal = depth.std(axis=1)  # per flight and zone
    # Repeatability max(3 mm, 0.2 % of 1480 mm) = 3 mm; the 1 mm quantisation adds 1/12 mm^2.
    assert np.sqrt((temporal**2).mean()) == pytest.approx(math.sqrt(9.0 + 1.0 / 12.0), rel=0.05)
    # The flight means scatter by the systematic sigma, sqrt(8^2 + 4^2) = 8.9 mm, around the truth.
    means = depth.mean(axis=1)
    assert means.std() == pytest.approx(math.hypot(8.0, 4.0), rel=0.3)
    assert abs(means.mean() - 1480.0) < 6.0


def test_warm_up_drift_decays_with_its_time_constant(pb_client):
    cfg = ToFConfig(noise_floor_mm=0.0, noise_rel=0.0, warmup_drift_mm=20.0, warmup_tau_s=10.0,
                    warmup_elapsed_max_s=0.0)
    scene = build_scene("empty_room", pb_client, seed=0, size=(6.0, 6.0, 3.0))
    tof = ToFArray(cfg)
    rng = np.random.default_rng(0)
    tof.reset(rng)
    early = tof.capture(pb_client, scene, [1.5, 0.0, 1.5], IDENTITY, rng, t_s=0.0)[0][0].astype(float)
    late = tof.capture(pb_client, scene, [1.5, 0.0, 1.5], IDENTITY, rng, t_s=100.0)[0][0].astype(float)
    amp = tof.warmup_mm[0, 0, 0]
    assert 10.0 <= amp <= 30.0
    np.testing.assert_allclose(early - late, amp, atol=1.0)


def test_soft_detection_makes_weak_returns_flicker_and_hard_detection_does_not(pb_client):
    # Grey wall (17 %) at about 1.3 m: near its detection range, sqrt(0.17 / 0.88) * 3.5 m = 1.54 m.
    scene = build_scene("empty_room", pb_client, seed=0, size=(6.0, 6.0, 3.0), wall_material="grey")
    rng = np.random.default_rng(1)
    counts = {}
    for softness in (0.0, 0.3):
        tof = ToFArray(ToFConfig(noise=False, detection_softness=softness))
        statuses = np.stack([tof.capture(pb_client, scene, [1.7, 0.0, 1.5], IDENTITY, rng)[1][0]
                             for _ in range(30)])
        counts[softness] = (statuses[1:] == STATUS_NEW).sum()
    assert counts[0.0] == 0  # hard threshold: zones stay as they are
    assert counts[0.3] > 20  # reacquired zones report "newly acquired"


def test_mounting_misalignment_tilts_a_flat_wall_reading_and_is_drawn_per_flight(pb_client):
    scene = build_scene("empty_room", pb_client, seed=0, size=(6.0, 6.0, 3.0))
    tof = ToFArray(ToFConfig(noise=False, misalignment_std_deg=2.0))
    tof.reset(np.random.default_rng(5))
    first = tof.capture(pb_client, scene, [1.5, 0.0, 1.5], IDENTITY)[0][0].astype(float)
    # A rotated sensor sees the wall obliquely: depth along its own boresight varies across the grid.
    assert first.max() - first.min() > 10.0
    rot = tof.mount_rotation.copy()
    tof.reset(np.random.default_rng(5))
    np.testing.assert_array_equal(tof.mount_rotation, rot)
    tof.reset(np.random.default_rng(6))
    assert not np.allclose(tof.mount_rotation, rot)


def test_vibration_line_is_scaled_by_the_firmware_butterworth_gain():
    # One rotor at a fixed speed, in-plane vibration only: the sampled amplitude is A |H(f)|.
    rpm = 18054.0
    f = rpm / 60.0
    cfg = ImuConfig(**QUIET_IMU, vibration_acc_mps2=4.0, vibration_axial_ratio=0.0, acc_lpf_hz=30.0,
                    sensor_rate_hz=1000.0)
    imu = Imu(cfg)
    imu.reset(np.random.default_rng(0))
    imu._rotor_amp[:] = [[1.0, 0.0, 0.0, 0.0]]
    rng = np.random.default_rng(1)
    acc = np.stack([imu.measure(np.zeros((1, 3)), np.zeros((1, 3)), rng, rotor_rpm=np.full((1, 4), rpm))[1][0]
                    for _ in range(2000)])
    magnitude = np.hypot(acc[:, 0], acc[:, 1])
    ohm = math.tan(math.pi * 30.0 / 1000.0)
    c = 1 + math.sqrt(2) * ohm + ohm**2
    zi = np.exp(-2j * math.pi * f / 1000.0)
    gain = abs(ohm**2 / c * (1 + zi) ** 2 / (1 + 2 * (ohm**2 - 1) / c * zi + (1 - math.sqrt(2) * ohm + ohm**2) / c * zi**2))
    np.testing.assert_allclose(magnitude, 4.0 * gain, rtol=1e-9)
    assert 0.002 < gain < 0.01  # a 30 Hz low-pass at 1 kHz passes about 0.5 % of a 300 Hz line


def test_lever_arm_adds_the_centripetal_acceleration():
    r = (0.01, 0.0, 0.0)
    imu = Imu(ImuConfig(**QUIET_IMU, lever_arm_m=r))
    rng = np.random.default_rng(0)
    imu.reset(rng)
    w = 10.0  # rad/s about body z
    for _ in range(3):
        _, acc = imu.measure(np.array([[0.0, 0.0, w]]), np.array([[0.0, 0.0, 9.81]]), rng)
    np.testing.assert_allclose(acc[0], [-w * w * r[0], 0.0, 9.81], atol=1e-12)


def test_sensitivity_errors_multiply_the_true_signal():
    imu = Imu(ImuConfig(**QUIET_IMU, gyro_scale_std=0.01, acc_cross_axis_std=0.01))
    rng = np.random.default_rng(2)
    imu.reset(rng)
    omega, force = np.array([[1.0, -2.0, 0.5]]), np.array([[0.3, 0.0, 9.81]])
    gyro, acc = imu.measure(omega, force, rng)
    np.testing.assert_allclose(gyro[0], imu.gyro_matrix[0] @ omega[0], atol=1e-12)
    np.testing.assert_allclose(acc[0], imu.acc_matrix[0] @ force[0], atol=1e-12)
    assert not np.allclose(gyro, omega) and np.allclose(np.diag(imu.acc_matrix[0]), 1.0)


def test_air_current_keeps_its_stationary_spread():
    cfg = AirConfig(speed_std_mps=0.1, vertical_ratio=0.5, tau_s=1.0)
    air = AirCurrent(cfg, dt_s=0.005)
    rng = np.random.default_rng(0)
    air.reset(rng)
    v = np.stack([air.step(rng) for _ in range(100_000)])  # 500 s, 500 correlation times
    np.testing.assert_allclose(v.std(axis=0), [0.1, 0.1, 0.05], rtol=0.1)


def test_drag_reads_airspeed_in_moving_air():
    from envs.controller import CascadedController, ControllerConfig, Setpoint

    base = SimConfig()
    cfg = dataclasses.replace(base, imu=dataclasses.replace(base.imu, noise=False))
    with Simulation("empty_room", 0, cfg) as sim:
        ctrl = CascadedController(cfg.quad, ControllerConfig())
        hold = Setpoint(pos=(0.0, 0.0, 1.5), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw=0.0, yaw_rate=0.0)

        def controller(t, gyro, acc, truth):
            return ctrl.compute(truth.pos, truth.vel, truth.quat, gyro, hold, 1.0 / 200.0)

        sim.reset(np.array([0.0, 0.0, 1.5]), 0.0, controller)
        sim.air_velocity = (1.0, 0.0, 0.0)  # 1 m/s of air along +x past a hovering drone
        for _ in range(15):
            frame = sim.step_frame(controller)
    # Held in place against the air, the drone leans into it and the accelerometer reads the drag's
    # reaction along the air's direction: -k sum(w) (v - v_air) / m > 0 on body x.
    assert np.mean(frame.imu[:, 3]) > 0.05


def test_latency_captures_every_view_before_the_frame_time():
    base = SimConfig()
    cfg = dataclasses.replace(base, tof=dataclasses.replace(base.tof, stagger=True, latency_s=0.01))
    with Simulation("empty_room", 0, cfg) as sim:
        frame = sim.reset(np.array([0.0, 0.0, 1.5]), 0.0, lambda t, g, a, s: np.full(4, cfg.quad.hover_rpm))
        frame = sim.step_frame(lambda t, g, a, s: np.full(4, cfg.quad.hover_rpm))
    np.testing.assert_allclose(frame.view_t, frame.t - 0.01 - 0.008 * np.arange(5, -1, -1), atol=0.5 / 600 + 1e-12)


def test_flight_preset_flies_and_records_its_name(tmp_path):
    from tio_gym.collect import collect, plan_jobs
    from tio_gym.dataset import read_attrs

    jobs = plan_jobs("empty_room", "circle", 1, 0, 4.0)
    summary = collect(jobs, tmp_path, sim_config("flight"), workers=1, progress=False)
    assert summary["files"] == 1 and not summary["failed"]
    attrs = read_attrs(tmp_path / jobs[0].file)
    config = attrs["config"]
    assert config["realism"] == "flight" and config["tof"]["stagger"] is True
    with pytest.raises(ValueError, match="another simulator configuration"):
        collect(jobs, tmp_path, SimConfig(), workers=1, progress=False)
