"""At-rest IMU calibration: the offsets of the start-up samples or of frame 0's window (refused when that window
cannot be at rest), removed in training, evaluation and streaming."""

import dataclasses

import numpy as np
import pytest
import torch

from estimator.evaluate import model_outputs
from estimator.imu_calibration import (ACC_NOISE_DENSITY, ACC_TURN_ON_BIAS_STD, GYRO_NOISE_DENSITY,
                                       GYRO_TURN_ON_BIAS_STD, IMU_AT_REST, IMU_RATE_HZ, IMU_TURN_ON_BIAS_STD,
                                       IMU_WHITE_STD, REST_SIGMAS, calibrate, imu_rest_offset, model_imu,
                                       rest_sigmas)
from estimator.model import TIOFormer, TIOFormerConfig
from estimator.streaming import StreamingOdometry
from estimator.train import TrainConfig, train

from tests.test_train import TINY, synthetic_flight

TINY_AT_REST = dataclasses.replace(TINY, imu_calibration="at_rest")


def test_rest_offset_is_the_window_mean_less_the_at_rest_reading():
    window = np.tile(IMU_AT_REST, (8, 1))
    window += np.array([0.01, -0.02, 0.03, 0.2, -0.1, 0.05])
    window[:, 3] += np.linspace(-0.01, 0.01, 8)  # white noise around the bias averages out
    np.testing.assert_allclose(imu_rest_offset(window), [0.01, -0.02, 0.03, 0.2, -0.1, 0.05], atol=1e-12)
    assert imu_rest_offset(np.stack([window, window])).shape == (2, 6)
    with pytest.raises(ValueError, match="shape"):
        imu_rest_offset(np.zeros((8, 5)))
    window[2, 4] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        imu_rest_offset(window)


def test_calibrate_removes_each_flights_offset_from_every_window():
    imu = torch.randn(2, 5, 8, 6)
    offset = torch.tensor([[1.0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 2.0]])
    out = calibrate(imu, offset)
    torch.testing.assert_close(out[0, ..., 0], imu[0, ..., 0] - 1.0)
    torch.testing.assert_close(out[1, ..., 5], imu[1, ..., 5] - 2.0)
    torch.testing.assert_close(out[:, :, :, 1:5], imu[:, :, :, 1:5])
    assert model_imu(imu, offset, "none") is imu
    with pytest.raises(ValueError, match="do not match"):
        calibrate(imu, torch.zeros(3, 6))
    with pytest.raises(ValueError, match="imu_calibration"):
        model_imu(imu, offset, "online")
    with pytest.raises(ValueError, match="imu_calibration"):
        TIOFormerConfig(imu_calibration="online")


def test_a_flight_reads_its_offset_at_frame_zero_and_its_slices_keep_it():
    seq = synthetic_flight(40, 0.5, "f")
    np.testing.assert_allclose(seq.imu_offset, imu_rest_offset(seq.imu[0]))
    part = seq.slice(10, 30)
    np.testing.assert_array_equal(part.imu_offset, seq.imu_offset)
    assert not np.allclose(imu_rest_offset(part.imu[0]), seq.imu_offset)  # the slice starts in motion


def _biased(seq, bias):
    return dataclasses.replace(seq, imu=(seq.imu + bias).astype(np.float32), imu_offset=None)


def test_a_calibrated_model_does_not_see_a_constant_imu_bias_and_a_raw_one_does():
    seq = synthetic_flight(30, 0.0, "f")
    bias = np.array([0.017, -0.017, 0.01, 0.2, -0.2, 0.1], dtype=np.float32)  # BMI088 turn-on bias, 1 sigma
    torch.manual_seed(0)
    cal = TIOFormer(TINY_AT_REST).eval()
    raw = TIOFormer(TINY).eval()
    raw.load_state_dict(cal.state_dict())
    a, b = model_outputs(cal, seq)["delta_p"], model_outputs(cal, _biased(seq, bias))["delta_p"]
    c, d = model_outputs(raw, seq)["delta_p"], model_outputs(raw, _biased(seq, bias))["delta_p"]
    assert np.abs(a - b).max() < 1e-3 * np.abs(c - d).max()  # float32 rounding against the bias's effect


