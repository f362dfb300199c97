"""The compiled flight core against its oracle, the pybullet-integrated path (Simulation(dynamics="pybullet")).

Tolerances are the issue's: positions within 0.1 mm and IMU samples within 1e-4 m/s^2 and 1e-5 rad/s over 1 s of
one motor command sequence from rest; 1 mm over a 10 s closed-loop flight on ground truth; a crash at the same frame.
Both paths integrate the same equations (envs.flight_core's docstring), so they agree to float64 rounding: the
tolerances are far looser than what the tests see (1e-12 and below), and would catch any change of model.
"""

import functools

import numpy as np
import pytest

import envs.flights
from envs.controller import CascadedController, ControllerConfig, Setpoint
from envs.realism import sim_config
from envs.simulation import Simulation

START = np.array([0.3, -0.2, 1.2])


def _hover_on_truth(cfg, target, vel=np.zeros(3), yaw_rate=0.0):
    ctrl = CascadedController(cfg.quad, ControllerConfig())

    def control(t, gyro, acc, truth):
        sp = Setpoint(pos=target + vel * max(t, 0.0), vel=vel, yaw=0.3 + yaw_rate * max(t, 0.0), yaw_rate=yaw_rate)
        return ctrl.compute(truth.pos, truth.vel, truth.quat, gyro, sp, 1.0 / 200.0)

    return control


def _recorded_commands(cfg, seed):
    """The rpm commands (n, 4) a truth-fed cascade gives over 5 s of rest and 1 s of flight (a climbing, turning
    translation), recorded on the oracle: the open-loop sequence both paths then fly."""
    commands = []
    inner = _hover_on_truth(cfg, START, vel=np.array([0.4, -0.3, 0.2]), yaw_rate=0.8)

    def control(t, gyro, acc, truth):
        commands.append(inner(t, gyro, acc, truth))
        return commands[-1]

    with Simulation("empty_room", 0, cfg, dynamics="pybullet") as sim:
        sim.reset(START, 0.3, control, seed=seed)
        for _ in range(15):
            sim.step_frame(control)
    return np.array(commands)


def _replay(commands):
    it = iter(commands)
    return lambda t, gyro, acc, truth: next(it)


