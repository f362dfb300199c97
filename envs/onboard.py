"""The onboard inner loop: the Simulation's 200 Hz controller callback of an env.

It flies the policy's setpoint with what a real drone has: the IMU (the Mahony attitude filter for
attitude, the gyro for the body rates) and the 15 Hz state source (position, velocity, heading). It
never reads the truth the simulator passes (the env resets the Simulation with
controller_sees_truth=False, so any read would raise). During the attitude filter's start-up gyro
calibration (the simulation's still period before frame 0, SimConfig.rest_s) it holds the hover speed open
loop, so the drone stays still, and reads the accelerometer's turn-on offset (the mean of those samples less
the at-rest reading).

The velocity the controller damps with (VelocityFilterConfig): by default an IMU-propagated
complementary filter, as a flight stack's state estimator predicts with the IMU between the slower
position updates. Per 200 Hz sample the world acceleration R (f - b_a) - g e_z (R from the attitude
filter, f the accelerometer, b_a its offset) advances the velocity and, from the frame's position, the
position; per 15 Hz frame the velocity closes `source_gain` of its gap to the state source's velocity
and, horizontally in the body frame, `drag_gain` of its gap to the rotor-drag reading
v_B,xy = -f_xy / k, k = drag_xy * sum(rotor speeds) / mass (QuadrotorParams, with the rotor speeds of
the loop's last command, which the motors follow within 30 ms; the body-frame
accelerometer of a quadrotor reads rotor drag, not gravity, horizontally: Leishman et al. 2014,
"Quadrotors and accelerometers"). Why: the estimator's frame-difference velocity carries about
0.17 m/s of per-frame noise (RPE_p 0.011 m over 1/15 s) and reads fast motion short (the model card's
slopes); held over a frame and fed through the velocity gain, the noise banks the drone at 0.7-2.3 rad/s
and the short reading lets the true speed run to 2-3 m/s, far out of the estimator's training flights,
and the closed loop diverges within a second (`policies/pretrained/POLICY_CARD.md`). With
``imu_propagation=False`` the velocity is the state source's, held over the frame, and the position is
predicted with it, p(t) = p_k + v_k (t - t_k).

Actions are four numbers in [-1, 1]:

- ``velocity`` mode (default): (vx, vy, vz, yaw rate) in the heading frame of the estimated pose
  (x forward, y left, z up, level), scaled by ActionConfig's limits; the yaw setpoint integrates the
  yaw-rate command. With ActionConfig.reference_shaping the commanded velocity reaches the controller
  through a reference shaper: a critically damped second-order filter (reference_omega_rad_s) whose
  acceleration and jerk are bounded (max_accel_mps2, max_jerk_mps3), its velocity and acceleration fed to
  the controller as setpoint and feed-forward. Unshaped, a step in the command banks the drone at up to
  2 rad/s within a frame, far outside the flights the estimator learnt from (the collector's trajectories:
  acceleration under 1.5 m/s^2, body rates under 0.4 rad/s); shaped, a full-scale step banks at about
  0.4 rad/s. It is off by default: the shipped ground-truth PPO policy and the reactive explorer fly the
  unshaped loop; `tio-gym fly` shapes the waypoint follower, and a policy trained shaped carries it in its
  sidecar (`policies/pretrained/POLICY_CARD.md`).
- ``position`` mode: (dx, dy, dz, dyaw), a setpoint offset from the estimated pose in its heading
  frame, scaled by pos_step_m and yaw_step_rad, fixed over the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from envs import flight_core as fc
from envs.attitude import AttitudeConfig, AttitudeFilter
from envs.quadrotor import RPM_TO_RAD_S, QuadrotorParams
from envs.rotations import quat_to_yaw_floats, rotate_to_body, rotate_to_world, yaw_to_quat
from envs.controller import CascadedController, ControllerConfig, Setpoint
from envs.flight_core import CompiledController
from estimator.constants import GRAVITY_MPS2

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
    # (policies.random_flights.RandomFlightConfig.a_max); 3 m/s^3 of jerk tilts the thrust at 3 / 9.81 = 0.3 rad/s,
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


@dataclass(frozen=True)
class VelocityFilterConfig:
    """The onboard velocity filter (module docstring); gains are fractions of the gap closed per 15 Hz frame.

    The gains are chosen for the flight preset's sensing (envs.realism), on closed-loop episodes of the shaped
    waypoint follower on the flight-trained TIO-Former, reset seeds 100-109 (the evaluations use others). There
    the accelerometer carries rotor vibration through the firmware's filters, the drag coefficient spreads from
    flight to flight and the air moves, so the drag reading is noisy and biased: pulled most of the way to it
    every frame, the velocity follows that error, and without it the propagated velocity drifts between the
    source's noisy corrections; a small drag gain sits between the two. A policy trained with other gains
    carries them in its sidecar (policies.rl.PolicyFlight.velocity_filter).
    """

    imu_propagation: bool = True  # integrate the accelerometer between frames (False: hold the source's velocity)
    source_gain: float = 0.15  # fraction of the gap to the state source's velocity closed per frame, (0, 1]
    drag_gain: float = 0.2  # fraction of the body-horizontal gap to the rotor-drag reading closed per frame, [0, 1)

    def __post_init__(self) -> None:
        if not isinstance(self.imu_propagation, bool):
            raise ValueError(f"VelocityFilterConfig.imu_propagation={self.imu_propagation!r}: expected True or False")
        g, d = self.source_gain, self.drag_gain
        if isinstance(g, bool) or not (isinstance(g, (int, float)) and 0.0 < g <= 1.0):
            raise ValueError(f"VelocityFilterConfig.source_gain={g!r}: expected a fraction in (0, 1]")
        if isinstance(d, bool) or not (isinstance(d, (int, float)) and 0.0 <= d < 1.0):
            raise ValueError(f"VelocityFilterConfig.drag_gain={d!r}: expected a fraction in [0, 1)")


def velocity_filter_text(config: VelocityFilterConfig | None) -> str:
    """The text parse_velocity_filter reads back as `config`: 'source' for None, 'hold' or 'S,D'."""
    if config is None:
        return "source"
    return f"{config.source_gain:g},{config.drag_gain:g}" if config.imu_propagation else "hold"


def parse_velocity_filter(text: str) -> VelocityFilterConfig | None:
    """`source` -> None (the state source's own filter, envs.flights.SOURCE_VELOCITY_FILTERS), `hold` -> the
    source's velocity held over the frame, `S,D` -> the IMU-propagated filter with source_gain S and drag_gain D."""
    t = str(text).strip()
    if t == "source":
        return None
    if t == "hold":
        return VelocityFilterConfig(imu_propagation=False)
    parts = t.split(",")
    try:
        gains = [float(x) for x in parts]
    except ValueError:
        gains = []
    if len(gains) != 2:
        raise ValueError(f"velocity filter {text!r}: expected 'source', 'hold' or two gains 'S,D' "
                         "(source_gain in (0, 1], drag_gain in [0, 1)), e.g. '0.15,0.2'")
    return VelocityFilterConfig(source_gain=gains[0], drag_gain=gains[1])


def correct_velocity(vel: list[float], source_vel: list[float], quat: list[float],
                     drag_vel_xy: tuple[float, float] | None, config: VelocityFilterConfig) -> list[float]:
    """The velocity filter's frame update: world velocity vel (3,) [m/s] closes config.source_gain of its gap to
    the source's source_vel (3,), then, in the body frame of the attitude quat (x, y, z, w), config.drag_gain
    of its horizontal gap to the drag reading drag_vel_xy (vx, vy) [m/s] when there is one."""
    v = [a + config.source_gain * (b - a) for a, b in zip(vel, source_vel)]
    if drag_vel_xy is None or config.drag_gain == 0.0:
        return v
    bx, by, bz = rotate_to_body(quat, v)
    bx += config.drag_gain * (drag_vel_xy[0] - bx)
    by += config.drag_gain * (drag_vel_xy[1] - by)
    return rotate_to_world(quat, [bx, by, bz])


def drag_velocity(specific_force_xy: Any, rotor_rpm_sum: float, params: QuadrotorParams) -> tuple[float, float]:
    """Body-horizontal velocity (vx, vy) [m/s] read from the accelerometer's rotor drag.

    specific_force_xy: the body x, y specific force [m/s^2] less its at-rest offset; rotor_rpm_sum: the four
    rotor speeds summed [rpm]. The airframe model (QuadrotorParams, Forster 2015) gives the body-frame drag
    F_xy = -drag_xy * sum(w [rad/s]) * v_xy and nothing else horizontal in the body frame (the thrust is
    along body z), so v_xy = -m f_xy / (drag_xy * sum(w)).
    """
    k = params.drag_xy * rotor_rpm_sum * RPM_TO_RAD_S / params.mass_kg  # 1/s
    if not k > 0.0:
        raise ValueError(f"drag_velocity: rotor_rpm_sum={rotor_rpm_sum!r} with drag_xy={params.drag_xy!r} gives no drag; "
                         "expected spinning rotors and a positive drag coefficient")
    fx, fy = specific_force_xy
    return -float(fx) / k, -float(fy) / k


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


def check_actions(actions: Any, rows: np.ndarray, num_envs: int) -> np.ndarray:
    """check_action of actions[i] for each slot i in rows, as a float64 (num_envs, 4) array whose other rows are
    zero; a bad row raises check_action's ValueError, the first bad row in order. A numeric (num_envs, 4) array is
    checked in whole-array operations (the same values: the per-row checks and clip are elementwise)."""
    out = np.zeros((num_envs, ACTION_DIM))
    if len(rows) == 0:
        return out
    if isinstance(actions, np.ndarray) and actions.dtype.kind in "biuf" and actions.shape == (num_envs, ACTION_DIM):
        a = actions[rows].astype(np.float64)
        if (np.abs(a) <= 1.0 + 1e-6).all():  # finite and in range (NaN compares False)
            out[rows] = np.clip(a, -1.0, 1.0)
            return out
    for i in rows:
        out[i] = check_action(actions[i])
    return out


def _heading_to_world(yaw: float, vx: float, vy: float, vz: float) -> np.ndarray:
    """(vx, vy, vz) of the heading frame at yaw [rad] in the world frame (Python floats: numpy's per-call overhead
    on one 3-vector exceeds the arithmetic)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * vx - s * vy, s * vx + c * vy, vz])


class OnboardLoop:
    """Controller callback `(t, gyro, acc, truth) -> rpm (4,)` for one simulated drone (module docstring)."""

    def __init__(self, params: QuadrotorParams, action_mode: str = "velocity", action: ActionConfig | None = None,
                 controller: ControllerConfig | None = None, attitude: AttitudeConfig | None = None,
                 imu_rate_hz: float = 200.0, velocity_filter: VelocityFilterConfig | None = None) -> None:
        if action_mode not in ACTION_MODES:
            raise ValueError(f"unknown action_mode {action_mode!r}; expected one of {', '.join(ACTION_MODES)}")
        self.action_mode = action_mode
        self.action_config = action if action is not None else ActionConfig()
        self.velocity_filter = velocity_filter if velocity_filter is not None else VelocityFilterConfig()
        self.controller = CascadedController(params, controller)
        self._hover_rpm = np.full(4, params.hover_rpm)
        self._params = params
        self.filter = AttitudeFilter(attitude, num_envs=1)
        self.dt = 1.0 / imu_rate_hz
        self._compiled_consts: np.ndarray | None = None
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
        # The velocity filter's state: velocity (world, m/s) and position since the frame (m), the IMU samples of
        # the still start-up period and the accelerometer offset they give (m/s^2, body; None until read), this
        # frame's horizontal specific-force sum and the last rpm command (for the drag coefficient).
        self._vel_f = [0.0, 0.0, 0.0]
        self._dpos = [0.0, 0.0, 0.0]
        self._rest_imu: list[np.ndarray] = []
        # The running accelerometer sum of _rest_imu[:_rest_summed] (append-only): `compiled` adds only the samples
        # since its last call, in order, so the sum is the one a pass over every sample forms, at O(1) per frame.
        self._rest_acc_sum = [0.0, 0.0, 0.0]
        self._rest_summed = 0
        self._acc_off: list[float] | None = None
        self._f_sum, self._f_n = [0.0, 0.0], 0
        self._rpm_sum = 4.0 * float(self._hover_rpm[0])
        self._has_state = False

    def set_state(self, pos: np.ndarray, vel: np.ndarray, quat: np.ndarray, t: float) -> None:
        """The state source's estimate at frame time t [s]: pos [m], vel [m/s] (world), quat (xyzw)."""
        self._yaw_sp0 = self._yaw_setpoint(t)
        self._pos, self._vel, self._t = np.array(pos, dtype=np.float64), np.array(vel, dtype=np.float64), float(t)
        self._yaw = quat_to_yaw_floats(np.asarray(quat, dtype=np.float64).tolist())
        self.filter.correct_yaw(np.array([self._yaw]))
        if self.velocity_filter.imu_propagation:
            self._correct_velocity()

    def _correct_velocity(self) -> None:
        """The frame's update of the velocity filter (module docstring): towards the source, then the drag reading."""
        src = self._vel.tolist()
        if not self._has_state:  # the first frame: take the source's velocity (at rest, the known start)
            v = src
            self._has_state = True
        else:
            drag = None
            if self._f_n and self._params.drag_xy > 0.0 and self._rpm_sum > 0.0:
                f_xy = [self._f_sum[i] / self._f_n - self._acc_off[i] for i in range(2)]
                drag = drag_velocity(f_xy, self._rpm_sum, self._params)
            v = correct_velocity(self._vel_f, src, self.filter.quat[0].tolist(), drag, self.velocity_filter)
        self._vel_f = v
        self._dpos = [0.0, 0.0, 0.0]
        self._f_sum, self._f_n = [0.0, 0.0], 0

    def _propagate(self, quat: np.ndarray, acc: np.ndarray) -> None:
        """One IMU sample of the velocity filter: v += (R (f - b_a) - g e_z) dt, dp += v dt (plain floats)."""
        dt = self.dt
        fx, fy, fz = acc.tolist()
        s, o = self._f_sum, self._acc_off
        s[0] += fx
        s[1] += fy
        self._f_n += 1
        ax, ay, az = rotate_to_world(quat.tolist(), [fx - o[0], fy - o[1], fz - o[2]])
        v, p = self._vel_f, self._dpos
        v[0] += ax * dt
        v[1] += ay * dt
        v[2] += (az - GRAVITY_MPS2) * dt
        p[0] += v[0] * dt
        p[1] += v[1] * dt
        p[2] += v[2] * dt

    def _rest_offset(self) -> list[float]:
        """The accelerometer offset of the still start-up samples (the drone starts at rest and level, `reset`):
        estimator.imu_calibration.imu_rest_offset, the estimator's own at-rest calibration; zero without samples."""
        if not self._rest_imu:
            return [0.0, 0.0, 0.0]
        from estimator.imu_calibration import imu_rest_offset  # torch is loaded already by the sources that filter

        return imu_rest_offset(np.stack(self._rest_imu))[3:].tolist()

    def compiled(self) -> CompiledController | None:
        """This loop for the compiled flight core (envs.flight_core), which flies a whole frame in one call: its
        state row, constants and kind. `load_compiled` takes the advanced state back after the run."""
        calibrating = bool(self.filter.calibrating[0])
        if self.velocity_filter.imu_propagation and self._acc_off is None and not calibrating:
            self._acc_off = self._rest_offset()  # what the first call after the calibration reads
        row = np.zeros(fc.ONBOARD_DIM)
        row[fc.OB_CALIB_LEFT], row[fc.OB_CALIB_N] = self.filter._calib_left[0], self.filter._calib_n[0]
        acc_sum = self._rest_acc_sum
        for sample in self._rest_imu[self._rest_summed:]:  # in order: the sum numpy's mean over the samples forms
            a = sample[3:].tolist()
            acc_sum = [acc_sum[0] + a[0], acc_sum[1] + a[1], acc_sum[2] + a[2]]
        self._rest_acc_sum, self._rest_summed = acc_sum, len(self._rest_imu)
        row[fc.OB_REST_SUM:fc.OB_REST_SUM + 3] = acc_sum
        row[fc.OB_REST_N] = len(self._rest_imu)
        row[fc.OB_HAS_ACC_OFF] = float(self._acc_off is not None)
        row[fc.OB_Q:fc.OB_Q + 4] = self.filter.quat[0]
        row[fc.OB_BIAS:fc.OB_BIAS + 3] = self.filter.bias[0]
        row[fc.OB_VEL_F:fc.OB_VEL_F + 3] = self._vel_f
        row[fc.OB_DPOS:fc.OB_DPOS + 3] = self._dpos
        row[fc.OB_F_SUM:fc.OB_F_SUM + 2] = self._f_sum
        row[fc.OB_F_N] = self._f_n
        if self._acc_off is not None:
            row[fc.OB_ACC_OFF:fc.OB_ACC_OFF + 3] = self._acc_off
        row[fc.OB_RPM_SUM] = self._rpm_sum
        fc.cascade_state(self.controller, row)
        row[fc.OB_VEL_REF:fc.OB_VEL_REF + 3] = self._vel_ref
        row[fc.OB_ACC_REF:fc.OB_ACC_REF + 3] = self._acc_ref
        if self._pos_sp is not None:
            row[fc.OB_POS_SP:fc.OB_POS_SP + 3] = self._pos_sp
            row[fc.OB_HAS_POS_SP] = 1.0
        row[fc.OB_VEL_SP:fc.OB_VEL_SP + 3] = self._vel_sp
        row[fc.OB_YAW_SP0], row[fc.OB_YAW_RATE], row[fc.OB_T] = self._yaw_sp0, self._yaw_rate, self._t
        row[fc.OB_POS:fc.OB_POS + 3] = self._pos
        row[fc.OB_VEL:fc.OB_VEL + 3] = self._vel
        if self._compiled_consts is None:
            c = fc.cascade_constants(self.controller, self.dt)
            att, act = self.filter.config, self.action_config
            c[fc.OC_KP], c[fc.OC_KI] = att.kp, att.ki
            c[fc.OC_TRUST_LO], c[fc.OC_TRUST_HI] = att.acc_trust_lo * GRAVITY_MPS2, att.acc_trust_hi * GRAVITY_MPS2
            c[fc.OC_IMU_PROP] = float(self.velocity_filter.imu_propagation)
            c[fc.OC_SHAPING], c[fc.OC_REF_OMEGA] = float(act.reference_shaping), act.reference_omega_rad_s
            c[fc.OC_MAX_JERK], c[fc.OC_MAX_ACC] = act.max_jerk_mps3, act.max_accel_mps2
            c[fc.OC_HOVER] = self._hover_rpm[0]
            if self.velocity_filter.imu_propagation:  # the offset _rest_offset reads (torch is loaded already)
                from estimator.imu_calibration import IMU_AT_REST

                c[fc.OC_ACC_AT_REST:fc.OC_ACC_AT_REST + 3] = IMU_AT_REST[3:]
            self._compiled_consts = c
        return fc.CompiledController(fc.CONTROLLER_ONBOARD, row[None], self._compiled_consts)

    def load_compiled(self, compiled: CompiledController, samples: np.ndarray) -> None:
        """Take back the state the compiled onboard step advanced (from `compiled`) over a run whose IMU samples
        were samples (n, 6): those of its start-up calibration join the still samples."""
        r = compiled.state[0].tolist()
        kept = int(r[fc.OB_REST_N]) - len(self._rest_imu)
        self._rest_imu.extend(np.array(samples[:max(kept, 0)], dtype=np.float64))  # its rows, one copy
        self.filter._calib_left[0], self.filter._calib_n[0] = r[fc.OB_CALIB_LEFT], r[fc.OB_CALIB_N]
        if r[fc.OB_HAS_ACC_OFF] and self._acc_off is None:
            self._acc_off = r[fc.OB_ACC_OFF:fc.OB_ACC_OFF + 3]
        self.filter.quat = np.array([r[fc.OB_Q:fc.OB_Q + 4]])
        self.filter.bias = np.array([r[fc.OB_BIAS:fc.OB_BIAS + 3]])
        self._vel_f = r[fc.OB_VEL_F:fc.OB_VEL_F + 3]
        self._dpos = r[fc.OB_DPOS:fc.OB_DPOS + 3]
        self._f_sum = r[fc.OB_F_SUM:fc.OB_F_SUM + 2]
        self._f_n = int(r[fc.OB_F_N])
        self._rpm_sum = r[fc.OB_RPM_SUM]
        fc.load_cascade_state(self.controller, r)
        self._vel_ref = np.array(r[fc.OB_VEL_REF:fc.OB_VEL_REF + 3])
        self._acc_ref = np.array(r[fc.OB_ACC_REF:fc.OB_ACC_REF + 3])

    @property
    def filtered_velocity(self) -> np.ndarray:
        """The velocity (3,) [m/s, world] the controller damps with now (the filter's, or the source's)."""
        return np.array(self._vel_f) if self.velocity_filter.imu_propagation else self._vel.copy()

    def set_action(self, action: np.ndarray) -> None:
        """The setpoint for the next frame from a checked action (4,) in [-1, 1]."""
        cfg = self.action_config
        ax, ay, az, ayaw = np.asarray(action, dtype=np.float64).tolist()
        if self.action_mode == "velocity":
            self._pos_sp = None
            self._vel_sp = _heading_to_world(self._yaw, ax * cfg.max_speed_xy_mps, ay * cfg.max_speed_xy_mps,
                                             az * cfg.max_speed_z_mps)
            lead = (self._yaw_sp0 - self._yaw + math.pi) % (2.0 * math.pi) - math.pi
            self._yaw_sp0 = self._yaw + min(max(lead, -cfg.max_yaw_lead_rad), cfg.max_yaw_lead_rad)
            self._yaw_rate = ayaw * cfg.max_yaw_rate_rad_s
        else:
            step = cfg.pos_step_m
            self._pos_sp = self._pos + _heading_to_world(self._yaw, ax * step, ay * step, az * step)
            self._vel_sp = np.zeros(3)
            self._yaw_sp0 = self._yaw + ayaw * cfg.yaw_step_rad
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
        if calibrating and self.velocity_filter.imu_propagation:
            self._rest_imu.append(np.concatenate([gyro, acc]))
        quat = self.filter.update(gyro[None], acc[None], self.dt)[0]
        if calibrating:  # keep still for the gyro-bias calibration: torque-free hover, no feedback
            return self._hover_rpm
        if self.velocity_filter.imu_propagation:
            if self._acc_off is None:
                self._acc_off = self._rest_offset()
            self._propagate(quat, acc)
            pos, vel = self._pos + np.array(self._dpos), np.array(self._vel_f)
        else:
            pos, vel = self._pos + self._vel * (t - self._t), self._vel
        if self._pos_sp is None and self.action_config.reference_shaping:
            self._shape_reference()
            target = Setpoint(vel=self._vel_ref.copy(), acc=self._acc_ref.copy(), yaw=self._yaw_setpoint(t),
                              yaw_rate=self._yaw_rate)
        else:
            target = Setpoint(pos=self._pos_sp, vel=self._vel_sp, yaw=self._yaw_setpoint(t), yaw_rate=self._yaw_rate)
        rpm = self.controller.compute(pos, vel, quat, gyro, target, self.dt)
        self._rpm_sum = float(rpm.sum())
        return rpm