def test_streaming_calibrates_on_the_first_window_and_equals_the_sequence_form():
    seq = synthetic_flight(40, 1.0, "f")
    seq = _biased(seq, np.array([0.01, 0.0, -0.01, 0.15, -0.25, 0.05], dtype=np.float32))
    torch.manual_seed(1)
    model = TIOFormer(TINY_AT_REST).eval()
    want = model_outputs(model, seq)["delta_p"]
    odo = StreamingOdometry(model, 2)
    # env 1 streams the flight from frame 10 with its offset given, as a segment of a longer flight
    part = seq.slice(10, 40)
    odo.reset(np.stack([seq.pos[0], part.pos[0]]), np.stack([seq.quat[0], part.quat[0]]))
    odo.reset(part.pos[:1], part.quat[:1], env_ids=[1], imu_offset=part.imu_offset[None])
    got = []
    for t in range(30):
        est = odo.step(np.stack([seq.range_mm[t], part.range_mm[t]]), np.stack([seq.status[t], part.status[t]]),
                       np.stack([seq.imu[t], part.imu[t]]))
        got.append(est.delta_p)
    got = np.array(got)
    np.testing.assert_allclose(got[1:, 0], want[:29], atol=1e-5)
    np.testing.assert_allclose(got[1:, 1], model_outputs(model, part)["delta_p"], atol=1e-5)
    with pytest.raises(ValueError, match="imu_offset"):
        odo.reset(part.pos[:1], part.quat[:1], env_ids=[0], imu_offset=[np.nan] * 6)


def test_fine_tuning_may_switch_the_imu_calibration_but_nothing_else(tmp_path):
    seqs = [synthetic_flight(40, ph, f"t{ph}") for ph in (0.0, 1.0)]
    cfg = TrainConfig(window=12, batch_size=4, epochs=1, samples_per_epoch=8, num_threads=1, seed=0)
    first = train(TINY, seqs[:1], seqs[1:], tmp_path / "a", cfg, progress=False)
    tuned = train(TINY_AT_REST, seqs[:1], seqs[1:], tmp_path / "b", cfg, progress=False,
                  init_checkpoint=first["last_path"])
    assert np.isfinite(tuned["best_val"]["ate_p"])
    with pytest.raises(ValueError, match="different model config"):
        train(dataclasses.replace(TINY_AT_REST, head_hidden=8), seqs[:1], seqs[1:], tmp_path / "c", cfg,
              progress=False, init_checkpoint=first["last_path"])


def test_in_the_env_the_offset_read_at_rest_is_the_simulated_imus_turn_on_bias():
    from envs.tio_env import HoverEnv
    from tests.test_envs import SMALL

    torch.manual_seed(0)
    model = TIOFormer(TIOFormerConfig(**SMALL, imu_calibration="at_rest")).eval()
    # The datasheet IMU: its offset at rest is the turn-on bias alone (the flight preset's scale and cross-axis
    # errors add their reading of gravity to it).
    env = HoverEnv(state_source="estimator", model=model, realism="datasheet")
    for seed in (0, 1):
        env.reset(seed=seed)
        env.step(np.zeros(4, dtype=np.float32))
        flights = env.unwrapped.flights
        bias = np.concatenate([flights.sims[0].imu.bias_gyro[0], flights.sims[0].imu.bias_acc[0]])
        offset = flights.source.odometry._imu_offset[0].double().numpy()
        assert bool(flights.source.odometry._calibrated[0])
        # read over the whole still start-up period (SimConfig.rest_s = 5 s, 1001 samples), not frame 0's window
        np.testing.assert_allclose(offset, imu_rest_offset(flights.sims[0].rest_imu), atol=1e-6)
        # up to the period's white noise, 4 sigma (sigma = 3.5e-3 rad/s and 0.024 m/s^2 per sample / sqrt(1001))
        # and its bias random walk
        np.testing.assert_allclose(offset[:3], bias[:3], atol=1e-3)  # rad/s; the bias is ~0.017 rad/s
        np.testing.assert_allclose(offset[3:], bias[3:], atol=7e-3)  # m/s^2; the bias is ~0.2 m/s^2
        assert np.abs(bias[3:5]).max() > 0.03  # a bias the tolerance could not hide
    env.close()


