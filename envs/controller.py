"""The onboard cascaded controller: position P -> velocity PID -> thrust vector -> attitude P -> body-rate PID -> mixer.

It is the drone's firmware, so it lives in envs/ beside the inner loop that runs it (envs may not import policies).

Loop structure and tuning (Crazyflie with the ToF deck, ``envs.quadrotor.QuadrotorParams``; 200 Hz, zero-order
hold over three 600 Hz physics steps):

- body rate: angular-acceleration command  Kp e_w + Ki int(e_w) - Kd dw/dt  (D on the measured gyro rate, so
  attitude steps do not kick). Kd = Kp * motor_tau cancels the motor pole in the loop gain, leaving
  ~Kp/s: a 50 rad/s crossover with about 80 deg phase margin after the 2.5 ms hold delay. Torque = J alpha + w x J w.
- attitude: rate command Kp_att * (rotation vector of q^-1 q_des), 10 1/s roll/pitch (five times below the rate
  loop), plus the yaw-rate feed-forward.
- velocity: acceleration command Kp_v e_v + Ki_v int(e_v) + Kd_v d(e_v)/dt + a_ff; position: velocity command
  Kp_p e_p + v_ff. With Kp_v = 4 and Kp_p = 1.5 1/s the translational poles solve s^2 + 4 s + 6 = 0
  (damping 0.82; a 0.3 m step is inside 2 cm after ~1.3 s). The small velocity integral (slow pole near
  -0.12 rad/s) trims the rotor drag and model errors; larger values wind up during steps.
- thrust vector F = m (a_cmd + g e_z), tilt limited; desired attitude from F and the setpoint yaw (geometric,
  Lee et al. 2010 / Mellinger & Kumar 2011); collective thrust F . z_B.
- mixer: the inverse of the allocation matrix (kf, km, arm; X layout); when a motor would leave [0, max_rpm]
  the yaw torque is scaled down first, then speeds are clipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from envs.quadrotor import QuadrotorParams
from envs.rotations import matrix_to_rotvec
from estimator.constants import GRAVITY_MPS2

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and limits of the cascade, per axis (x, y, z) where a tuple. Units in the comments."""

    pos_kp: Vec3 = (1.5, 1.5, 2.0)  # 1/s: velocity command [m/s] per position error [m]
    vel_kp: Vec3 = (4.0, 4.0, 5.0)  # 1/s: acceleration command [m/s^2] per velocity error [m/s]
    vel_ki: Vec3 = (0.5, 0.5, 1.0)  # 1/s^2: acceleration command per integrated velocity error [m]
    # s * 1/s: acceleration command per velocity-error rate [m/s^2 per m/s^2]. Zero by default: with the
    # estimator in the loop the velocity arrives in 15 Hz steps and its difference is impulsive.
    vel_kd: Vec3 = (0.0, 0.0, 0.0)
    vel_int_limit: float = 2.0  # m/s^2, bound on each axis of the velocity integral's contribution
    vel_max_mps: float = 1.5  # m/s, bound on the norm of the velocity command in position mode
    max_tilt_deg: float = 35.0  # deg, bound on the angle between the thrust vector and world z
    att_kp: Vec3 = (10.0, 10.0, 4.0)  # 1/s: body-rate command [rad/s] per attitude error [rad]
    rate_max_rad_s: Vec3 = (8.0, 8.0, 3.0)  # rad/s, bound on the body-rate command
    rate_kp: Vec3 = (50.0, 50.0, 20.0)  # 1/s: angular-acceleration command [rad/s^2] per rate error [rad/s]
    # 1/s^2: angular acceleration per integrated rate error [rad]; ki/kp = 2 1/s roll/pitch as in the Crazyflie
    # firmware's rate PID (250/500), which puts the integrator's slow closed-loop pole near -2 rad/s; yaw
    # lower, its rate command saturates during heading steps.
    rate_ki: Vec3 = (100.0, 100.0, 5.0)
    rate_kd: Vec3 = (1.5, 1.5, 0.0)  # dimensionless: angular acceleration per measured angular acceleration
    rate_int_limit: float = 30.0  # rad/s^2, bound on each axis of the rate integral's contribution
    min_thrust_ratio: float = 0.1  # fraction of the weight: lowest collective thrust commanded
    max_thrust_ratio: float = 0.95  # fraction of params.max_thrust_n: highest collective thrust commanded

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if isinstance(value, tuple) and len(value) != 3:
                raise ValueError(f"ControllerConfig.{f.name}={value!r}: expected three values (x, y, z)")
            positive = f.name in ("pos_kp", "vel_kp", "att_kp", "rate_kp", "rate_max_rad_s", "vel_max_mps",
                                  "max_thrust_ratio")
            for v in values:
                if not (isinstance(v, (int, float)) and math.isfinite(v) and (v > 0 if positive else v >= 0)):
                    raise ValueError(f"ControllerConfig.{f.name}={value!r}: expected finite values "
                                     f"{'> 0' if positive else '>= 0'}")
        if not 0.0 < self.max_tilt_deg < 90.0:
            raise ValueError(f"ControllerConfig.max_tilt_deg={self.max_tilt_deg!r}: expected 0 < value < 90")
        if self.max_thrust_ratio > 1.0:
            raise ValueError(f"ControllerConfig.max_thrust_ratio={self.max_thrust_ratio!r}: expected <= 1")


