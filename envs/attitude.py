"""Onboard attitude filter: a Mahony complementary filter on the 200 Hz IMU, batched over envs.

Per IMU sample (Mahony, Hamel & Pflimlin 2008, "Nonlinear complementary filters on SO(3)", the
filter of the Crazyflie firmware's sensfusion6.c):

    v   = R^T e_z                         predicted direction of "up" in the body frame
    e   = (a / |a|) x v                   tilt error: the accelerometer reads +g along up when unaccelerated
    b  <- b - ki e dt                     gyro-bias estimate (integral term)
    w   = gyro - b + kp e                 corrected body rate [rad/s]
    q  <- q * Exp(w dt)

Roll and pitch are thus the gyro's, pulled towards the accelerometer's gravity direction with time
constant 1/kp; yaw is the integrated (bias-corrected) gyro alone, and `correct_yaw` pulls it towards
an external heading (the state source's yaw at 15 Hz) with gain `yaw_gain` per update.

Start-up: the drone starts at rest (Simulation.reset); over the first `bias_calibration_s` of samples
the gyro bias estimate is the running mean of the gyro, as the Crazyflie firmware averages the gyro
while still before it arms (sensors_bmi088: gyro bias found from 1024 still samples). The caller keeps
the drone still meanwhile (`calibrating`; the onboard loop holds the hover speed open loop). Samples whose
accelerometer norm is outside [acc_trust_lo, acc_trust_hi] g skip the tilt correction (free fall,
impacts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from envs.rotations import quat_to_yaw, quat_to_yaw_floats, yaw_to_quat
from estimator.constants import GRAVITY_MPS2
from estimator.rotations import quat_multiply, vector_norm


@dataclass(frozen=True)
class AttitudeConfig:
    """Mahony gains and start-up settings (units per field)."""

    # 1/s, tilt-correction gain on the accelerometer cross-product error. The Crazyflie's sensfusion6.c uses
    # twoKp = 0.8 on half the error (kp = 0.4 1/s, a 2.5 s time constant); 1.0 1/s (1 s) reconverges faster
    # after the tilt the accelerometer cannot see during sustained accelerations, at 0.2 rad/s yaw-free noise.
    kp: float = 1.0
    # 1/s^2, gyro-bias integral gain (sensfusion6.c twoKi = 0.002 on half the error, ki = 0.001 1/s^2); 0.02
    # gives the bias loop a ~7 s time constant with kp = 1.0, for the BMI088's bias random walk.
    ki: float = 0.02
    yaw_gain: float = 0.5  # dimensionless, fraction of the heading error removed per correct_yaw (15 Hz)
    # s, still period at start whose mean gyro is the initial bias (SimConfig.rest_s: 1024 samples at 1 kHz in
    # the Crazyflie firmware; the envs set it to their simulation's still period)
    bias_calibration_s: float = 1.0
    acc_trust_lo: float = 0.5  # g, accelerometer norms below this skip the tilt correction
    acc_trust_hi: float = 1.5  # g, and above this

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "bias_calibration_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"AttitudeConfig.{name}={v!r}: expected a finite value >= 0")
        if not 0.0 <= self.yaw_gain <= 1.0:
            raise ValueError(f"AttitudeConfig.yaw_gain={self.yaw_gain!r}: expected a fraction in [0, 1]")
        if not 0.0 <= self.acc_trust_lo < 1.0 < self.acc_trust_hi:
            raise ValueError(f"AttitudeConfig.acc_trust_lo={self.acc_trust_lo!r}, acc_trust_hi={self.acc_trust_hi!r}: "
                             "expected 0 <= lo < 1 < hi (g)")


class AttitudeFilter:
    """Mahony filters for `num_envs` IMUs (module docstring). `quat` (B, 4) xyzw is the current estimate,
    `bias` (B, 3) [rad/s] the gyro-bias estimate."""

    def __init__(self, config: AttitudeConfig | None = None, num_envs: int = 1) -> None:
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"AttitudeFilter num_envs={num_envs!r}: expected an int >= 1")
        self.config = config if config is not None else AttitudeConfig()
        self.num_envs = num_envs
        self.quat = np.tile([0.0, 0.0, 0.0, 1.0], (num_envs, 1))
        self.bias = np.zeros((num_envs, 3))
        self._calib_left = np.zeros(num_envs)  # s of calibration left
        self._calib_n = np.zeros(num_envs)

    def reset(self, quat: np.ndarray, env_ids: np.ndarray | None = None) -> None:
        """Start env_ids (all when None) at the known attitude quat (n, 4), bias unknown (calibrating)."""
        ids = np.arange(self.num_envs) if env_ids is None else np.asarray(env_ids, dtype=np.int64).reshape(-1)
        q = np.asarray(quat, dtype=np.float64).reshape(-1, 4)
        self.quat[ids] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        self.bias[ids] = 0.0
        self._calib_left[ids] = self.config.bias_calibration_s
        self._calib_n[ids] = 0.0

    @property
    def calibrating(self) -> np.ndarray:
        """(B,) True while an env is still in its start-up gyro-bias calibration."""
        return self._calib_left > 1e-12

    def update(self, gyro: np.ndarray, acc: np.ndarray, dt: float) -> np.ndarray:
        """One IMU sample per env, gyro [rad/s] and acc [m/s^2] (B, 3), dt [s]; returns quat (B, 4)."""
        c = self.config
        gyro = np.asarray(gyro, dtype=np.float64).reshape(self.num_envs, 3)
        acc = np.asarray(acc, dtype=np.float64).reshape(self.num_envs, 3)
        calib = self.calibrating
        if calib.any():
            self._calib_n[calib] += 1.0
            self.bias[calib] += (gyro[calib] - self.bias[calib]) / self._calib_n[calib, None]
            self._calib_left[calib] -= dt
        ki = np.where(calib, 0.0, c.ki)
        lo, hi = c.acc_trust_lo * GRAVITY_MPS2, c.acc_trust_hi * GRAVITY_MPS2
        if self.num_envs == 1:  # Python floats: numpy's per-call overhead on one env costs more than the math
            cols = [*self.quat[0].tolist(), *gyro[0].tolist(), *acc[0].tolist(), *self.bias[0].tolist(), float(ki[0])]
            q, b = _mahony_step(*cols, kp=c.kp, dt=dt, lo=lo, hi=hi, ops=_FLOAT_OPS)
        else:
            cols = [*self.quat.T, *gyro.T, *acc.T, *self.bias.T, ki]
            q, b = _mahony_step(*cols, kp=c.kp, dt=dt, lo=lo, hi=hi, ops=_ARRAY_OPS)
        self.quat = np.array(q, dtype=np.float64).T.reshape(self.num_envs, 4)
        self.bias = np.array(b, dtype=np.float64).T.reshape(self.num_envs, 3)
        return self.quat

    def correct_yaw(self, yaw: np.ndarray, env_ids: np.ndarray | None = None) -> None:
        """Pull the heading of env_ids (all when None) towards yaw [rad] (n,) by yaw_gain of the error,
        rotating about world z (roll and pitch unchanged)."""
        if self.num_envs == 1 and env_ids is None:
            self._correct_yaw_one(float(np.asarray(yaw, dtype=np.float64).reshape(-1)[0]))
            return
        ids = np.arange(self.num_envs) if env_ids is None else np.asarray(env_ids, dtype=np.int64).reshape(-1)
        err = np.asarray(yaw, dtype=np.float64).reshape(-1) - quat_to_yaw(self.quat[ids])
        err = (err + math.pi) % (2.0 * math.pi) - math.pi
        q = quat_multiply(yaw_to_quat(self.config.yaw_gain * err), self.quat[ids])
        self.quat[ids] = q / vector_norm(q, keepdims=True)

    def _correct_yaw_one(self, yaw: float) -> None:
        """correct_yaw of a one-env filter: its arithmetic in Python floats (IEEE, the same bits) and numpy's
        arctan2, sin, cos and norm on the values the batched form gives them (numpy's per-call overhead on one env
        costs more than the math)."""
        bx, by, bz, bw = self.quat[0].tolist()
        err = yaw - quat_to_yaw_floats((bx, by, bz, bw))
        err = (err + math.pi) % (2.0 * math.pi) - math.pi  # Python's float modulo is numpy's remainder
        half = 0.5 * (self.config.yaw_gain * err)
        # quat_multiply(a, b) of a = yaw_to_quat(gain * err) = (0, 0, sin, cos) and b the filter's attitude
        ax, ay, az, aw = 0.0, 0.0, float(np.sin(half)), float(np.cos(half))
        q = np.array([[aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                       aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz]])
        self.quat[0] = (q / vector_norm(q, keepdims=True))[0]


def _where_float(cond: bool, a: float, b: float) -> float:
    """np.where for one env's Python floats."""
    return a if cond else b


