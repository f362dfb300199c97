"""The onboard inner loop: the Simulation's 200 Hz controller callback of an env.

It flies the policy's setpoint with what a real drone has: the IMU (the Mahony attitude filter for
attitude, the gyro for the body rates) and the 15 Hz state source (position, velocity, heading). It
never reads the truth the simulator passes (the env resets the Simulation with
controller_sees_truth=False, so any read would raise). During the attitude filter's start-up gyro
calibration (the reset frame) it holds the hover speed open loop, so the drone stays still. Between frames the position is predicted
with the last velocity, p(t) = p_k + v_k (t - t_k).

Actions are four numbers in [-1, 1]:

- ``velocity`` mode (default): (vx, vy, vz, yaw rate) in the heading frame of the estimated pose
  (x forward, y left, z up, level), scaled by ActionConfig's limits; the yaw setpoint integrates the
  yaw-rate command. With ActionConfig.reference_shaping the commanded velocity reaches the controller
  through a reference shaper: a critically damped second-order filter (reference_omega_rad_s) whose
  acceleration and jerk are bounded (max_accel_mps2, max_jerk_mps3), its velocity and acceleration fed to
  the controller as setpoint and feed-forward. Unshaped, a step in the command banks the drone at up to
  2 rad/s within a frame, far outside the flights the estimator learnt from (the collector's trajectories:
  acceleration under 1.5 m/s^2, body rates under 0.4 rad/s); shaped, a full-scale step banks at about
  0.4 rad/s. It is off by default: the shipped PPO policies and the reactive explorer were tuned on the
  unshaped loop and crash more often through its lag (`policies/pretrained/POLICY_CARD.md`).
- ``position`` mode: (dx, dy, dz, dyaw), a setpoint offset from the estimated pose in its heading
  frame, scaled by pos_step_m and yaw_step_rad, fixed over the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from envs.attitude import AttitudeConfig, AttitudeFilter
from envs.quadrotor import QuadrotorParams
from envs.rotations import quat_to_yaw, yaw_to_quat
from envs.controller import CascadedController, ControllerConfig, Setpoint

ACTION_MODES = ("velocity", "position")
ACTION_DIM = 4


@dataclass(frozen=True)
class ActionConfig:
    """Scaling of the [-1, 1] actions (units per field)."""

    max_speed_xy_mps: float = 1.0  # m/s per horizontal axis: the paper's flights stay under ~1 m/s
    max_speed_z_mps: float = 0.5  # m/s, vertical
    max_yaw_rate_rad_s: float = 1.0  # rad/s
    pos_step_m: float = 1.0  # m, largest setpoint offset per axis in position mode
    yaw_step_rad: float = math.pi / 4.0  # rad, largest heading offset in position mode
    max_yaw_lead_rad: float = 0.5  # rad, velocity mode: the yaw setpoint stays this close to the estimated yaw
    # Velocity mode's reference shaper (module docstring). 1.5 m/s^2 is the collector's acceleration bound
    # (policies.trajectories.RandomFlightConfig.a_max); 3 m/s^3 of jerk tilts the thrust at 3 / 9.81 = 0.3 rad/s,
    # within the body rates of the collected flights (under 0.39 rad/s, the model card's data). 2 rad/s
    # settles a velocity step in about 2.4 s (95 %).
    reference_shaping: bool = False  # velocity mode: pass the command through the shaper below
    reference_omega_rad_s: float = 2.0  # rad/s, natural frequency of the critically damped shaper
    max_accel_mps2: float = 1.5  # m/s^2, bound on the reference's acceleration (norm)
    max_jerk_mps3: float = 3.0  # m/s^3, bound on the reference's jerk (norm)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "reference_shaping":
                if not isinstance(v, bool):
                    raise ValueError(f"ActionConfig.reference_shaping={v!r}: expected True or False")
                continue
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"ActionConfig.{f.name}={v!r}: expected a finite value > 0")


def check_action(action: Any) -> np.ndarray:
    """The action as a float64 (4,) array; ValueError unless 4 finite numbers in [-1, 1]."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (ACTION_DIM,):
        raise ValueError(f"action must have shape ({ACTION_DIM},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action {a.tolist()} has non-finite values; expected 4 numbers in [-1, 1]")
    if np.any(np.abs(a) > 1.0 + 1e-6):
        raise ValueError(f"action {a.tolist()} is out of range; expected 4 numbers in [-1, 1]")
    return np.clip(a, -1.0, 1.0)


def _heading_to_world(yaw: float, v: np.ndarray) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


