"""At-rest IMU calibration: the offsets a drone reads while it stands still before a flight.

Every recorded flight and every env episode starts at rest and level (DESIGN section 7: the estimator
is reset at a known pose and consumes frame 0 as its previous frame). Before frame 0 the simulation holds
the drone still for SimConfig.rest_s = 5 s while the IMU samples (the flight stack's start-up calibration,
as the Crazyflie firmware's; the env's attitude filter calibrates its gyro bias over the same samples,
envs/attitude.py). At rest the IMU should read IMU_AT_REST = (0, 0, 0) rad/s and (0, 0, +g) m/s^2, so the
mean of those samples minus IMU_AT_REST is the flight's turn-on bias (BMI088: +-1 deg/s gyro, +-20 mg
accelerometer, envs/imu.py) up to their white noise: 0.00077 m/s^2 and 0.00011 rad/s per axis over 1001
samples at 200 Hz (0.0017 m/s^2 and 0.00024 rad/s over 1 s; frame 0's 8x6 window alone, the fallback when
the samples are unknown: 0.009 m/s^2, which the drag below turns into a 0.05 m/s velocity error that grows
to 0.8 m over 15 s).

Why it matters: a quadrotor's accelerometer reads thrust and rotor drag only, and the horizontal rotor
drag, 0.17 m/s^2 per m/s of body velocity here (envs/quadrotor.py, Forster 2015), lies under the 0.20 m/s^2
turn-on bias. A bounded-memory model cannot calibrate a per-flight bias itself; with it removed, the
horizontal specific force is -0.17 v_B, a velocity measurement along axes that no ToF view can see.
A model with ``TIOFormerConfig.imu_calibration == "at_rest"`` is trained and run on calibrated windows
(estimator.train, estimator.evaluate, estimator.streaming).
"""

from __future__ import annotations

import numpy as np
import torch

from .model import GRAVITY_M_S2

# (gx, gy, gz) rad/s, (ax, ay, az) m/s^2: what a level IMU at rest reads (DESIGN section 5).
IMU_AT_REST = np.array([0.0, 0.0, 0.0, 0.0, 0.0, GRAVITY_M_S2])


def imu_rest_offset(window: np.ndarray) -> np.ndarray:
    """Offsets (..., 6) float64 of IMU samples (..., n, 6) taken at rest (a frame's 8x6 window or the raw
    samples of the start-up period): their mean minus IMU_AT_REST."""
    w = np.asarray(window, dtype=np.float64)
    if w.ndim < 2 or w.shape[-1] != IMU_AT_REST.size:
        raise ValueError(f"IMU window must have shape (..., samples, 6), got {w.shape}")
    if not np.isfinite(w).all():
        raise ValueError("IMU window taken at rest holds non-finite values")
    return w.mean(axis=-2) - IMU_AT_REST


def calibrate(imu: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """IMU windows (*F, ..., 8, 6) minus their flight's offsets (*F, 6): each flight's offset is removed from
    every window of it (e.g. windows (B, T, 8, 6) and offsets (B, 6))."""
    lead = tuple(offset.shape[:-1])
    if offset.shape[-1:] != imu.shape[-1:] or imu.dim() < offset.dim() + 1 or tuple(imu.shape[:len(lead)]) != lead:
        raise ValueError(f"IMU offsets {tuple(offset.shape)} do not match windows {tuple(imu.shape)}")
    shape = lead + (1,) * (imu.dim() - offset.dim()) + tuple(offset.shape[-1:])
    return imu - offset.to(imu.dtype).reshape(shape)


def model_imu(imu: torch.Tensor, offset: torch.Tensor, calibration: str) -> torch.Tensor:
    """The IMU windows as a model whose TIOFormerConfig.imu_calibration is `calibration` takes them:
    unchanged for ``none``, through :func:`calibrate` for ``at_rest``."""
    if calibration == "none":
        return imu
    if calibration == "at_rest":
        return calibrate(imu, offset)
    raise ValueError(f"unknown imu_calibration {calibration!r}; expected 'none' or 'at_rest'")