@pytest.mark.parametrize("realism", ["datasheet", "flight"])
def test_one_command_sequence_from_rest_flies_the_same_on_the_core_and_on_pybullet(realism):
    # "flight" turns on every realism term: vibration through the firmware filters, sensitivity and temperature
    # errors, the lever arm, per-flight drag and thrust spread, moving air, staggered and jittered ToF views.
    cfg = sim_config(realism)
    commands = _recorded_commands(cfg, seed=11)
    runs = {}
    for dynamics in ("pybullet", "core"):
        with Simulation("empty_room", 0, cfg, dynamics=dynamics) as sim:
            control = _replay(commands)
            frames = [sim.reset(START, 0.3, control, seed=11, record=True)]
            frames += [sim.step_frame(control) for _ in range(15)]
            runs[dynamics] = (sim.log.arrays(), frames, sim.rng.bit_generator.state, sim.rest_imu)
    (oracle, oracle_frames, oracle_rng, oracle_rest), (core, core_frames, core_rng, core_rest) = runs.values()
    assert oracle["t"][0] == pytest.approx(-5.0) and oracle["t"][-1] == pytest.approx(1.0)
    flown = oracle["pos"][-1] - oracle["pos"][0]
    assert np.linalg.norm(flown) > 0.1  # it flew somewhere: a test of motion, not of a still drone
    np.testing.assert_array_equal(core["t"], oracle["t"])
    np.testing.assert_allclose(core["pos"], oracle["pos"], rtol=0, atol=1e-4)  # m
    np.testing.assert_allclose(core["acc"], oracle["acc"], rtol=0, atol=1e-4)  # m/s^2
    np.testing.assert_allclose(core["gyro"], oracle["gyro"], rtol=0, atol=1e-5)  # rad/s
    np.testing.assert_allclose(core["quat"], oracle["quat"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(core["vel"], oracle["vel"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(core_rest, oracle_rest, rtol=0, atol=1e-9)
    for a, b in zip(oracle_frames, core_frames):
        np.testing.assert_allclose(b.truth.pos, a.truth.pos, rtol=0, atol=1e-4)
        np.testing.assert_allclose(b.imu, a.imu, rtol=0, atol=1e-4)
        np.testing.assert_array_equal(b.status, a.status)
        assert np.abs(b.range_mm.astype(int) - a.range_mm.astype(int)).max() <= 1  # mm: the quantisation step
        assert (a.view_t is None) == (b.view_t is None)
        assert not a.crashed and not b.crashed
    # The same draws in the same order from the flight's generator: the stream ends in the same state.
    assert core_rng == oracle_rng


def _closed_loop_episode(monkeypatch, dynamics, realism, steps, source="ground_truth", mode="velocity",
                         shaping=False, compiled_loop=True):
    from envs.flights import FlightConfig
    from envs.onboard import ActionConfig, OnboardLoop
    from envs.tio_env import WaypointsEnv

    monkeypatch.setattr(envs.flights, "Simulation", functools.partial(Simulation, dynamics=dynamics))
    if not compiled_loop:
        monkeypatch.setattr(OnboardLoop, "compiled", lambda self: None)
    env = WaypointsEnv(state_source=source, scene="office", realism=realism, action_mode=mode,
                       flight_config=FlightConfig(action=ActionConfig(reference_shaping=shaping)))
    try:
        obs, info = env.reset(seed=9)  # an episode that neither crashes nor ends in the 10 s flown
        rng = np.random.default_rng(0)
        out = [(info["gt_pos"], False, False)]
        for k in range(steps):
            # A smooth, varied velocity command: the waypoint direction from the observation plus a wander.
            rel = obs[10:13]
            action = np.clip(np.concatenate([rel / max(np.linalg.norm(rel), 1.0), [0.3 * np.sin(0.2 * k)]])
                             + 0.1 * rng.standard_normal(4), -1.0, 1.0).astype(np.float32)
            obs, reward, term, trunc, info = env.step(action)
            out.append((info["gt_pos"], term, info["crashed"]))
            if term or trunc:
                break
        return out
    finally:
        env.close()
        monkeypatch.undo()


def test_a_closed_loop_flight_on_ground_truth_stays_within_a_millimetre_for_ten_seconds(monkeypatch):
    # The oracle flies the onboard loop in Python at every IMU sample; the core flies it compiled, the frame in
    # one call (envs.flight_core._onboard_step).
    oracle = _closed_loop_episode(monkeypatch, "pybullet", "flight", 150)
    core = _closed_loop_episode(monkeypatch, "core", "flight", 150)
    # the same outcome: as many frames, the same termination and crash flags
    assert [(t, c) for _, t, c in core] == [(t, c) for _, t, c in oracle]
    assert len(oracle) == 151  # 10 s flown
    err = np.abs(np.array([p for p, _, _ in core]) - np.array([p for p, _, _ in oracle])).max()
    assert err < 1e-3  # m


@pytest.mark.parametrize("source, mode, shaping", [
    ("ground_truth", "velocity", True),  # the reference shaper
    ("ground_truth", "position", False),  # position setpoints
    ("imu_only", "velocity", False),  # the IMU-propagated velocity filter with its drag term
])
def test_the_compiled_onboard_loop_flies_as_the_python_one(monkeypatch, source, mode, shaping):
    python = _closed_loop_episode(monkeypatch, "core", "flight", 150, source, mode, shaping, compiled_loop=False)
    compiled = _closed_loop_episode(monkeypatch, "core", "flight", 150, source, mode, shaping)
    assert [(t, c) for _, t, c in compiled] == [(t, c) for _, t, c in python]
    assert len(python) > 20
    err = np.abs(np.array([p for p, _, _ in compiled]) - np.array([p for p, _, _ in python])).max()
    assert err < 1e-3  # m


@pytest.mark.parametrize("speed", [0.5, 1.0, 2.0])
def test_a_drone_flown_into_a_wall_crashes_at_the_same_frame(speed):
    cfg = sim_config("datasheet").without_noise()
    start = np.array([2.2, 0.0, 1.0])  # the empty room's wall at x = 3 m
    crash = {}
    for dynamics in ("pybullet", "core"):
        with Simulation("empty_room", 0, cfg, dynamics=dynamics) as sim:
            control = _hover_on_truth(cfg, start, vel=np.array([speed, 0.0, 0.0]))
            sim.reset(start, 0.3, control)
            for k in range(60):
                if sim.step_frame(control).crashed:
                    break
            crash[dynamics] = (k, sim.crash_body)
            assert sim.crashed and sim.crash_body in sim.scene.body_ids
    assert crash["core"] == crash["pybullet"]


def test_the_core_is_reproducible_and_keeps_the_world_body_in_step():
    cfg = sim_config("flight")
    logs = []
    for _ in range(2):
        with Simulation("office", 0, cfg, dynamics="core") as sim:
            control = _hover_on_truth(cfg, np.array([0.5, 0.5, 1.2]))  # a free point of the office
            sim.reset(np.array([0.5, 0.5, 1.2]), 0.3, control, seed=4, record=True)
            for _ in range(10):
                frame = sim.step_frame(control)
            logs.append(sim.log.arrays())
            # pybullet's body follows the core at every frame, velocities included
            s = sim.quad.state()
            np.testing.assert_allclose(s.pos, frame.truth.pos, atol=1e-12)
            np.testing.assert_allclose(s.vel, frame.truth.vel, atol=1e-12)
            np.testing.assert_allclose(s.omega_body, frame.truth.omega_body, atol=1e-12)
            np.testing.assert_allclose(sim.state().pos, frame.truth.pos, atol=0)
    for key in logs[0]:
        np.testing.assert_array_equal(logs[0][key], logs[1][key])


def test_unknown_dynamics_and_bad_core_inputs_are_rejected():
    from envs.controller import SetpointTracker
    from envs.flight_core import FlightCore

    with pytest.raises(ValueError, match="dynamics"):
        Simulation("empty_room", 0, dynamics="mujoco")
    cfg = sim_config("datasheet")
    core = FlightCore(cfg.quad, cfg.imu, cfg.air, cfg.physics_hz)
    with pytest.raises(ValueError, match="cmd"):  # the command is updated in place: a float64 (B, 4) array
        core.fly(np.zeros((1, 4), dtype=np.float32), np.zeros(1, dtype=np.int64), 3, np.zeros(1, dtype=bool),
                 np.zeros((1, 1, 15)))
    with pytest.raises(ValueError, match="num_envs"):
        FlightCore(cfg.quad, cfg.imu, cfg.air, cfg.physics_hz, num_envs=0)
    with pytest.raises(ValueError, match="setpoints"):
        SetpointTracker(cfg.quad, np.zeros((5, 10)), 200.0)


def test_a_recorded_flight_is_the_oracles_on_the_compiled_setpoint_tracker():
    # The collector's motion-capture controller (envs.controller.SetpointTracker, compiled into the core) against
    # the Python one on the oracle: a 20 s random flight in the office on every realism term. It turns through
    # several half turns, where pybullet's reported quaternion changes sign (flight_core._reported_quat).
    from policies.trajectories import make_trajectory
    from tio_gym.collect import FlightJob, record_flight

    cfg = sim_config("flight")
    job = FlightJob("office", "random", 0, 20.0)
    runs = {}
    for dynamics in ("pybullet", "core"):
        with Simulation("office", 0, cfg, dynamics=dynamics) as sim:
            traj = make_trajectory("random", sim.scene, np.random.default_rng(0), duration_s=20.0)
            rec = record_flight(sim, traj, job, cfg, 0, 20.0)
            assert rec is not None
            runs[dynamics] = (sim.log.arrays(), rec)
    (oracle, oracle_rec), (core, core_rec) = runs["pybullet"], runs["core"]
    assert (oracle["quat"][:, 3] < 0).any() and (oracle["quat"][:, 3] > 0).any()
    np.testing.assert_allclose(core["pos"], oracle["pos"], rtol=0, atol=1e-3)  # m, closed loop
    np.testing.assert_allclose(core["quat"], oracle["quat"], rtol=0, atol=1e-9)  # the reported sign too
    np.testing.assert_allclose(core["acc"], oracle["acc"], rtol=0, atol=1e-4)
    np.testing.assert_allclose(core["gyro"], oracle["gyro"], rtol=0, atol=1e-5)
    # the recorded sequence: frames, ToF and windows as the oracle's
    np.testing.assert_array_equal(core_rec.frame_t, oracle_rec.frame_t)
    np.testing.assert_allclose(core_rec.frame_quat, oracle_rec.frame_quat, rtol=0, atol=1e-9)
    np.testing.assert_allclose(core_rec.frame_imu, oracle_rec.frame_imu, rtol=0, atol=1e-4)
    np.testing.assert_array_equal(core_rec.status, oracle_rec.status)
    assert np.abs(core_rec.range_mm.astype(int) - oracle_rec.range_mm.astype(int)).max() <= 1  # mm


def test_a_batch_of_envs_flies_as_its_envs_one_by_one():
    from envs.flight_core import FlightCore
    from envs.imu import Imu

    cfg = sim_config("flight")
    n, steps = 3, 120
    rng = np.random.default_rng(7)
    starts = rng.uniform(-1.0, 1.0, (n, 3)) + np.array([0.0, 0.0, 1.5])
    quats = rng.standard_normal((n, 4))
    cmds = cfg.quad.hover_rpm * (1.0 + 0.01 * rng.standard_normal((n, 4)))
    noise = rng.standard_normal((n, steps // 3 + 1, 15))
    step0 = np.array([0, 1, 2])  # each env at its own phase of the IMU clock

    def core_of(ids):
        core = FlightCore(cfg.quad, cfg.imu, cfg.air, cfg.physics_hz, num_envs=len(ids))
        for row, i in enumerate(ids):
            imu = Imu(cfg.imu)
            imu.reset(np.random.default_rng(100 + i))
            core.reset(row, starts[i], quats[i], cfg.quad.hover_rpm, cfg.quad.allocation_matrix, 1e-7, 1.1e-7,
                       np.array([0.05 * i, 0.0, 0.0]), imu)
        return core

    batch = core_of(range(n))
    out = batch.fly(cmds.copy(), step0, steps, np.ones(n, dtype=bool), noise)
    for i in range(n):
        one = core_of([i])
        single = one.fly(cmds[i:i + 1].copy(), step0[i:i + 1], steps, np.ones(1, dtype=bool), noise[i:i + 1])
        assert single[3][0] == out[3][i] and out[3][i] == 1 + (step0[i] + steps) // 3 - step0[i] // 3
        k = single[3][0]
        np.testing.assert_array_equal(single[0][0, :k], out[0][i, :k])  # IMU samples
        np.testing.assert_array_equal(single[1][0, :k], out[1][i, :k])  # truth at the samples
        np.testing.assert_array_equal(single[2][0], out[2][i])  # poses after every step
        np.testing.assert_array_equal(one.body[0], batch.body[i])
    assert np.ptp(batch.body[:, 2]) > 0.1  # the envs flew apart


@pytest.mark.parametrize("scene", ["empty_room", "office"])
def test_an_env_flown_into_the_scene_crashes_at_the_same_step_on_the_core(monkeypatch, scene):
    # The compiled onboard loop's frames: contacts asked at every sample whose pose may reach a box.
    from envs.tio_env import HoverEnv

    outcome = {}
    for dynamics in ("pybullet", "core"):
        monkeypatch.setattr(envs.flights, "Simulation", functools.partial(Simulation, dynamics=dynamics))
        env = HoverEnv(state_source="ground_truth", scene=scene)
        try:
            env.reset(seed=1)
            for k in range(300):
                *_, term, trunc, info = env.step(np.array([1.0, 0.3, 0.0, 0.0], dtype=np.float32))
                if term or trunc:
                    break
            outcome[dynamics] = (k, bool(info["crashed"]), env.unwrapped.flights.sims[0].crash_body)
        finally:
            env.close()
        monkeypatch.undo()
    assert outcome["pybullet"][1]  # it did crash
    assert outcome["core"] == outcome["pybullet"]


@pytest.mark.parametrize("term", ["detection", "tof_noise", "timing"])
def test_a_tof_imperfection_turned_off_leaves_the_imu_vehicle_and_air_draws_as_they_were(term):
    # The ToF arrays draw from their own stream (envs.simulation.sensor_streams): the calibration report's
    # sensitivity table compares flights that differ in one term and nothing else.
    logs = {}
    for realism in ("flight", f"flight-{term}"):
        cfg = sim_config(realism)
        control = _hover_on_truth(cfg, START, vel=np.array([0.3, 0.1, 0.0]))
        with Simulation("empty_room", 0, cfg) as sim:
            frames = [sim.reset(START, 0.3, control, seed=5, record=True)]
            frames += [sim.step_frame(control) for _ in range(8)]
            logs[realism] = (sim.log.arrays(), frames)
    (on, frames_on), (off, frames_off) = logs.values()
    for key in ("t", "pos", "acc", "gyro", "quat"):
        np.testing.assert_array_equal(on[key], off[key])
    assert any(not np.array_equal(a.range_mm, b.range_mm) for a, b in zip(frames_on, frames_off))  # the term acts