@dataclass
class Setpoint:
    """Target for one controller call. pos None selects velocity mode (vel is then the velocity command)."""

    pos: np.ndarray | None = None  # (3,) m, world frame
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) m/s, world, feed-forward / command
    acc: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) m/s^2, world, feed-forward
    yaw: float = 0.0  # rad, heading of body x about world z
    yaw_rate: float = 0.0  # rad/s, about world z, feed-forward


class CascadedController:
    """Position/velocity/attitude/rate cascade with an X-quadrotor mixer (module docstring).

    Args:
        params: the vehicle the mixer and feed-forward terms are built for.
        config: gains and limits.

    Feed it whatever state estimate the flight has (truth, estimator, IMU gyro for the rate loop).
    """

    def __init__(self, params: QuadrotorParams | None = None, config: ControllerConfig | None = None) -> None:
        self.params = params if params is not None else QuadrotorParams()
        self.config = config if config is not None else ControllerConfig()
        prm, cfg = self.params, self.config
        self._mix_rows = [row.tolist() for row in np.linalg.inv(prm.allocation_matrix)]  # (T, tau) -> rpm^2
        self._max_w2 = prm.max_rpm**2
        self._weight = prm.mass_kg * GRAVITY_MPS2
        self._tan_tilt = math.tan(math.radians(cfg.max_tilt_deg))
        self._f_min = cfg.min_thrust_ratio * self._weight
        self._f_max = cfg.max_thrust_ratio * prm.max_thrust_n
        self.reset()

    def reset(self) -> None:
        """Clear the integrators and derivative memories (call at the start of a flight)."""
        self._vel_int = (0.0, 0.0, 0.0)
        self._rate_int = (0.0, 0.0, 0.0)
        self._prev_vel_err: tuple[float, float, float] | None = None
        self._prev_omega: tuple[float, float, float] | None = None

    def compute(self, pos: np.ndarray, vel: np.ndarray, quat: np.ndarray, omega_body: np.ndarray,
                target: Setpoint, dt: float) -> np.ndarray:
        """Motor speed commands (4,) [rpm], M1..M4, clipped to [0, max_rpm].

        Args:
            pos: (3,) m, world; ignored in velocity mode.  vel: (3,) m/s, world.
            quat: (4,) attitude (x, y, z, w).  omega_body: (3,) rad/s, body (the gyro).
            target: setpoint.  dt: s since the previous call (the integrators' step).
        """
        # Three-vectors as Python floats: at 200 Hz numpy's per-call overhead on (3,) arrays would cost
        # ten times the arithmetic.
        cfg = self.config
        vx, vy, vz = _floats(vel)
        wx, wy, wz = _floats(omega_body)

        # Position -> velocity command.
        if target.pos is None:
            cx, cy, cz = _floats(target.vel)
        else:
            px, py, pz = _floats(pos)
            tx, ty, tz = _floats(target.pos)
            fx, fy, fz = _floats(target.vel)
            kx, ky, kz = cfg.pos_kp
            cx, cy, cz = kx * (tx - px) + fx, ky * (ty - py) + fy, kz * (tz - pz) + fz
            speed = math.sqrt(cx * cx + cy * cy + cz * cz)
            if speed > cfg.vel_max_mps:
                k = cfg.vel_max_mps / speed
                cx, cy, cz = cx * k, cy * k, cz * k

        # Velocity PID -> acceleration command (world).
        ex, ey, ez = cx - vx, cy - vy, cz - vz
        ix, iy, iz = self._vel_int = _integrate(self._vel_int, cfg.vel_ki, (ex, ey, ez), dt, cfg.vel_int_limit)
        ffx, ffy, ffz = _floats(target.acc)
        kx, ky, kz = cfg.vel_kp
        ax, ay, az = kx * ex + ix + ffx, ky * ey + iy + ffy, kz * ez + iz + ffz
        if self._prev_vel_err is not None and dt > 0.0:
            (qx, qy, qz), (kx, ky, kz) = self._prev_vel_err, cfg.vel_kd
            ax, ay, az = ax + kx * (ex - qx) / dt, ay + ky * (ey - qy) / dt, az + kz * (ez - qz) / dt
        self._prev_vel_err = (ex, ey, ez)

        # Thrust vector: vertical first, then the horizontal part within the tilt and thrust limits.
        m = self.params.mass_kg
        fz = min(max(m * az + self._weight, self._f_min), self._f_max)
        fx, fy = m * ax, m * ay
        fxy = math.hypot(fx, fy)
        fxy_max = min(fz * self._tan_tilt, math.sqrt(max(self._f_max**2 - fz**2, 0.0)))
        if fxy > fxy_max:
            k = fxy_max / fxy
            fx, fy = fx * k, fy * k

        # Desired attitude R_d = [x_d y_d z_d]: z_d along the thrust, x_d as close to the heading as z_d allows.
        n = math.sqrt(fx * fx + fy * fy + fz * fz)
        zx, zy, zz = fx / n, fy / n, fz / n
        hx, hy = math.cos(target.yaw), math.sin(target.yaw)
        yx, yy, yz = -zz * hy, zz * hx, zx * hy - zy * hx  # z_d x (hx, hy, 0)
        n = math.sqrt(yx * yx + yy * yy + yz * yz)
        yx, yy, yz = yx / n, yy / n, yz / n
        xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx  # y_d x z_d
        # Current attitude R (rows r0, r1, r2) from the quaternion.
        qx, qy, qz, qw = _floats(quat)
        r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
        r10, r11, r12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
        r20, r21, r22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
        thrust = max(fx * r02 + fy * r12 + fz * r22, 0.0)  # F . z_B
        # Attitude error in the body frame, E = R^T R_d, as a rotation vector.
        e = (
            (r00 * xx + r10 * xy + r20 * xz, r00 * yx + r10 * yy + r20 * yz, r00 * zx + r10 * zy + r20 * zz),
            (r01 * xx + r11 * xy + r21 * xz, r01 * yx + r11 * yy + r21 * yz, r01 * zx + r11 * zy + r21 * zz),
            (r02 * xx + r12 * xy + r22 * xz, r02 * yx + r12 * yy + r22 * yz, r02 * zx + r12 * zy + r22 * zz),
        )
        ex, ey, ez = matrix_to_rotvec(e)

        # Attitude P -> body-rate command (+ yaw-rate feed-forward: world z in body coordinates is row r2).
        (kx, ky, kz), (mx, my, mz), ff = cfg.att_kp, cfg.rate_max_rad_s, target.yaw_rate
        cx = _clip(kx * ex + ff * r20, mx)
        cy = _clip(ky * ey + ff * r21, my)
        cz = _clip(kz * ez + ff * r22, mz)

        # Body-rate PID (D on the measured rate) -> angular acceleration -> torque J alpha + w x J w.
        ex, ey, ez = cx - wx, cy - wy, cz - wz
        ix, iy, iz = self._rate_int = _integrate(self._rate_int, cfg.rate_ki, (ex, ey, ez), dt, cfg.rate_int_limit)
        kx, ky, kz = cfg.rate_kp
        ax, ay, az = kx * ex + ix, ky * ey + iy, kz * ez + iz
        if self._prev_omega is not None and dt > 0.0:
            (ox, oy, oz), (kx, ky, kz) = self._prev_omega, cfg.rate_kd
            ax, ay, az = ax - kx * (wx - ox) / dt, ay - ky * (wy - oy) / dt, az - kz * (wz - oz) / dt
        self._prev_omega = (wx, wy, wz)
        jx, jy, jz = self.params.inertia_kg_m2
        torque = (jx * ax + wy * jz * wz - wz * jy * wy,
                  jy * ay + wz * jx * wx - wx * jz * wz,
                  jz * az + wx * jy * wy - wy * jx * wx)
        return self.mix(thrust, torque)

    def mix(self, thrust: float, torque: tuple[float, float, float] | np.ndarray) -> np.ndarray:
        """Motor speeds (4,) [rpm] giving collective thrust [N] and body torque (3,) [N m]. If a motor would
        leave [0, max_rpm], the yaw torque is reduced first (largest feasible fraction), then speeds are clipped."""
        tau_x, tau_y, tau_z = _floats(torque)
        top = self._max_w2
        base = [a * thrust + b * tau_x + c * tau_y for a, b, c, _ in self._mix_rows]
        yaw = [d * tau_z for *_, d in self._mix_rows]
        w2 = [b + y for b, y in zip(base, yaw)]
        if min(w2) < 0.0 or max(w2) > top:
            # Largest fraction s of the yaw term keeping every base + s * yaw inside [0, max_rpm^2].
            s = 1.0
            for b, y in zip(base, yaw):
                if y > 0.0:
                    s = min(s, (top - b) / y)
                elif y < 0.0:
                    s = min(s, -b / y)
            s = max(s, 0.0)
            w2 = [b + s * y for b, y in zip(base, yaw)]
        return np.array([math.sqrt(top if w > top else (w if w > 0.0 else 0.0)) for w in w2])