class OnboardLoop:
    """Controller callback `(t, gyro, acc, truth) -> rpm (4,)` for one simulated drone (module docstring)."""

    def __init__(self, params: QuadrotorParams, action_mode: str = "velocity", action: ActionConfig | None = None,
                 controller: ControllerConfig | None = None, attitude: AttitudeConfig | None = None,
                 imu_rate_hz: float = 200.0) -> None:
        if action_mode not in ACTION_MODES:
            raise ValueError(f"unknown action_mode {action_mode!r}; expected one of {', '.join(ACTION_MODES)}")
        self.action_mode = action_mode
        self.action_config = action if action is not None else ActionConfig()
        self.controller = CascadedController(params, controller)
        self._hover_rpm = np.full(4, params.hover_rpm)
        self.filter = AttitudeFilter(attitude, num_envs=1)
        self.dt = 1.0 / imu_rate_hz
        self.reset(np.zeros(3), 0.0)

    def reset(self, pos: np.ndarray, yaw: float, t: float = 0.0) -> None:
        """Start at rest at the known pose (pos [m], yaw [rad]), holding it until the first action."""
        self.controller.reset()
        self.filter.reset(yaw_to_quat(np.float64(yaw))[None])
        self._pos = np.array(pos, dtype=np.float64)
        self._vel = np.zeros(3)
        self._yaw = float(yaw)
        self._t = float(t)
        self._pos_sp: np.ndarray | None = self._pos.copy()
        self._vel_sp = np.zeros(3)
        self._vel_ref, self._acc_ref = np.zeros(3), np.zeros(3)  # the shaper's state, world [m/s], [m/s^2]
        self._yaw_sp0, self._yaw_rate = float(yaw), 0.0

    def set_state(self, pos: np.ndarray, vel: np.ndarray, quat: np.ndarray, t: float) -> None:
        """The state source's estimate at frame time t [s]: pos [m], vel [m/s] (world), quat (xyzw)."""
        self._yaw_sp0 = self._yaw_setpoint(t)
        self._pos, self._vel, self._t = np.array(pos, dtype=np.float64), np.array(vel, dtype=np.float64), float(t)
        self._yaw = float(quat_to_yaw(np.asarray(quat, dtype=np.float64)))
        self.filter.correct_yaw(np.array([self._yaw]))

    def set_action(self, action: np.ndarray) -> None:
        """The setpoint for the next frame from a checked action (4,) in [-1, 1]."""
        cfg = self.action_config
        if self.action_mode == "velocity":
            scale = np.array([cfg.max_speed_xy_mps, cfg.max_speed_xy_mps, cfg.max_speed_z_mps])
            self._pos_sp = None
            self._vel_sp = _heading_to_world(self._yaw, action[:3] * scale)
            lead = (self._yaw_sp0 - self._yaw + math.pi) % (2.0 * math.pi) - math.pi
            self._yaw_sp0 = self._yaw + min(max(lead, -cfg.max_yaw_lead_rad), cfg.max_yaw_lead_rad)
            self._yaw_rate = float(action[3]) * cfg.max_yaw_rate_rad_s
        else:
            self._pos_sp = self._pos + _heading_to_world(self._yaw, action[:3] * cfg.pos_step_m)
            self._vel_sp = np.zeros(3)
            self._yaw_sp0 = self._yaw + float(action[3]) * cfg.yaw_step_rad
            self._yaw_rate = 0.0

    def _shape_reference(self) -> None:
        """Advance the velocity reference one tick towards the command (critically damped, bounded)."""
        cfg, dt = self.action_config, self.dt
        w = cfg.reference_omega_rad_s
        jerk = w * w * (self._vel_sp - self._vel_ref) - 2.0 * w * self._acc_ref
        jerk *= min(1.0, cfg.max_jerk_mps3 / max(float(np.linalg.norm(jerk)), 1e-12))
        self._acc_ref += jerk * dt
        self._acc_ref *= min(1.0, cfg.max_accel_mps2 / max(float(np.linalg.norm(self._acc_ref)), 1e-12))
        self._vel_ref += self._acc_ref * dt

    def _yaw_setpoint(self, t: float) -> float:
        return self._yaw_sp0 + self._yaw_rate * (t - self._t)

    def __call__(self, t: float, gyro: np.ndarray, acc: np.ndarray, truth: Any) -> np.ndarray:
        calibrating = bool(self.filter.calibrating[0])
        quat = self.filter.update(gyro[None], acc[None], self.dt)[0]
        if calibrating:  # keep still for the gyro-bias calibration: torque-free hover, no feedback
            return self._hover_rpm
        pos = self._pos + self._vel * (t - self._t)
        if self._pos_sp is None and self.action_config.reference_shaping:
            self._shape_reference()
            target = Setpoint(vel=self._vel_ref.copy(), acc=self._acc_ref.copy(), yaw=self._yaw_setpoint(t),
                              yaw_rate=self._yaw_rate)
        else:
            target = Setpoint(pos=self._pos_sp, vel=self._vel_sp, yaw=self._yaw_setpoint(t), yaw_rate=self._yaw_rate)
        return self.controller.compute(pos, self._vel, quat, gyro, target, self.dt)