def test_the_rest_check_uses_the_simulated_bmi088s_figures():
    from envs.imu import ImuConfig

    c = ImuConfig()
    assert (IMU_RATE_HZ, GYRO_NOISE_DENSITY, ACC_NOISE_DENSITY) == (c.rate_hz, c.gyro_noise_density, c.acc_noise_density)
    assert GYRO_TURN_ON_BIAS_STD == pytest.approx(c.gyro_turn_on_bias_std, rel=1e-12)
    assert ACC_TURN_ON_BIAS_STD == pytest.approx(c.acc_turn_on_bias_std, rel=1e-12)


def test_windows_at_rest_pass_the_rest_check_and_windows_in_motion_do_not():
    rng = np.random.default_rng(0)
    n = 500  # windows of 8 samples: turn-on offsets and white noise of the BMI088, at rest
    at_rest = (IMU_AT_REST + rng.normal(0.0, 1.0, (n, 1, 6)) * IMU_TURN_ON_BIAS_STD
               + rng.normal(0.0, 1.0, (n, 8, 6)) * IMU_WHITE_STD)
    assert rest_sigmas(at_rest).shape == (n, 6) and rest_sigmas(at_rest).max() < REST_SIGMAS
    quiet = IMU_AT_REST + np.zeros((8, 6))
    turning = quiet + [0.0, 0.0, 0.15, 0.0, 0.0, 0.0]  # a steady yaw rate of 0.15 rad/s (8.6 deg/s)
    speeding_up = quiet + np.outer(np.linspace(0.0, 0.3, 8), [0, 0, 0, 1.0, 0, 0])  # thrust tilting forward
    climbing = quiet + [0.0, 0.0, 0.0, 0.0, 0.0, 1.5]  # 1.5 m/s^2 upwards
    for window in (turning, speeding_up, climbing):
        assert rest_sigmas(window).max() > REST_SIGMAS


def _hover_env_frames():
    """Frame 0 (at rest) and a frame in flight of one simulated episode, with the start-up samples' offsets."""
    from envs.tio_env import HoverEnv

    env = HoverEnv(state_source="ground_truth")
    env.reset(seed=0)
    flights = env.unwrapped.flights
    first, sim = flights.frames[0], flights.sims[0]
    offset = imu_rest_offset(sim.rest_imu)
    for _ in range(3):  # full speed forward and up: accelerating, pitching
        env.step(np.array([1.0, 0.0, 1.0, 0.0], dtype=np.float32))
    flying = flights.frames[0]
    env.close()
    return first, flying, offset


def test_a_reset_in_flight_without_imu_offset_raises_and_one_at_rest_does_not():
    first, flying, offset = _hover_env_frames()
    torch.manual_seed(0)
    model = TIOFormer(TINY_AT_REST).eval()

    def start(frame, **kw):
        odo = StreamingOdometry(model, 1, **kw)
        odo.reset(frame.truth.pos[None], frame.truth.quat[None])
        return odo

    def step(odo, frame, **kw):
        return odo.step(frame.range_mm[None], frame.status[None], frame.imu[None], **kw)

    step(start(first), first)  # at rest: calibrates on the window
    with pytest.raises(ValueError, match=r"without imu_offset.*not at rest.*imu_offset=.*imu_rest_offset"):
        step(start(flying), flying)
    odo = start(flying)
    with pytest.raises(ValueError, match="imu_offset"):
        step(odo, flying)
    odo.reset(flying.truth.pos[None], flying.truth.quat[None], imu_offset=offset[None])
    step(odo, flying)  # the start-up samples' offsets given: no window needs to be at rest
    # an env not stepped is not calibrated on its window, so nothing is checked for it
    step(start(flying), flying, active=np.zeros(1, dtype=bool))
    # offsets unused (no IMU calibration, the model's rotation): nothing to check; the gyro's rotation uses them
    raw = TIOFormer(TINY).eval()
    step(StreamingOdometry(raw, 1), flying)
    gyro = StreamingOdometry(raw, 1, rotation="gyro")
    gyro.reset(flying.truth.pos[None], flying.truth.quat[None])
    with pytest.raises(ValueError, match="imu_offset"):
        step(gyro, flying)