# (maximum, where, sin, cos) for one env's Python floats and for (B,) arrays.
_FLOAT_OPS = (max, _where_float, math.sin, math.cos)
_ARRAY_OPS = (np.maximum, np.where, np.sin, np.cos)


def _mahony_step(qx, qy, qz, qw, gx, gy, gz, ax, ay, az, bx, by, bz, ki, *, kp: float, dt: float, lo: float,
                 hi: float, ops: tuple):
    """One Mahony update (module docstring) on per-env columns: Python floats (``ops=_FLOAT_OPS``) or (B,)
    arrays (``ops=_ARRAY_OPS``). Returns ((qx, qy, qz, qw), (bx, by, bz))."""
    maximum, where, sin, cos = ops
    # up = R^T e_z, the third row of R_WB.
    ux, uy, uz = 2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
    norm = (ax * ax + ay * ay + az * az) ** 0.5
    trust = ((norm > lo) & (norm < hi)) * 1.0 / maximum(norm, 1e-9)  # 0 for untrusted samples
    ax, ay, az = ax * trust, ay * trust, az * trust
    ex, ey, ez = ay * uz - az * uy, az * ux - ax * uz, ax * uy - ay * ux  # (a / |a|) x up
    bx, by, bz = bx - ki * ex * dt, by - ki * ey * dt, bz - ki * ez * dt
    wx, wy, wz = (gx - bx + kp * ex) * dt, (gy - by + kp * ey) * dt, (gz - bz + kp * ez) * dt
    angle = (wx * wx + wy * wy + wz * wz) ** 0.5
    half = 0.5 * angle
    # Exp of the rotation vector w dt; sin(a/2)/a -> 1/2 - a^2/48 as a -> 0.
    k = where(angle > 1e-8, sin(half) / maximum(angle, 1e-12), 0.5 - angle * angle / 48.0)
    dx, dy, dz, dw = wx * k, wy * k, wz * k, cos(half)
    rx = qw * dx + qx * dw + qy * dz - qz * dy
    ry = qw * dy - qx * dz + qy * dw + qz * dx
    rz = qw * dz + qx * dy - qy * dx + qz * dw
    rw = qw * dw - qx * dx - qy * dy - qz * dz
    n = (rx * rx + ry * ry + rz * rz + rw * rw) ** 0.5
    return (rx / n, ry / n, rz / n, rw / n), (bx, by, bz)
