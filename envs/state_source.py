"""State sources: what the onboard loop and the policy believe the drone's state is, at 15 Hz.

Each source is batched over B envs and updated once per ToF frame with a FrameBatch:

- ``ground_truth``: the true position, velocity and attitude at the frame time (the ceiling: a
  motion-capture lab);
- ``imu_only``: strapdown dead reckoning of the IMU windows (estimator.strapdown) from the known
  start pose and velocity (the floor);
- ``estimator``: the streaming TIO-Former (estimator.StreamingOdometry) on the degraded ToF frames and
  the IMU windows, one batched model step for all B envs; velocity is the estimated displacement of
  the frame over its period, R_{t-1} delta_p / dt = (p_t - p_{t-1}) / dt, optionally low-passed.

Only ``ground_truth`` reads FrameBatch.truth_*; the others read the sensors alone (and the start pose
given to reset). A frame flagged `fresh` is frame 0 of a new flight: every source returns the reset
state for it (the estimator consumes it as its previous frame, docs/design.md section 7). Envs not `active` in
an update keep their state and estimate unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimator.constants import FRAME_DT_S
from estimator.rotations import matrix_to_quat

STATE_SOURCES = ("estimator", "ground_truth", "imu_only")
# Where the estimator's model step runs: estimator.runtimes.RUNTIMES, named here without importing torch.
ESTIMATOR_RUNTIMES = ("auto", "torch", "onnx", "torchscript", "numba")
# The envs' estimator runtime unless FlightConfig.estimator_runtime names one: the fastest that computes the model
# with PyTorch's numbers up to float32 rounding (estimator.runtimes.fastest_runtime: the compiled numba kernel for
# the configurations it computes, else ONNX Runtime with the `onnx` extra, else eager PyTorch; `tio-gym bench
# --only latency`, tests/test_network_kernel.py).
DEFAULT_ESTIMATOR_RUNTIME = "auto"
# Where the estimator's attitude increment comes from: estimator.streaming.ROTATIONS, likewise. The envs fly on
# the at-rest calibrated gyro's attitude with the model's translation by default (a departure from the paper's
# Eq. 1, which integrates the model's delta_phi too): exploring the office, the model's heading drifts 7.9 deg
# in 27 s (seed 3; the gyro's 0.7 deg in 57 s) and the estimate diverges in 20 % of the episodes, on the gyro's
# attitude in none (the reactive explorer, 20 office episodes, seeds 0-19). "model" gives the paper's integration back.
ESTIMATOR_ROTATIONS = ("model", "gyro")
DEFAULT_ESTIMATOR_ROTATION = "gyro"


@dataclass
class FrameBatch:
    """One ToF frame per env: sensors (degraded ToF, IMU window) and the truth at the frame time."""

    range_mm: np.ndarray  # (B, 6, 8, 8) uint16
    status: np.ndarray  # (B, 6, 8, 8) uint8
    imu: np.ndarray  # (B, 8, 6) float32, gx gy gz [rad/s], ax ay az [m/s^2]
    truth_pos: np.ndarray  # (B, 3) m
    truth_quat: np.ndarray  # (B, 4) xyzw
    truth_vel: np.ndarray  # (B, 3) m/s, world


@dataclass
class StateEstimate:
    """Believed state per env at the frame time: pos (B, 3) m and vel (B, 3) m/s in W, quat (B, 4) xyzw R_WB."""

    pos: np.ndarray
    vel: np.ndarray
    quat: np.ndarray


def _ids(env_ids: np.ndarray | None, n: int) -> np.ndarray:
    return np.arange(n) if env_ids is None else np.asarray(env_ids, dtype=np.int64).reshape(-1)


class StateSource:
    """Common state of the sources: the current estimate per env (`estimate`)."""

    name = ""

    def __init__(self, num_envs: int) -> None:
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"state source num_envs={num_envs!r}: expected an int >= 1")
        self.num_envs = num_envs
        self.estimate = StateEstimate(np.zeros((num_envs, 3)), np.zeros((num_envs, 3)),
                                      np.tile([0.0, 0.0, 0.0, 1.0], (num_envs, 1)))

    def reset(self, pos: np.ndarray, quat: np.ndarray, vel: np.ndarray, env_ids: np.ndarray | None = None,
              rest_imu: np.ndarray | None = None) -> None:
        """Start env_ids (all when None) from the known pose pos (n, 3), quat (n, 4) and velocity vel (n, 3).
        rest_imu (n, samples, 6): the IMU samples of each env's still start-up period (Simulation.rest_imu),
        for the sources that calibrate on them (the estimator); None: frame 0's window stands for them."""
        ids = _ids(env_ids, self.num_envs)
        self.estimate.pos[ids] = np.asarray(pos, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(quat, dtype=np.float64).reshape(-1, 4)
        self.estimate.quat[ids] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        self.estimate.vel[ids] = np.asarray(vel, dtype=np.float64).reshape(-1, 3)

    def update(self, frames: FrameBatch, fresh: np.ndarray, active: np.ndarray | None = None) -> StateEstimate:
        """Advance every active env (all when None) by one frame; fresh (B,) marks frame 0 of a flight."""
        raise NotImplementedError

    def _copy(self) -> StateEstimate:
        e = self.estimate
        return StateEstimate(e.pos.copy(), e.vel.copy(), e.quat.copy())


class GroundTruthSource(StateSource):
    """The truth at the frame time."""

    name = "ground_truth"

    def update(self, frames: FrameBatch, fresh: np.ndarray, active: np.ndarray | None = None) -> StateEstimate:
        e = self.estimate
        if active is None:  # every env: whole-array copies, without the masks
            e.pos, e.vel, e.quat = (np.array(a, dtype=np.float64) for a in
                                    (frames.truth_pos, frames.truth_vel, frames.truth_quat))
            return self._copy()
        m = np.asarray(active, dtype=bool)
        self.estimate.pos[m] = frames.truth_pos[m]
        self.estimate.vel[m] = frames.truth_vel[m]
        self.estimate.quat[m] = frames.truth_quat[m]
        return self._copy()


class ImuOnlySource(StateSource):
    """Strapdown dead reckoning of each frame's IMU window from the previous frame's state."""

    name = "imu_only"

    def update(self, frames: FrameBatch, fresh: np.ndarray, active: np.ndarray | None = None) -> StateEstimate:
        from estimator.strapdown import strapdown

        m = np.ones(self.num_envs, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        m = m & ~np.asarray(fresh, dtype=bool)  # frame 0's window precedes the start pose
        if m.any():
            e = self.estimate
            out = strapdown(frames.imu[m][:, None], e.pos[m], e.quat[m], e.vel[m], frame_dt=FRAME_DT_S)
            e.pos[m] = out["pos"][:, 1]
            e.vel[m] = out["vel"][:, 1]
            e.quat[m] = matrix_to_quat(out["rot"][:, 1])
        return self._copy()


class EstimatorSource(StateSource):
    """TIO-Former streaming odometry, one batched step for all envs.

    model: a TIOFormer (eval mode); None loads the shipped checkpoint (estimator.load_pretrained).
    velocity_tau_s: time constant [s] of a first-order low-pass on the frame-difference velocity
    (0 = the raw difference). runtime: ``onnx`` (DEFAULT_ESTIMATOR_RUNTIME where the `onnx` extra is installed),
    ``torchscript`` or ``torch`` (eager PyTorch: any dtype, float64 included, and any device, a GPU included);
    rotation: ``model`` or ``gyro``, where the attitude increment comes from (estimator.StreamingOdometry).
    """

    name = "estimator"

    def __init__(self, num_envs: int, model=None, velocity_tau_s: float = 0.0,
                 runtime: str = DEFAULT_ESTIMATOR_RUNTIME, rotation: str = DEFAULT_ESTIMATOR_ROTATION) -> None:
        super().__init__(num_envs)
        from estimator import StreamingOdometry, load_pretrained

        if not (math.isfinite(velocity_tau_s) and velocity_tau_s >= 0.0):
            raise ValueError(f"velocity_tau_s={velocity_tau_s!r}: expected a finite time constant >= 0 s")
        self.model = load_pretrained() if model is None else model
        self.odometry = StreamingOdometry(self.model, num_envs, runtime=runtime, rotation=rotation)
        self._alpha = FRAME_DT_S / (velocity_tau_s + FRAME_DT_S)

    def reset(self, pos: np.ndarray, quat: np.ndarray, vel: np.ndarray, env_ids: np.ndarray | None = None,
              rest_imu: np.ndarray | None = None) -> None:
        from estimator.imu_calibration import imu_rest_offset

        super().reset(pos, quat, vel, env_ids)
        ids = _ids(env_ids, self.num_envs)
        offset = None if rest_imu is None else imu_rest_offset(np.asarray(rest_imu).reshape(len(ids), -1, 6))
        self.odometry.reset(self.estimate.pos[ids], self.estimate.quat[ids], env_ids=ids, imu_offset=offset)

    def update(self, frames: FrameBatch, fresh: np.ndarray, active: np.ndarray | None = None) -> StateEstimate:
        m = None if active is None else np.asarray(active, dtype=bool)
        e = self.estimate
        est = self.odometry.step(frames.range_mm, frames.status, frames.imu, active=m)
        fresh = np.asarray(fresh, dtype=bool)
        vel = (est.pos - e.pos) / FRAME_DT_S
        vel = self._alpha * vel + (1.0 - self._alpha) * e.vel
        step = ~fresh if m is None else m & ~fresh
        if m is None:  # every env: whole-array copies (the masked assignments' values, without the masks)
            e.vel = np.where(step[:, None], vel, e.vel)
            e.pos, e.quat = est.pos, est.quat
        else:
            e.vel[step] = vel[step]
            e.pos[m] = est.pos[m]
            e.quat[m] = est.quat[m]
        return self._copy()


def make_state_source(name: str, num_envs: int, model=None, velocity_tau_s: float = 0.0,
                      runtime: str = DEFAULT_ESTIMATOR_RUNTIME, rotation: str = DEFAULT_ESTIMATOR_ROTATION
                      ) -> StateSource:
    """The state source called `name` (one of STATE_SOURCES) for num_envs envs; `model`, `velocity_tau_s`,
    `runtime` and `rotation` only matter for 'estimator'."""
    if name == "ground_truth":
        return GroundTruthSource(num_envs)
    if name == "imu_only":
        return ImuOnlySource(num_envs)
    if name == "estimator":
        return EstimatorSource(num_envs, model=model, velocity_tau_s=velocity_tau_s, runtime=runtime,
                               rotation=rotation)
    raise ValueError(f"unknown state_source {name!r}; expected one of {', '.join(STATE_SOURCES)}")

