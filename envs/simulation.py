"""One simulated flight: scene, quadrotor, IMU and ToF deck on the shared clock of docs/design.md section 3.

Physics runs at 600 Hz; the IMU samples (and the onboard controller runs) every 3 physics steps
(200 Hz); a ToF frame is captured every 40 physics steps (15 Hz). The clock starts SimConfig.rest_s
(5 s) before frame 0, the drone held still at its start pose: the flight stack's start-up calibration,
whose IMU samples are kept (`Simulation.rest_imu`, the recorded stream from t = -rest_s); its last 1/15 s
is frame 0's IMU window (docs/design.md section 5; the least, one frame early, is rest_s = 1/15 s).

The dynamics and the IMU run in the compiled flight core (envs.flight_core, `dynamics="core"`); pybullet holds
the world: the scene, the drone's collision body (placed at every IMU sample whose pose may reach the scene, where
its contacts are asked for, and at every frame with its velocities), the ToF reference caster and rendering. `dynamics="pybullet"`, which has
pybullet integrate the body (envs.quadrotor.Quadrotor.apply before each stepSimulation) and envs.imu.Imu sample
it, is the core's test oracle (tests/test_flight_core.py), not a product setting. A controller with a compiled
form (`compiled()`: envs.onboard.OnboardLoop, envs.controller.SetpointTracker) flies each frame inside the core
in one call; any other controller is called at every IMU sample between the core's runs. Contacts end a flight
(`Frame.crashed`, latched): the core applies no contact response, so after a crash the body flies on through the
obstacle, where the oracle's would bounce; every user of a flight stops or resets it at its crash.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import pybullet as p

from envs.air import AirConfig, AirCurrent
from envs.flight_core import FlightCore, inside_any, samples_in
from envs.imu import Imu, ImuConfig
from envs.imu_window import interp_columns
from envs.quadrotor import Quadrotor, QuadrotorParams, QuadState
from envs.rotations import rotate_to_body, yaw_to_quat
from envs.scene import Scene
from envs.scenes import build_scene
from envs.tof import ToFArray, ToFConfig
from estimator.constants import GRAVITY_MPS2

GRAVITY = np.array([0.0, 0.0, -GRAVITY_MPS2])  # m/s^2, world frame (docs/design.md section 3)
IMU_WINDOW = 8  # samples per frame in the estimator's IMU input (docs/design.md section 5)
_WINDOW_INDEX = np.arange(IMU_WINDOW, dtype=np.float64)

# controller(t [s], gyro (3,) rad/s, acc (3,) m/s^2, truth) -> rpm command (4,).
# The truth is passed so that a motion-capture-lab controller can use it; onboard controllers ignore it.
Controller = Callable[[float, np.ndarray, np.ndarray, QuadState], np.ndarray]

# Who integrates the rigid body and samples the IMU (module docstring): the compiled core, or pybullet as its oracle.
DYNAMICS = ("core", "pybullet")
# m, clearance beyond the hull's bounding sphere past which a core sample does not ask pybullet for contacts in a
# scene of boxes alone: five times Bullet's default contact breaking threshold (0.02 m, gContactBreakingThreshold),
# the farthest from a surface that pybullet reports a contact point.
CONTACT_QUERY_MARGIN_M = 0.1


def sensor_streams(seed: int | None) -> tuple[np.random.Generator, np.random.Generator]:
    """The flight's two random streams from one seed: (IMU, vehicle and air; the ToF arrays'). The ToF model's draws
    (per-flight errors, per-frame noise, detection, read-out jitter) never shift the others', so two flights that
    differ in one ToF imperfection draw the same IMU noise, rotor spread and air (the calibration report's
    sensitivity table compares such flights: tio_gym.calibration)."""
    main, tof = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(main), np.random.default_rng(tof)


class SealedTruth:
    """Stands in for the truth passed to an onboard controller (`reset(controller_sees_truth=False)`):
    reading any attribute raises, so a controller that peeks at the truth fails loudly."""

    def __getattr__(self, name: str) -> Any:
        raise RuntimeError(f"the onboard controller read truth.{name}; it may use only the IMU and its "
                           "state source (Simulation.reset(controller_sees_truth=False))")


@dataclass(frozen=True)
class SimConfig:
    """Simulator clocks and the vehicle and sensor models it runs."""

    physics_hz: int = 600  # Hz, least common multiple of the IMU and ToF rates (docs/design.md section 3)
    tof_hz: int = 15  # Hz, VL53L5CX / TOFSense-M 8x8 mode
    quad: QuadrotorParams = field(default_factory=QuadrotorParams)
    imu: ImuConfig = field(default_factory=ImuConfig)
    tof: ToFConfig = field(default_factory=ToFConfig)
    air: AirConfig = field(default_factory=AirConfig)
    # s the drone is held still at its start pose before frame 0 while the IMU already samples: the flight
    # stack's start-up calibration (the Crazyflie firmware waits for 512 still gyro samples at 1 kHz,
    # sensors_bmi088_bmp3xx.c SENSORS_NBR_OF_BIAS_SAMPLES, before it arms). 5 s because the offset read at rest
    # carries the accelerometer's white noise over the period, 1.72e-3 / sqrt(rest_s) m/s^2 per axis
    # (envs/imu.py), which the rotor drag turns into a constant velocity error of that over 0.165 1/s
    # (0.010 m/s after 1 s, 0.0047 m/s after 5 s): the shipped TIO-Former's paper-split ATE is 0.167 m on
    # 1 s collections, 0.129 m on 5 s and 0.126 m on 10 s (same weights). At least one frame (frame 0's IMU
    # window).
    rest_s: float = 5.0
    # Name of the envs.realism preset (with its error scale and the terms turned off) this configuration was
    # made from: a label for datasets and reports; the fields above are the model.
    realism: str = "datasheet"

    def __post_init__(self) -> None:
        if not isinstance(self.realism, str) or not self.realism:
            raise ValueError(f"SimConfig.realism={self.realism!r}: expected a preset name")
        if not (isinstance(self.rest_s, (int, float)) and math.isfinite(self.rest_s)
                and 1.0 / self.tof_hz - 1e-9 <= self.rest_s <= 10.0):
            raise ValueError(f"SimConfig.rest_s={self.rest_s!r}: expected seconds in [1/tof_hz, 10]")
        if self.physics_hz % self.tof_hz or self.physics_hz % self.imu.rate_hz:
            raise ValueError(f"physics_hz={self.physics_hz} must be a multiple of tof_hz={self.tof_hz} "
                             f"and imu rate_hz={self.imu.rate_hz}")

    @property
    def steps_per_frame(self) -> int:
        return self.physics_hz // self.tof_hz

    @property
    def steps_per_imu(self) -> int:
        return int(round(self.physics_hz / self.imu.rate_hz))

    def without_noise(self) -> "SimConfig":
        """The same configuration with every sensor noise source off (ToF noise, IMU noise and biases)."""
        return dataclasses.replace(self, imu=dataclasses.replace(self.imu, noise=False),
                                   tof=dataclasses.replace(self.tof, noise=False),
                                   air=dataclasses.replace(self.air, speed_std_mps=0.0))

    def to_dict(self) -> dict[str, Any]:
        """Every simulator, sensor and IMU parameter as JSON-able values (the `config` attribute)."""
        return dataclasses.asdict(self)


@dataclass
class Frame:
    """One ToF frame with its IMU window and the truth at its capture time."""

    index: int
    t: float  # s
    range_mm: np.ndarray  # (6,8,8) uint16
    status: np.ndarray  # (6,8,8) uint8
    imu: np.ndarray  # (8,6) float32, columns gx gy gz ax ay az
    truth: QuadState
    view_t: np.ndarray | None  # (6,) s, capture time of each view when staggered
    crashed: bool


@dataclass
class StreamLog:
    """The raw 200 Hz IMU stream and the truth at the IMU times, appended as the flight runs."""

    t: list[float] = field(default_factory=list)
    gyro: list[np.ndarray] = field(default_factory=list)
    acc: list[np.ndarray] = field(default_factory=list)
    pos: list[np.ndarray] = field(default_factory=list)
    quat: list[np.ndarray] = field(default_factory=list)
    vel: list[np.ndarray] = field(default_factory=list)
    omega: list[np.ndarray] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        # Not dataclasses.asdict: it deep-copies every sample (4 ms per simulated second, measured).
        return {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}


class Simulation:
    """A pybullet world holding one scene and one quadrotor with its IMU and six-view ToF deck.

    Each instance owns its own DIRECT physics client, so several simulations share a process. `dynamics` picks
    who integrates the body and samples the IMU (module docstring): "core" (the product), or "pybullet", the
    core's test oracle.
    """

    def __init__(self, scene: str = "empty_room", seed: int = 0, config: SimConfig | None = None,
                 scene_params: dict[str, Any] | None = None, dynamics: str = "core") -> None:
        if dynamics not in DYNAMICS:
            raise ValueError(f"dynamics={dynamics!r}: expected one of {', '.join(DYNAMICS)}")
        self.dynamics = dynamics
        self.config = config or SimConfig()
        self.client = p.connect(p.DIRECT)
        try:
            p.setGravity(*GRAVITY, physicsClientId=self.client)
            p.setTimeStep(1.0 / self.config.physics_hz, physicsClientId=self.client)
            self.scene: Scene = build_scene(scene, self.client, seed, **(scene_params or {}))
            self.quad = Quadrotor(self.client, self.config.quad)
        except Exception:
            p.disconnect(physicsClientId=self.client)
            raise
        self.imu = Imu(self.config.imu, num_envs=1)
        self.tof = ToFArray(self.config.tof)
        # Each view's capture time relative to the last (up) view's [s], (6,): _draw_view_steps's constant.
        self._view_offsets_s = self.tof.view_time_offsets_s - self.tof.view_time_offsets_s[-1]
        self.air = AirCurrent(self.config.air, self.config.imu.dt_s)
        cfg = self.config
        self.core = FlightCore(cfg.quad, cfg.imu, cfg.air, cfg.physics_hz) if dynamics == "core" else None
        # The boxes grown by the hull's reach: a core sample whose centre of mass lies outside all of them touches
        # nothing, in a scene whose boxes are its whole geometry (Scene.boxes_only); None: ask at every sample.
        self._near_lo = self._near_hi = None
        if self.scene.boxes_only and self.scene.boxes:
            reach = float(np.linalg.norm(cfg.quad.collision_half_extents_m)) + CONTACT_QUERY_MARGIN_M
            self._near_lo = np.array([b.lo for b in self.scene.boxes]) - reach
            self._near_hi = np.array([b.hi for b in self.scene.boxes]) + reach
        self.rng, self.tof_rng = sensor_streams(seed)
        self._state: QuadState | None = None
        self.log = StreamLog()
        self._step = 0
        self._frame = 0
        self._rpm_cmd = [0.0] * 4
        self._imu_buf_t: list[float] = []
        self._imu_buf: list[np.ndarray] = []
        self._rest_imu: list[np.ndarray] = []
        self.crashed = False
        self.crash_body: int | None = None
        self._controller_truth: SealedTruth | None = None

    @property
    def rest_imu(self) -> np.ndarray:
        """The IMU samples (n, 6) (gx, gy, gz [rad/s], ax, ay, az [m/s^2]) of the last reset's still start-up
        period, t in [-rest_s, 0]: what the flight stack calibrates on before it flies."""
        return np.array(self._rest_imu, dtype=np.float64).reshape(-1, 6)

    # -- clock -----------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Simulation time [s]; frame k is captured at k / tof_hz."""
        return self._step / self.config.physics_hz

    def close(self) -> None:
        if self.client >= 0:
            p.disconnect(physicsClientId=self.client)
            self.client = -1

    def __enter__(self) -> "Simulation":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- flight ----------------------------------------------------------------------------------
    def reset(self, pos: np.ndarray, yaw: float, controller: Controller, seed: int | None = None,
              record: bool = False, controller_sees_truth: bool = True) -> Frame:
        """Place the drone at rest at `pos` [m] with `yaw` [rad], fly `config.rest_s` under `controller`
        (the start-up calibration; the last 1/15 s fills the first IMU window) and return frame 0 (captured
        at t = 0). The IMU samples of that still period are kept in `rest_imu`. With
        `controller_sees_truth=False` the controller gets a SealedTruth instead of the true state."""
        if seed is not None:
            self.rng, self.tof_rng = sensor_streams(seed)
        pos = np.asarray(pos, dtype=np.float64)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ValueError(f"reset position must be 3 finite numbers, got {pos!r}")
        if not self.scene.is_free(pos[None], max(self.config.quad.collision_half_extents_m))[0]:
            raise ValueError(f"reset position {pos.tolist()} is not in free space of scene {self.scene.name!r}")
        start_quat = yaw_to_quat(np.float64(yaw))
        self.quad.reset(pos, start_quat, motor_rpm=self.config.quad.hover_rpm)
        # Held still until frame 0, whatever the motors do: an open-loop hover drifts with the rotors' thrust
        # spread and the air, and a flight stack calibrates on a still drone.
        self._hold = (pos.tolist(), start_quat.tolist())
        self.imu.reset(self.rng)
        self.tof.reset(self.tof_rng)
        self.quad.vary(self.rng)
        self.quad.air_velocity = (0.0, 0.0, 0.0) if self.config.air.still else self.air.reset(self.rng)
        if self.core is not None:
            alloc, k_xy, k_z = self.quad.flight_coefficients()
            self.core.reset(0, pos, start_quat, self.config.quad.hover_rpm, alloc, k_xy, k_z, self.quad.air_velocity,
                            self.imu)
        self.log = StreamLog()
        self._record = record
        self._controller_truth = None if controller_sees_truth else SealedTruth()
        self._imu_buf_t, self._imu_buf = [], []
        self.crashed, self.crash_body = False, None
        self._rpm_cmd = [self.config.quad.hover_rpm] * 4
        # Start on the IMU grid at or before -rest_s (step -3000 for 5 s at 600/200 Hz; with rest_s = 1/15 s,
        # step -42, at or before tau_{-1}).
        n_imu = self.config.steps_per_imu
        self._step = (-int(round(self.config.rest_s * self.config.physics_hz)) // n_imu) * n_imu
        self._rest_imu = []
        self._frame = -1
        self._prev_vel = (0.0, 0.0, 0.0)
        self._state: QuadState | None = None
        if self.core is None:
            self._sample_imu(controller)
            return self._advance(-self._step, controller)
        self._fly_core(0, controller, sample_first=True)
        return self._advance_core(-self._step, controller)

    def step_frame(self, controller: Controller) -> Frame:
        """Advance 1/15 s (40 physics steps) and return the next ToF frame."""
        if self.core is None:
            return self._advance(self.config.steps_per_frame, controller)
        return self._advance_core(self.config.steps_per_frame, controller)

    @property
    def air_velocity(self) -> np.ndarray:
        """(3,) world velocity of the air the rotors move through now [m/s]; settable (the air process goes on
        from the value set)."""
        if self.core is None:
            return np.array(self.quad.air_velocity)
        return self.core.aux[0, 6:9].copy()

    @air_velocity.setter
    def air_velocity(self, value: Any) -> None:
        v = np.asarray(value, dtype=np.float64).reshape(3)
        self.air.velocity = v.copy()
        self.quad.air_velocity = tuple(v.tolist())
        if self.core is not None:
            s = self._state if self._state is not None else self.core.state(0)
            airspeed = rotate_to_body(s.quat.tolist(), (s.vel - v).tolist())
            self.core.set_air(0, v, np.array(airspeed))

    def state(self) -> QuadState:
        """The true state now (position, attitude, world velocity, body rate)."""
        if self.core is None:
            return self.quad.state()
        return self.core.state(0)

    # -- the compiled core's path ----------------------------------------------------------------
    def _fly_core(self, n_steps: int, controller: Controller, sample_first: bool = False,
                  poses: np.ndarray | None = None) -> None:
        """Fly n_steps physics steps in the core, running the controller at each IMU sample; the poses after each
        step go to poses (n_steps, 7) when given."""
        n_imu = self.config.steps_per_imu
        core = self.core
        # Every draw of the run at once: nothing else draws from the flight's generator between its samples.
        total = samples_in(self._step, n_steps, n_imu) + int(sample_first)
        noise = core.draw_noise(self.rng, total)
        cmd = np.empty((1, 4))
        done, used = 0, 0
        first = np.array([sample_first])
        while True:
            to_sample = n_imu - self._step % n_imu
            k = min(to_sample, n_steps - done)
            s = samples_in(self._step, k, n_imu) + int(first[0])
            cmd[0] = self._rpm_cmd
            imu, truth, pose, count = core.fly(cmd, np.array([self._step]), k, first,
                                               noise[None, used:used + s])
            if poses is not None:
                poses[done:done + k] = pose[0]
            self._step += k
            done += k
            used += s
            first[0] = False
            if count[0]:
                self._core_sample(imu[0, count[0] - 1], truth[0, count[0] - 1], controller)
            if done >= n_steps:
                break

    def _core_sample(self, sample: np.ndarray, truth: np.ndarray, controller: Controller) -> None:
        """What follows an IMU sample of the core: the stream, the log, the contacts, the controller's command."""
        state = self._take_sample(self.time, sample, truth)
        ctrl_truth = state if self._controller_truth is None else self._controller_truth
        self._rpm_cmd = np.asarray(controller(self.time, sample[:3], sample[3:], ctrl_truth), dtype=np.float64).tolist()

    def _fly_compiled(self, n_steps: int, controller: Any, compiled: Any, poses: np.ndarray | None) -> None:
        """Fly n_steps physics steps in one core call with the controller compiled in (its `compiled()`, an
        envs.flight_core.CompiledController); the samples' stream, log and contacts follow, sample by sample."""
        n_imu, hz = self.config.steps_per_imu, self.config.physics_hz
        core = self.core
        noise = core.draw_noise(self.rng, samples_in(self._step, n_steps, n_imu))
        cmd = np.array([self._rpm_cmd], dtype=np.float64)
        imu, truth, pose, count = core.fly(cmd, np.array([self._step]), n_steps, np.zeros(1, dtype=bool),
                                           noise[None], controller=compiled)
        controller.load_compiled(compiled, imu[0, :count[0]])
        if poses is not None:
            poses[:] = pose[0]
        first = (self._step // n_imu + 1) * n_imu  # the run's first sample step
        self._step += n_steps
        n = int(count[0])
        near = np.ones(n, dtype=bool) if self._near_lo is None else inside_any(truth[0, :n, :3], self._near_lo,
                                                                                self._near_hi)
        self._take_samples([(first + j * n_imu) / hz for j in range(n)], imu[0, :n], truth[0, :n], near)
        self._rpm_cmd = cmd[0].tolist()

    def _record_sample(self, t: float, sample: np.ndarray, state: QuadState) -> None:
        """One IMU sample (gx, gy, gz, ax, ay, az) at time t [s] with the truth: into the window buffer (the last
        32), the at-rest stream during the still start-up period (t <= 0) and, when recording, the log."""
        self._buffer_samples([t], [sample])
        if self._record:
            self._log_sample(t, sample, state)

    def _buffer_samples(self, times: list[float], rows: list[np.ndarray]) -> None:
        """IMU samples at times [s] into the window buffer (the last 32) and, during the still start-up period
        (t <= 0), the at-rest stream."""
        self._imu_buf_t.extend(times)
        self._imu_buf.extend(rows)
        if self._frame < 0:
            self._rest_imu.extend(rows)
        if len(self._imu_buf_t) > 32:
            del self._imu_buf_t[:-32], self._imu_buf[:-32]

    def _log_sample(self, t: float, sample: np.ndarray, state: QuadState) -> None:
        """One IMU sample and its truth into the recording log."""
        log = self.log
        log.t.append(t), log.gyro.append(sample[:3]), log.acc.append(sample[3:]), log.pos.append(state.pos)
        log.quat.append(state.quat), log.vel.append(state.vel), log.omega.append(state.omega_body)

    def _take_sample(self, t: float, sample: np.ndarray, truth: np.ndarray, near: bool = True) -> QuadState:
        """One core IMU sample at time t [s]: into the stream and the log, and the body's contacts at its pose
        (asked of pybullet where `near`: the hull may reach the scene)."""
        state = QuadState(truth[0:3], truth[3:7], truth[7:10], truth[10:13])
        self._state = state
        self._record_sample(t, sample, state)
        # Held still before frame 0, the body sits at one pose: its contacts are asked for once, at the reset.
        if near and not self.crashed and (t > 0.0 or len(self._imu_buf_t) == 1):
            self._contact(state.pos.tolist(), state.quat.tolist())
        return state

    def _take_samples(self, times: list[float], samples: np.ndarray, truths: np.ndarray, near: np.ndarray) -> None:
        """_take_sample of each of a run's core IMU samples (n, 6) at times [s] with their truths (n, 13), in
        order: the stream extended at once, the contacts asked of pybullet at the near samples until a crash."""
        if not times:
            return
        rows = list(samples)
        started = bool(self._imu_buf_t)
        self._buffer_samples(times, rows)
        if self._record:
            for t, sample, truth in zip(times, rows, truths):
                self._log_sample(t, sample, QuadState(truth[0:3], truth[3:7], truth[7:10], truth[10:13]))
        # Held still before frame 0, the body sits at one pose: its contacts are asked for once, at the reset.
        for j in np.flatnonzero(near).tolist():
            if self.crashed:
                break
            if times[j] > 0.0 or (j == 0 and not started):
                self._contact(truths[j, 0:3].tolist(), truths[j, 3:7].tolist())
        last = truths[-1]
        self._state = QuadState(last[0:3], last[3:7], last[7:10], last[10:13])

    def _contact(self, pos: list[float], quat: list[float]) -> None:
        """Place pybullet's body at pos, quat and latch a crash on its contacts."""
        cid = self.client
        p.resetBasePositionAndOrientation(self.quad.body_id, pos, quat, physicsClientId=cid)
        p.performCollisionDetection(physicsClientId=cid)
        touched = self.quad.contacts()
        if touched:
            self.crashed, self.crash_body = True, touched[0]

    def _advance_core(self, n_steps: int, controller: Controller) -> Frame:
        """_advance on the core: n_steps physics steps, then the frame (views, ToF capture)."""
        cfg = self.config
        view_steps = self._draw_view_steps()
        poses = np.empty((n_steps, 7)) if view_steps is not None else None
        # A controller with a compiled form (envs.onboard.OnboardLoop, envs.controller.SetpointTracker) flies the
        # frame in one core call.
        compiled = controller.compiled() if hasattr(controller, "compiled") else None
        if compiled is None:
            self._fly_core(n_steps, controller, poses=poses)
        else:
            self._fly_compiled(n_steps, controller, compiled, poses)
        self._frame += 1
        truth = self.core.state(0)
        # pybullet's body follows the core's at every frame, velocities included (renderers, readers of the world).
        p.resetBasePositionAndOrientation(self.quad.body_id, truth.pos.tolist(), truth.quat.tolist(),
                                          physicsClientId=self.client)
        p.resetBaseVelocity(self.quad.body_id, truth.vel.tolist(), self.core.body[0, 10:13].tolist(),
                            physicsClientId=self.client)
        if view_steps is None:
            pos, quat, view_t = truth.pos, truth.quat, None
        else:
            rows = poses[view_steps - cfg.steps_per_frame + n_steps - 1]
            pos, quat = rows[:, :3].copy(), rows[:, 3:].copy()
            view_t = self.time + (view_steps - cfg.steps_per_frame) / cfg.physics_hz
        range_mm, status = self.tof.capture(self.client, self.scene, pos, quat, self.tof_rng,
                                            ignore_body=self.quad.body_id, t_s=self.time)
        return Frame(index=self._frame, t=self.time, range_mm=range_mm, status=status,
                     imu=self._imu_window(), truth=truth, view_t=view_t, crashed=self.crashed)

    # -- the pybullet-integrated path (the core's oracle) -----------------------------------------
    def _advance(self, n_steps: int, controller: Controller) -> Frame:
        cfg = self.config
        n_imu, dt = cfg.steps_per_imu, 1.0 / cfg.physics_hz
        view_steps = self._draw_view_steps()
        # A set of Python ints: numpy membership on the array costs ~3 us at each of the 600 Hz steps.
        early_views = frozenset() if view_steps is None \
            else frozenset(view_steps.tolist()) - {cfg.steps_per_frame}
        view_poses: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for k in range(cfg.steps_per_frame - n_steps + 1, cfg.steps_per_frame + 1):
            # Rotor drag uses the attitude and velocity of the last IMU sample (at most 2 steps old).
            self.quad.apply(self._rpm_cmd, dt, self._state)
            p.stepSimulation(physicsClientId=self.client)
            self._step += 1
            if self._step <= 0:  # the still start-up period: the drone is held at its start pose
                p.resetBasePositionAndOrientation(self.quad.body_id, *self._hold, physicsClientId=self.client)
                p.resetBaseVelocity(self.quad.body_id, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                    physicsClientId=self.client)
            if self._step % n_imu == n_imu - 1:
                # The velocity one physics step before the IMU sample: the accelerometer reads the
                # acceleration of the last physics step.
                self._prev_vel = self.quad.velocity()
            elif self._step % n_imu == 0:
                self._sample_imu(controller)
            if k in early_views:
                s = self.quad.state()
                view_poses[k] = (s.pos, s.quat)
        self._frame += 1
        truth = self.quad.state()
        if view_steps is None:
            pos, quat, view_t = truth.pos, truth.quat, None
        else:
            view_poses[cfg.steps_per_frame] = (truth.pos, truth.quat)
            pos = np.stack([view_poses[k][0] for k in view_steps])
            quat = np.stack([view_poses[k][1] for k in view_steps])
            view_t = self.time + (view_steps - cfg.steps_per_frame) / cfg.physics_hz
        range_mm, status = self.tof.capture(self.client, self.scene, pos, quat, self.tof_rng,
                                            ignore_body=self.quad.body_id, t_s=self.time)
        return Frame(index=self._frame, t=self.time, range_mm=range_mm, status=status,
                     imu=self._imu_window(), truth=truth, view_t=view_t, crashed=self.crashed)

    def _draw_view_steps(self) -> np.ndarray | None:
        """Physics step (1..40) within the frame at which each view is captured, None when every view is
        captured at the frame time.

        The real driver polls the six sensors in turn; the last view (up) lands `latency_s` (plus this
        frame's jitter) before the frame time and the others `stagger_dt_s` apart before it, so a frame
        never needs a future pose."""
        tof = self.config.tof
        if not tof.stagger and tof.latency_s == 0.0 and tof.latency_jitter_s == 0.0:
            return None
        latency = tof.latency_s
        if tof.latency_jitter_s > 0.0:  # a normal draw clipped to +-3 sigma
            latency = max(0.0, latency + tof.latency_jitter_s * min(max(self.tof_rng.standard_normal(), -3.0), 3.0))
        steps = self.config.steps_per_frame + np.round((self._view_offsets_s - latency)
                                                       * self.config.physics_hz).astype(int)
        return np.maximum(steps, 1)

    def _sample_imu(self, controller: Controller) -> None:
        state = self.quad.state()
        self._state = state
        # At rest on reset; afterwards the acceleration of the last physics step.
        # In Python floats: numpy's per-call overhead on 3-vectors exceeds the arithmetic at 200 Hz.
        (vx, vy, vz), (px, py, pz), hz = state.vel.tolist(), self._prev_vel, self.config.physics_hz
        if not self._imu_buf_t:
            vx = vy = vz = px = py = pz = 0.0
        gx, gy, gz = GRAVITY.tolist()
        f_b = np.array(rotate_to_body(state.quat.tolist(),
                                      ((vx - px) * hz - gx, (vy - py) * hz - gy, (vz - pz) * hz - gz)))
        rotors = self.quad.motor_rpm[None] if self.imu.config.vibrates else None
        gyro, acc = self.imu.measure(state.omega_body[None], f_b[None], self.rng, rotor_rpm=rotors)
        if not self.config.air.still:
            self.quad.air_velocity = self.air.step(self.rng)
        gyro, acc = gyro[0], acc[0]
        t = self.time
        self._record_sample(t, np.concatenate([gyro, acc]), state)
        if not self.crashed:
            touched = self.quad.contacts()
            if touched:
                self.crashed, self.crash_body = True, touched[0]
        truth = state if self._controller_truth is None else self._controller_truth
        # A list: the motors read it at every physics step until the next IMU sample.
        self._rpm_cmd = np.asarray(controller(t, gyro, acc, truth), dtype=np.float64).tolist()

    def _imu_window(self) -> np.ndarray:
        """The 8x6 IMU input of the current frame: the 200 Hz stream linearly interpolated at
        linspace(tau_{t-1}, tau_t, 8) (docs/design.md section 5)."""
        t1 = self.time
        t0 = t1 - 1.0 / self.config.tof_hz
        # np.linspace(t0, t1, IMU_WINDOW)'s operations (index * step + t0, the last time t1 itself) without its
        # argument handling, which costs more than the arithmetic on 8 times.
        step = (t1 - t0) / (IMU_WINDOW - 1)
        ts = _WINDOW_INDEX * step + t0 if step != 0.0 else np.linspace(t0, t1, IMU_WINDOW)
        ts[-1] = t1
        window = np.empty((IMU_WINDOW, 6), dtype=np.float32)
        # np.interp of each column, in one compiled loop (envs.imu_window)
        interp_columns(ts, np.asarray(self._imu_buf_t, dtype=np.float64), np.asarray(self._imu_buf, dtype=np.float64),
                       window)
        return window