def _floats(v: np.ndarray | tuple | list) -> list[float]:
    """A small vector as a list of Python floats."""
    return v.tolist() if isinstance(v, np.ndarray) else [float(x) for x in v]


def _integrate(integ: tuple[float, float, float], ki: tuple[float, float, float],
               err: tuple[float, float, float], dt: float, lim: float) -> tuple[float, float, float]:
    """Anti-windup integrator step: each axis integ + ki * err * dt, clipped to +-lim."""
    (i0, i1, i2), (k0, k1, k2), (e0, e1, e2) = integ, ki, err
    return _clip(i0 + k0 * e0 * dt, lim), _clip(i1 + k1 * e1 * dt, lim), _clip(i2 + k2 * e2 * dt, lim)


def _clip(x: float, lim: float) -> float:
    """x clipped to [-lim, lim]."""
    return -lim if x < -lim else (lim if x > lim else x)


class SetpointTracker:
    """Controller callback `(t, gyro, acc, truth) -> rpm (4,)` of a motion-capture lab: the cascade on the true
    position, velocity and attitude and the gyro's body rates, towards setpoints sampled at the control rate.

    Args:
        params: the vehicle.
        setpoints: (K, 11) rows at t_k = k / rate_hz: position [m], velocity [m/s], acceleration feed-forward
            [m/s^2] (world), yaw [rad], yaw rate [rad/s]; a call at time t takes the row nearest t (the first
            before 0, the last after the table).
        rate_hz: the control rate [Hz] (the IMU's), also the integrators' step.
        config: gains and limits.

    `compiled` gives it to the compiled flight core (envs.flight_core), which then flies a whole frame in one call.
    """

    def __init__(self, params: QuadrotorParams, setpoints: np.ndarray, rate_hz: float,
                 config: ControllerConfig | None = None) -> None:
        from envs import flight_core as fc

        table = np.ascontiguousarray(setpoints, dtype=np.float64)
        if table.ndim != 2 or table.shape[1] != fc.SETPOINT_DIM or len(table) == 0 or not np.all(np.isfinite(table)):
            raise ValueError(f"SetpointTracker setpoints: expected finite (K, {fc.SETPOINT_DIM}) rows (K >= 1), "
                             f"got shape {table.shape}")
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"SetpointTracker rate_hz={rate_hz!r}: expected a finite rate > 0")
        self.controller = CascadedController(params, config)
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.table = table
        self._rows = table.tolist()  # Python floats for the per-sample call
        self._consts = fc.cascade_constants(self.controller, self.dt)

    def __call__(self, t: float, gyro: np.ndarray, acc: np.ndarray, truth: Any) -> np.ndarray:
        r = self._rows[min(max(int(round(t * self.rate_hz)), 0), len(self._rows) - 1)]
        target = Setpoint(pos=r[0:3], vel=r[3:6], acc=r[6:9], yaw=r[9], yaw_rate=r[10])
        return self.controller.compute(truth.pos, truth.vel, truth.quat, gyro, target, self.dt)

    def compiled(self) -> Any:
        """This tracker for the compiled flight core: an envs.flight_core.CompiledController."""
        from envs import flight_core as fc

        row = np.zeros(fc.ONBOARD_DIM)
        fc.cascade_state(self.controller, row)
        return fc.CompiledController(fc.CONTROLLER_TRACKER, row[None], self._consts, self.table)

    def load_compiled(self, compiled: Any, samples: np.ndarray) -> None:
        """Take back the cascade's memories the compiled run advanced (from `compiled`); the run's IMU samples
        (n, 6) are not kept (the tracker reads only each sample's gyro, in the run)."""
        from envs import flight_core as fc

        fc.load_cascade_state(self.controller, compiled.state[0].tolist())
