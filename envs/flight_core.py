"""The compiled flight core: the quadrotor's rigid-body dynamics and its IMU, advanced for a batch of envs.

One call of `FlightCore.fly` advances every env of a batch by a run of 600 Hz physics steps (up to a whole
15 Hz frame, docs/design.md section 3) in compiled code (numba, `cache=True`: a process after the first loads
the machine code from disk), and takes the 200 Hz IMU samples that fall in the run. Arrays carry a leading env
axis; a Simulation is a batch of one.

The equations and parameters are those of the pybullet-integrated path (envs.quadrotor, envs.imu, envs.air),
which stays in the code as this core's test oracle (`Simulation(dynamics="pybullet")`):

- Motors (Quadrotor.apply): w <- c + (w - c) exp(-dt / tau), c clipped to [0, max_rpm]; thrust and body
  torques from the per-flight allocation rows (QuadrotorParams.allocation_matrix with Quadrotor.vary's
  per-rotor spread) on w^2; rotor drag F_B = -diag(k_xy, k_xy, k_z) sum(w) v_B on the airspeed v_B in the body
  frame, v_B taken at the last IMU sample (attitude, velocity) against the air velocity after it (AirCurrent).
- Rigid body: integrated exactly as Bullet integrates a pybullet body without links (a btMultiBody base;
  bullet3 src/BulletDynamics/Featherstone/btMultiBody.cpp, computeAccelerationsArticulatedBodyAlgorithmMultiDof
  and stepPositionsMultiDof, as called once per stepSimulation by btMultiBodyDynamicsWorld): semi-implicit
  Euler. With omega_B = R^T omega_W,
      v_W     <- v_W + dt (R F_B / m + g_W)
      omega_W <- omega_W + dt R J^-1 (tau_B - omega_B x J omega_B)
  each coordinate clamped to +-100 (btMultiBody's m_maxCoordinateVelocity), then with the new velocities
      p <- p + dt v_W,   q <- normalize(Exp(omega_W dt) q)
  where Exp is Bullet's: the angle limited to pi/4 per step and sin(a/2)/a by its Taylor series below
  a = 0.001 rad/s. No damping (Quadrotor sets pybullet's to zero) and no contacts: pybullet stays the world
  and finds them (the Simulation places the body at each IMU sample and asks it).
- Before frame 0 (step <= 0) the body is held at its start pose after every step, as Simulation does.
- IMU (Imu.measure): at each step k with k % steps_per_imu == 0, the specific force R^T ((v_k - v_{k-1}) /
  dt - g_W) (the acceleration of the last physics step; zero at a flight's first sample), the lever arm, the
  per-flight sensitivity matrices, bias and white noise, temperature drift, rotor vibration through the
  firmware's Butterworth filters, the bias random walk and saturation; then the air velocity's Gauss-Markov
  step. The white noise, random walk and air draws come in from the caller (`noise`), drawn from the
  flight's generator in the order the oracle draws them, so a seed flies the same flight on both paths.
- Controllers (optional, `fly(controller=...)`, a CompiledController): envs.onboard.OnboardLoop's per-sample
  work (the start-up calibration's gyro mean and hover hold, the Mahony filter of envs.attitude, the velocity
  filter's IMU propagation or the held source velocity, the reference shaper, the cascade and the mixer of
  envs.controller), or envs.controller.SetpointTracker's (the cascade on the truth towards a setpoint table),
  commands the motors at each sample, so a whole frame, or the whole start-up, is one call. The onboard loop's
  frame-rate work (the action, the state source's update, the velocity filter's correction) stays in Python,
  between calls; the Python controllers are this part's test oracle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from envs.air import AirConfig, AirCurrent
from envs.imu import Imu, ImuConfig, _butterworth
from envs.quadrotor import QuadrotorParams, QuadState
from envs.rotations import matrix_to_rotvec9
from estimator.constants import GRAVITY_MPS2

# btMultiBody::m_maxCoordinateVelocity: Bullet clamps each base velocity coordinate to this after every update.
BULLET_MAX_COORDINATE_VELOCITY = 100.0  # m/s and rad/s
# btMultiBody.cpp's ANGULAR_MOTION_THRESHOLD (0.5 SIMD_HALF_PI): the most a body turns in one step.
BULLET_ANGULAR_MOTION_THRESHOLD = 0.25 * math.pi  # rad

# Columns of `FlightCore.body` (B, 13): the rigid-body state, world frame, as Bullet holds it.
POS, QUAT, VEL, OMEGA = slice(0, 3), slice(3, 7), slice(7, 10), slice(10, 13)  # m, xyzw, m/s, rad/s (world)
# Columns of `FlightCore.aux` (B, 14): what the loop carries between steps.
PREV_VEL, DRAG_VB, AIR, PREV_RATE = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
FRESH, HAS_PREV_RATE = 12, 13  # 1.0: the next sample is a flight's first; the IMU holds a previous body rate
# Columns of `FlightCore.coef` (B, 18): the flight's vehicle coefficients (Quadrotor.vary).
ALLOC, DRAG_XY, DRAG_Z = slice(0, 16), 16, 17  # 4x4 row-major allocation rows; kg/rad x (rad/s)/rpm
# Columns of a truth row (FlightCore.fly's `truth`, (B, S, 13)): pos, quat (as pybullet reports it), vel (world), body
# rate (body).
TRUTH_DIM = 13
# Per-sample random draws (FlightCore.fly's `noise`, (B, S, 15)): gyro white, acc white, gyro bias walk, acc
# bias walk (standard normal, Imu.measure's (4, 3) draw) and the air process's three.
NOISE_DIM = 15

# Indices of `FlightCore.consts`.
(_MASS, _IXX, _IYY, _IZZ, _MAX_RPM, _LAG_KEEP, _DT, _G, _SIG_GW, _SIG_AW, _SIG_GB, _SIG_AB, _GYRO_SAT, _ACC_SAT,
 _LEVER_X, _LEVER_Y, _LEVER_Z, _IMU_RATE, _IMU_DT, _WARM_DK, _WARM_TAU, _VIB_ACC, _VIB_GYRO, _VIB_AXIAL, _VIB_REF,
 _SENSOR_RATE, _ACC_B0, _ACC_A1, _ACC_A2, _GYRO_B0, _GYRO_A1, _GYRO_A2, _NOISE_SCALE, _AIR_KEEP, _AIR_KICK_X,
 _AIR_KICK_Y, _AIR_KICK_Z, _STOCHASTIC, _IN_FLIGHT, _VIBRATES, _HAS_LEVER, _ACC_LPF, _GYRO_LPF, _AIR_MOVES,
 _N_IMU, _MAX_COORD, _PHYSICS_HZ, _N_CONSTS) = range(48)

_SPIN = (1.0, -1.0, 1.0, -1.0)  # propeller spin about body +z, M1..M4 (QuadrotorParams.spin_directions)


@numba.njit(cache=True, nogil=True, inline="always")
def _to_body(qx, qy, qz, qw, vx, vy, vz):
    """R^T v for a unit quaternion (x, y, z, w): envs.rotations.rotate_to_body's expression."""
    return ((1 - 2 * (qy * qy + qz * qz)) * vx + 2 * (qx * qy + qw * qz) * vy + 2 * (qx * qz - qw * qy) * vz,
            2 * (qx * qy - qw * qz) * vx + (1 - 2 * (qx * qx + qz * qz)) * vy + 2 * (qy * qz + qw * qx) * vz,
            2 * (qx * qz + qw * qy) * vx + 2 * (qy * qz - qw * qx) * vy + (1 - 2 * (qx * qx + qy * qy)) * vz)


@numba.njit(cache=True, nogil=True, inline="always")
def _to_world(qx, qy, qz, qw, vx, vy, vz):
    """R v for a unit quaternion (x, y, z, w)."""
    return ((1 - 2 * (qy * qy + qz * qz)) * vx + 2 * (qx * qy - qw * qz) * vy + 2 * (qx * qz + qw * qy) * vz,
            2 * (qx * qy + qw * qz) * vx + (1 - 2 * (qx * qx + qz * qz)) * vy + 2 * (qy * qz - qw * qx) * vz,
            2 * (qx * qz - qw * qy) * vx + 2 * (qy * qz + qw * qx) * vy + (1 - 2 * (qx * qx + qy * qy)) * vz)


@numba.njit(cache=True, nogil=True)
def _reported_quat(qx, qy, qz, qw):
    """The quaternion pybullet reports for a body at attitude q: q through btTransform's rotation matrix and back
    (btMatrix3x3::setRotation, then getRotation, bullet3 src/LinearMath/btMatrix3x3.h, double precision), as
    getBasePositionAndOrientation returns it. The same rotation as q; the sign is the one Bullet's extraction
    picks, so the reported quaternion jumps between q and -q where its branch changes."""
    s = 2.0 / (qx * qx + qy * qy + qz * qz + qw * qw)
    xs, ys, zs = qx * s, qy * s, qz * s
    wx, wy, wz = qw * xs, qw * ys, qw * zs
    xx, xy, xz = qx * xs, qx * ys, qx * zs
    yy, yz, zz = qy * ys, qy * zs, qz * zs
    m = np.empty((3, 3))
    m[0, 0], m[0, 1], m[0, 2] = 1.0 - (yy + zz), xy - wz, xz + wy
    m[1, 0], m[1, 1], m[1, 2] = xy + wz, 1.0 - (xx + zz), yz - wx
    m[2, 0], m[2, 1], m[2, 2] = xz - wy, yz + wx, 1.0 - (xx + yy)
    t = np.empty(4)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        r = math.sqrt(trace + 1.0)
        t[3] = r * 0.5
        r = 0.5 / r
        t[0] = (m[2, 1] - m[1, 2]) * r
        t[1] = (m[0, 2] - m[2, 0]) * r
        t[2] = (m[1, 0] - m[0, 1]) * r
    else:
        if m[0, 0] < m[1, 1]:
            i = 2 if m[1, 1] < m[2, 2] else 1
        else:
            i = 2 if m[0, 0] < m[2, 2] else 0
        j = (i + 1) % 3
        k = (i + 2) % 3
        r = math.sqrt(m[i, i] - m[j, j] - m[k, k] + 1.0)
        t[i] = r * 0.5
        r = 0.5 / r
        t[3] = (m[k, j] - m[j, k]) * r
        t[j] = (m[j, i] + m[i, j]) * r
        t[k] = (m[k, i] + m[i, k]) * r
    return t[0], t[1], t[2], t[3]


@numba.njit(cache=True, nogil=True)
def _physics_step(b, body, rotor, aux, coef, consts, cmd):
    """One physics step of env b: motors towards cmd (4,) [rpm], the wrench, Bullet's integration."""
    keep, top, dt = consts[_LAG_KEEP], consts[_MAX_RPM], consts[_DT]
    w_sum = 0.0
    thrust = 0.0
    tx = 0.0
    ty = 0.0
    tz = 0.0
    for i in range(4):
        c = cmd[i]
        c = 0.0 if c < 0.0 else (top if c > top else c)
        w = c + (rotor[b, i] - c) * keep
        rotor[b, i] = w
        w2 = w * w
        thrust += coef[b, i] * w2
        tx += coef[b, 4 + i] * w2
        ty += coef[b, 8 + i] * w2
        tz += coef[b, 12 + i] * w2
        w_sum += w
    kxy = -coef[b, DRAG_XY] * w_sum
    fbx = kxy * aux[b, 3]
    fby = kxy * aux[b, 4]
    fbz = thrust - coef[b, DRAG_Z] * w_sum * aux[b, 5]

    qx, qy, qz, qw = body[b, 3], body[b, 4], body[b, 5], body[b, 6]
    m = consts[_MASS]
    fwx, fwy, fwz = _to_world(qx, qy, qz, qw, fbx, fby, fbz)
    ixx, iyy, izz = consts[_IXX], consts[_IYY], consts[_IZZ]
    ox, oy, oz = _to_body(qx, qy, qz, qw, body[b, 10], body[b, 11], body[b, 12])
    # J^-1 (tau - omega x J omega), body frame
    ax = (tx - (oy * izz * oz - oz * iyy * oy)) / ixx
    ay = (ty - (oz * ixx * ox - ox * izz * oz)) / iyy
    az = (tz - (ox * iyy * oy - oy * ixx * ox)) / izz
    awx, awy, awz = _to_world(qx, qy, qz, qw, ax, ay, az)
    lim = consts[_MAX_COORD]
    acc = (fwx / m, fwy / m, fwz / m - consts[_G])
    alpha = (awx, awy, awz)
    for k in range(3):
        v = body[b, 10 + k] + alpha[k] * dt
        body[b, 10 + k] = -lim if v < -lim else (lim if v > lim else v)
    for k in range(3):
        v = body[b, 7 + k] + acc[k] * dt
        body[b, 7 + k] = -lim if v < -lim else (lim if v > lim else v)
    for k in range(3):
        body[b, k] += dt * body[b, 7 + k]

    # q <- Exp(omega_W dt) q (btMultiBody::stepPositionsMultiDof on the base's world-to-local quaternion)
    wx, wy, wz = body[b, 10], body[b, 11], body[b, 12]
    angle = math.sqrt(wx * wx + wy * wy + wz * wz)
    if angle * dt > BULLET_ANGULAR_MOTION_THRESHOLD:
        angle = 0.5 * (0.5 * math.pi) / dt
    if angle < 0.001:
        s = 0.5 * dt - (dt * dt * dt) * 0.020833333333 * angle * angle
    else:
        s = math.sin(0.5 * angle * dt) / angle
    dx, dy, dz, dw = wx * s, wy * s, wz * s, math.cos(angle * dt * 0.5)
    rx = dw * qx + dx * qw + dy * qz - dz * qy
    ry = dw * qy - dx * qz + dy * qw + dz * qx
    rz = dw * qz + dx * qy - dy * qx + dz * qw
    rw = dw * qw - dx * qx - dy * qy - dz * qz
    n = math.sqrt(rx * rx + ry * ry + rz * rz + rw * rw)
    body[b, 3] = rx / n
    body[b, 4] = ry / n
    body[b, 5] = rz / n
    body[b, 6] = rw / n


@numba.njit(cache=True, nogil=True)
def _response(b0, a1, a2, on, f_hz, rate_hz):
    """Complex response of the firmware's 2nd-order Butterworth at f_hz (envs.imu._response); 1 when off."""
    if on == 0.0:
        return 1.0 + 0.0j
    zi = np.exp(-2j * math.pi * f_hz / rate_hz)
    one = 1.0 + zi
    return b0 * (one * one) / (1.0 + a1 * zi + a2 * zi * zi)


@numba.njit(cache=True, nogil=True)
def _sample(b, body, rotor, aux, consts, imu_bias, imu_matrix, imu_temp, imu_elapsed, imu_rotor, noise_row,
            out_imu, out_truth):
    """The IMU sample of env b at the current step (Imu.measure's model) into out_imu (6,) (gyro, acc) and the
    truth into out_truth (13,); then the air velocity's step and the drag's airspeed for the steps after."""
    qx, qy, qz, qw = body[b, 3], body[b, 4], body[b, 5], body[b, 6]
    if aux[b, FRESH] != 0.0:
        ax = 0.0
        ay = 0.0
        az = 0.0
        aux[b, FRESH] = 0.0
    else:
        hz = 1.0 / consts[_DT]
        ax = (body[b, 7] - aux[b, 0]) * hz
        ay = (body[b, 8] - aux[b, 1]) * hz
        az = (body[b, 9] - aux[b, 2]) * hz
    fx, fy, fz = _to_body(qx, qy, qz, qw, ax, ay, az + consts[_G])
    wx, wy, wz = _to_body(qx, qy, qz, qw, body[b, 10], body[b, 11], body[b, 12])
    out_truth[0] = body[b, 0]
    out_truth[1] = body[b, 1]
    out_truth[2] = body[b, 2]
    out_truth[3], out_truth[4], out_truth[5], out_truth[6] = _reported_quat(qx, qy, qz, qw)
    out_truth[7] = body[b, 7]
    out_truth[8] = body[b, 8]
    out_truth[9] = body[b, 9]
    out_truth[10] = wx
    out_truth[11] = wy
    out_truth[12] = wz

    if consts[_HAS_LEVER] != 0.0:
        rx, ry, rz = consts[_LEVER_X], consts[_LEVER_Y], consts[_LEVER_Z]
        wr = wx * rx + wy * ry + wz * rz
        ww = wx * wx + wy * wy + wz * wz
        fx += wx * wr - rx * ww
        fy += wy * wr - ry * ww
        fz += wz * wr - rz * ww
        if aux[b, HAS_PREV_RATE] != 0.0:
            rate = consts[_IMU_RATE]
            alx = (wx - aux[b, 9]) * rate
            aly = (wy - aux[b, 10]) * rate
            alz = (wz - aux[b, 11]) * rate
            fx += aly * rz - alz * ry
            fy += alz * rx - alx * rz
            fz += alx * ry - aly * rx
    aux[b, 9] = wx
    aux[b, 10] = wy
    aux[b, 11] = wz
    aux[b, HAS_PREV_RATE] = 1.0

    omega = (wx, wy, wz)
    force = (fx, fy, fz)
    gyro = np.empty(3)
    acc = np.empty(3)
    if consts[_STOCHASTIC] != 0.0:
        sg, sa = consts[_SIG_GW], consts[_SIG_AW]
        if consts[_IN_FLIGHT] != 0.0:
            warm = consts[_WARM_DK] * (1.0 - math.exp(-imu_elapsed[b] / consts[_WARM_TAU]))
            for r in range(3):
                g = 0.0
                a = 0.0
                for c in range(3):
                    g += imu_matrix[b, 0, r, c] * omega[c]
                    a += imu_matrix[b, 1, r, c] * force[c]
                gyro[r] = g + (imu_bias[b, 0, r] + noise_row[r] * sg) + imu_temp[b, 0, r] * warm
                acc[r] = a + (imu_bias[b, 1, r] + noise_row[3 + r] * sa) + imu_temp[b, 1, r] * warm
            imu_elapsed[b] += consts[_IMU_DT]
            if consts[_VIBRATES] != 0.0:
                dt_imu = consts[_IMU_DT]
                ref = consts[_VIB_REF]
                ratio = consts[_VIB_AXIAL]
                sensor = consts[_SENSOR_RATE]
                for i in range(4):
                    rpm = rotor[b, i]
                    w = rpm * (2.0 * math.pi / 60.0)
                    ph = np.mod(imu_rotor[b, 1, i] + _SPIN[i] * w * dt_imu, 2.0 * math.pi)
                    imu_rotor[b, 1, i] = ph
                    level = imu_rotor[b, 0, i] * (rpm / ref) ** 2 * consts[_NOISE_SCALE]
                    f_hz = w / (2.0 * math.pi)
                    axial = imu_rotor[b, 2, i]
                    ra = _response(consts[_ACC_B0], consts[_ACC_A1], consts[_ACC_A2], consts[_ACC_LPF], f_hz, sensor)
                    amp = consts[_VIB_ACC] * level * abs(ra)
                    th = ph + math.atan2(ra.imag, ra.real)
                    acc[0] += amp * math.cos(th)
                    acc[1] += amp * math.sin(th)
                    acc[2] += ratio * amp * math.cos(th + axial)
                    rg = _response(consts[_GYRO_B0], consts[_GYRO_A1], consts[_GYRO_A2], consts[_GYRO_LPF], f_hz,
                                   sensor)
                    amp = consts[_VIB_GYRO] * level * abs(rg)
                    th = ph + 0.5 * math.pi + math.atan2(rg.imag, rg.real)
                    gyro[0] += amp * math.cos(th)
                    gyro[1] += amp * math.sin(th)
                    gyro[2] += ratio * amp * math.cos(th + axial)
        else:
            for r in range(3):
                gyro[r] = omega[r] + imu_bias[b, 0, r] + noise_row[r] * sg
                acc[r] = force[r] + imu_bias[b, 1, r] + noise_row[3 + r] * sa
        for r in range(3):
            imu_bias[b, 0, r] += noise_row[6 + r] * consts[_SIG_GB]
            imu_bias[b, 1, r] += noise_row[9 + r] * consts[_SIG_AB]
    else:
        for r in range(3):
            gyro[r] = omega[r]
            acc[r] = force[r]
    gs, sa_ = consts[_GYRO_SAT], consts[_ACC_SAT]
    for r in range(3):
        g = gyro[r]
        out_imu[r] = min(max(g, -gs), gs)
        a = acc[r]
        out_imu[3 + r] = min(max(a, -sa_), sa_)

    if consts[_AIR_MOVES] != 0.0:
        aux[b, 6] = consts[_AIR_KEEP] * aux[b, 6] + consts[_AIR_KICK_X] * noise_row[12]
        aux[b, 7] = consts[_AIR_KEEP] * aux[b, 7] + consts[_AIR_KICK_Y] * noise_row[13]
        aux[b, 8] = consts[_AIR_KEEP] * aux[b, 8] + consts[_AIR_KICK_Z] * noise_row[14]
    vbx, vby, vbz = _to_body(qx, qy, qz, qw, body[b, 7] - aux[b, 6], body[b, 8] - aux[b, 7], body[b, 9] - aux[b, 8])
    aux[b, 3] = vbx
    aux[b, 4] = vby
    aux[b, 5] = vbz


@numba.njit(cache=True, nogil=True)
def _fly(body, rotor, aux, coef, consts, imu_bias, imu_matrix, imu_temp, imu_elapsed, imu_rotor, cmd, hold, step0,
         n_steps, sample_first, noise, out_imu, out_truth, out_pose, n_samples, ctrl_kind, ctrl_state, ctrl_consts,
         ctrl_table):
    """Advance every env b by n_steps physics steps from its step step0[b] (see FlightCore.fly); a compiled
    controller (ctrl_kind CONTROLLER_ONBOARD or CONTROLLER_TRACKER) on ctrl_state[b] sets cmd[b] at each sample."""
    n_imu = int(consts[_N_IMU])
    physics_hz = int(consts[_PHYSICS_HZ])
    for b in range(body.shape[0]):
        s = 0
        if sample_first[b]:
            _sample(b, body, rotor, aux, consts, imu_bias, imu_matrix, imu_temp, imu_elapsed, imu_rotor,
                    noise[b, s], out_imu[b, s], out_truth[b, s])
            s += 1
        step = step0[b]
        for k in range(n_steps):
            _physics_step(b, body, rotor, aux, coef, consts, cmd[b])
            step += 1
            if step <= 0:  # the still start-up period: held at the start pose
                for j in range(7):
                    body[b, j] = hold[b, j]
                for j in range(7, 13):
                    body[b, j] = 0.0
            r = step % n_imu
            if r == n_imu - 1:
                aux[b, 0] = body[b, 7]
                aux[b, 1] = body[b, 8]
                aux[b, 2] = body[b, 9]
            elif r == 0:
                _sample(b, body, rotor, aux, consts, imu_bias, imu_matrix, imu_temp, imu_elapsed, imu_rotor,
                        noise[b, s], out_imu[b, s], out_truth[b, s])
                if ctrl_kind == CONTROLLER_ONBOARD:
                    _onboard_step(ctrl_state[b], ctrl_consts, step / physics_hz, out_imu[b, s], cmd[b])
                elif ctrl_kind == CONTROLLER_TRACKER:
                    _track_step(ctrl_state[b], ctrl_consts, ctrl_table, consts[_IMU_RATE], step / physics_hz,
                                out_truth[b, s], out_imu[b, s], cmd[b])
                s += 1
            for j in range(7):
                out_pose[b, k, j] = body[b, j]
        n_samples[b] = s


# Which compiled controller commands the motors in a core run (FlightCore.fly's `controller`).
CONTROLLER_NONE, CONTROLLER_ONBOARD, CONTROLLER_TRACKER = 0, 1, 2


@dataclass
class CompiledController:
    """A controller flown inside the core: kind (CONTROLLER_ONBOARD: envs.onboard.OnboardLoop; CONTROLLER_TRACKER:
    envs.controller.SetpointTracker), its state rows (B, ONBOARD_DIM) (advanced in place), constants
    (ONBOARD_CONSTS,) and, for the tracker, its setpoint table (K, SETPOINT_DIM) at the IMU rate."""

    kind: int
    state: np.ndarray
    constants: np.ndarray
    table: np.ndarray | None = None


def cascade_constants(ctrl: Any, dt: float) -> np.ndarray:
    """(ONBOARD_CONSTS,) with the OC_ fields of a CascadedController ctrl (gains, limits, vehicle, mixer) and the
    control period dt [s]; the onboard loop's own fields are left zero."""
    c = np.zeros(ONBOARD_CONSTS)
    cfg, prm = ctrl.config, ctrl.params
    c[OC_DT] = dt
    for name, at in (("pos_kp", OC_POS_KP), ("vel_kp", OC_VEL_KP), ("vel_ki", OC_VEL_KI), ("vel_kd", OC_VEL_KD),
                     ("att_kp", OC_ATT_KP), ("rate_max_rad_s", OC_RATE_MAX), ("rate_kp", OC_RATE_KP),
                     ("rate_ki", OC_RATE_KI), ("rate_kd", OC_RATE_KD)):
        c[at:at + 3] = getattr(cfg, name)
    c[OC_VEL_INT_LIM], c[OC_VEL_MAX], c[OC_RATE_INT_LIM] = cfg.vel_int_limit, cfg.vel_max_mps, cfg.rate_int_limit
    c[OC_MASS], c[OC_WEIGHT], c[OC_TAN_TILT] = prm.mass_kg, ctrl._weight, ctrl._tan_tilt
    c[OC_F_MIN], c[OC_F_MAX] = ctrl._f_min, ctrl._f_max
    c[OC_INERTIA:OC_INERTIA + 3] = prm.inertia_kg_m2
    c[OC_MIX:OC_MIX + 16] = np.array(ctrl._mix_rows).reshape(16)
    c[OC_MAX_W2] = ctrl._max_w2
    return c


def cascade_state(ctrl: Any, row: np.ndarray) -> None:
    """Write a CascadedController's memories (integrators, previous errors) into a state row's OB_ columns."""
    row[OB_VEL_INT:OB_VEL_INT + 3] = ctrl._vel_int
    row[OB_RATE_INT:OB_RATE_INT + 3] = ctrl._rate_int
    if ctrl._prev_vel_err is not None:
        row[OB_PREV_VEL_ERR:OB_PREV_VEL_ERR + 3] = ctrl._prev_vel_err
        row[OB_HAS_PREV_VEL_ERR] = 1.0
    if ctrl._prev_omega is not None:
        row[OB_PREV_OMEGA:OB_PREV_OMEGA + 3] = ctrl._prev_omega
        row[OB_HAS_PREV_OMEGA] = 1.0


def load_cascade_state(ctrl: Any, r: list[float]) -> None:
    """Take a CascadedController's memories back from a state row (as a list of floats)."""
    ctrl._vel_int = tuple(r[OB_VEL_INT:OB_VEL_INT + 3])
    ctrl._rate_int = tuple(r[OB_RATE_INT:OB_RATE_INT + 3])
    if r[OB_HAS_PREV_VEL_ERR]:
        ctrl._prev_vel_err = tuple(r[OB_PREV_VEL_ERR:OB_PREV_VEL_ERR + 3])
    if r[OB_HAS_PREV_OMEGA]:
        ctrl._prev_omega = tuple(r[OB_PREV_OMEGA:OB_PREV_OMEGA + 3])


def _consts(quad: QuadrotorParams, imu: ImuConfig, air: AirConfig, physics_hz: int) -> np.ndarray:
    """The constant vector of the kernels from the configurations (indices _MASS ... above)."""
    c = np.zeros(_N_CONSTS)
    dt = 1.0 / physics_hz
    c[_MASS], (c[_IXX], c[_IYY], c[_IZZ]) = quad.mass_kg, quad.inertia_kg_m2
    c[_MAX_RPM], c[_LAG_KEEP], c[_DT], c[_G] = quad.max_rpm, math.exp(-dt / quad.motor_tau_s), dt, GRAVITY_MPS2
    probe = Imu(imu, num_envs=1)  # its derived constants: one place computes them
    c[_SIG_GW], c[_SIG_AW] = imu.gyro_sigma_d, imu.acc_sigma_d
    c[_SIG_GB], c[_SIG_AB] = probe._rw_gyro, probe._rw_acc
    c[_GYRO_SAT], c[_ACC_SAT] = imu.gyro_saturation, imu.acc_saturation
    c[_LEVER_X], c[_LEVER_Y], c[_LEVER_Z] = imu.lever_arm_m
    c[_IMU_RATE], c[_IMU_DT] = imu.rate_hz, imu.dt_s
    c[_WARM_DK], c[_WARM_TAU] = imu.warmup_delta_k, imu.warmup_tau_s
    c[_VIB_ACC], c[_VIB_GYRO], c[_VIB_AXIAL] = imu.vibration_acc_mps2, imu.vibration_gyro_rad_s, imu.vibration_axial_ratio
    c[_VIB_REF], c[_SENSOR_RATE], c[_NOISE_SCALE] = imu.vibration_ref_rpm, imu.sensor_rate_hz, imu.noise_scale
    for on, base, cutoff in ((_ACC_LPF, _ACC_B0, imu.acc_lpf_hz), (_GYRO_LPF, _GYRO_B0, imu.gyro_lpf_hz)):
        coeffs = _butterworth(cutoff, imu.sensor_rate_hz)
        if coeffs is not None:
            c[on] = 1.0
            c[base:base + 3] = coeffs
    current = AirCurrent(air, imu.dt_s)
    c[_AIR_KEEP], (c[_AIR_KICK_X], c[_AIR_KICK_Y], c[_AIR_KICK_Z]) = current._keep, current._kick
    c[_STOCHASTIC], c[_IN_FLIGHT] = float(probe._stochastic), float(probe._in_flight)
    c[_VIBRATES], c[_HAS_LEVER], c[_AIR_MOVES] = float(imu.vibrates), float(probe._has_lever), float(not air.still)
    c[_N_IMU] = int(round(physics_hz / imu.rate_hz))
    c[_MAX_COORD] = BULLET_MAX_COORDINATE_VELOCITY
    c[_PHYSICS_HZ] = physics_hz
    return c


class FlightCore:
    """The rigid bodies and IMUs of `num_envs` quadrotors (module docstring), state in arrays with a leading env
    axis: `body` (B, 13) pos, quat xyzw, vel, omega (world), `rotor` (B, 4) rpm, `aux` (B, 14) the loop's
    carried values, `coef` (B, 18) each flight's allocation rows and drag coefficients.

    The IMU's per-flight state (turn-on and walking biases, sensitivity matrices, temperature coefficients, flight
    clock, rotor vibration amplitudes and phases) lives here too; `load_imu` copies what Imu.reset drew."""

    def __init__(self, quad: QuadrotorParams, imu: ImuConfig, air: AirConfig, physics_hz: int,
                 num_envs: int = 1) -> None:
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"FlightCore num_envs={num_envs!r}: expected an int >= 1")
        if physics_hz % imu.rate_hz:
            raise ValueError(f"FlightCore physics_hz={physics_hz!r}: expected a multiple of imu rate_hz={imu.rate_hz}")
        self.num_envs = num_envs
        self.params, self.imu_config, self.air_config = quad, imu, air
        self.steps_per_imu = int(round(physics_hz / imu.rate_hz))
        self.consts = _consts(quad, imu, air, physics_hz)
        b = num_envs
        self.body = np.zeros((b, 13))
        self.body[:, 6] = 1.0
        self.rotor = np.zeros((b, 4))
        self.aux = np.zeros((b, 14))
        self.coef = np.zeros((b, 18))
        self.imu_bias = np.zeros((b, 2, 3))  # rad/s, m/s^2: gyro, accelerometer
        self.imu_matrix = np.broadcast_to(np.eye(3), (b, 2, 3, 3)).copy()  # sensitivity I + S + C
        self.imu_temp = np.zeros((b, 2, 3))  # rad/s/K, m/s^2/K
        self.imu_elapsed = np.zeros(b)  # s since the IMU's reset
        self.imu_rotor = np.zeros((b, 3, 4))  # amplitude factor, phase [rad], axial phase offset [rad]
        self.hold = np.zeros((b, 7))
        self.hold[:, 6] = 1.0
        self._noise_width = 12 * int(self.consts[_STOCHASTIC]) + 3 * int(self.consts[_AIR_MOVES])

    def reset(self, env: int, pos: np.ndarray, quat: np.ndarray, rpm: float, alloc: np.ndarray,
              drag_xy: float, drag_z: float, air: np.ndarray, imu: Imu) -> None:
        """Start env's flight at rest at pos [m] and quat (x, y, z, w) (also its hold pose before frame 0), rotor
        speeds rpm, the flight's allocation rows alloc (4, 4) and drag coefficients [kg/rad x (rad/s)/rpm], the
        air velocity air (3,) [m/s] and the IMU state imu (row 0 of a one-env Imu) has just drawn."""
        q = np.asarray(quat, dtype=np.float64)
        q = q / np.linalg.norm(q)
        self.body[env] = 0.0
        self.body[env, POS] = pos
        self.body[env, QUAT] = q
        self.hold[env] = self.body[env, :7]
        self.rotor[env] = min(max(float(rpm), 0.0), self.params.max_rpm)
        self.coef[env, ALLOC] = np.asarray(alloc, dtype=np.float64).reshape(16)
        self.coef[env, DRAG_XY], self.coef[env, DRAG_Z] = drag_xy, drag_z
        self.aux[env, :12] = 0.0
        self.aux[env, AIR] = air
        self.aux[env, FRESH] = 1.0
        self.aux[env, HAS_PREV_RATE] = 0.0  # as Imu.reset: the lever arm's rate difference starts afresh
        self.load_imu(env, imu)

    def load_imu(self, env: int, imu: Imu) -> None:
        """Copy row 0 of a one-env Imu's per-flight state (what its reset drew) into env."""
        self.imu_bias[env] = (imu.bias_gyro[0], imu.bias_acc[0])
        self.imu_matrix[env] = (imu.gyro_matrix[0], imu.acc_matrix[0])
        self.imu_temp[env] = (imu._temp_gyro[0], imu._temp_acc[0])
        self.imu_elapsed[env] = imu._elapsed[0]
        self.imu_rotor[env] = (imu._rotor_amp[0], imu._rotor_phase[0], imu._rotor_axial_phase[0])

    def state(self, env: int) -> QuadState:
        """The true state of env now: position, attitude (as pybullet reports it, `_reported_quat`), world velocity,
        body rate (copies)."""
        b = self.body[env]
        q = b[QUAT]
        return QuadState(b[POS].copy(), np.array(_reported_quat(q[0], q[1], q[2], q[3])), b[VEL].copy(),
                         np.array(_to_body(q[0], q[1], q[2], q[3], b[10], b[11], b[12])))

    def set_air(self, env: int, air: np.ndarray, drag_airspeed_body: np.ndarray) -> None:
        """Set env's air velocity air (3,) [m/s, world] and the body-frame airspeed (3,) [m/s] the drag acts on
        until the next IMU sample (that of the last sample's state against the new air)."""
        self.aux[env, AIR] = air
        self.aux[env, DRAG_VB] = drag_airspeed_body

    def draw_noise(self, rng: np.random.Generator, n_samples: int) -> np.ndarray:
        """(n_samples, 15) standard normal draws for n_samples IMU samples of one env, in the oracle's order
        (per sample: Imu.measure's (4, 3), then AirCurrent.step's 3; the parts that are off draw nothing)."""
        out = np.zeros((n_samples, NOISE_DIM))
        w = self._noise_width
        if w and n_samples:
            d = rng.standard_normal((n_samples, w))
            if w == 15 or w == 12:
                out[:, :w] = d
            else:  # air alone
                out[:, 12:] = d
        return out

    def fly(self, cmd: np.ndarray, step0: np.ndarray, n_steps: int, sample_first: np.ndarray,
            noise: np.ndarray, controller: "CompiledController | None" = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Advance every env by n_steps physics steps from its current step step0 (B,) (int; the step after the
        last one flown), the motors commanded cmd (B, 4) [rpm] throughout; sample_first (B,) bool takes an IMU
        sample at step0 before stepping (a flight's first). noise (B, S, 15): the draws of the S samples the run
        takes at most (FlightCore.draw_noise). controller: a compiled controller (CompiledController) that then
        commands the motors at every sample (cmd is updated in place, and its state rows); None: cmd holds.

        Returns (imu (B, S, 6) gyro [rad/s], acc [m/s^2]; truth (B, S, 13) at each sample: pos, quat, vel (world),
        body rate (body); pose (B, n_steps, 7) pos and quat after each step; count (B,) samples taken)."""
        b = self.num_envs
        if not (isinstance(cmd, np.ndarray) and cmd.dtype == np.float64 and cmd.shape == (b, 4)
                and cmd.flags.c_contiguous):
            raise ValueError(f"FlightCore.fly: cmd must be a C-contiguous float64 ({b}, 4) array (updated in place)")
        s = noise.shape[1]
        out_imu = np.empty((b, s, 6))
        out_truth = np.empty((b, s, TRUTH_DIM))
        out_pose = np.empty((b, n_steps, 7))
        count = np.zeros(b, dtype=np.int64)
        if controller is None:
            kind, ob_state, ob_consts, table = CONTROLLER_NONE, np.zeros((b, ONBOARD_DIM)), _NO_CONSTS, _NO_TABLE
        else:
            kind, ob_state, ob_consts = controller.kind, controller.state, controller.constants
            table = _NO_TABLE if controller.table is None else controller.table
        _fly(self.body, self.rotor, self.aux, self.coef, self.consts, self.imu_bias, self.imu_matrix, self.imu_temp,
             self.imu_elapsed, self.imu_rotor, cmd,
             self.hold, np.ascontiguousarray(step0, dtype=np.int64), int(n_steps),
             np.ascontiguousarray(sample_first, dtype=np.bool_), np.ascontiguousarray(noise, dtype=np.float64),
             out_imu, out_truth, out_pose, count, kind, ob_state, ob_consts, table)
        return out_imu, out_truth, out_pose, count


@numba.njit(cache=True, nogil=True)
def _inside_any(points, lo, hi, out):
    for i in range(points.shape[0]):
        inside = False
        for k in range(lo.shape[0]):
            if (lo[k, 0] < points[i, 0] < hi[k, 0] and lo[k, 1] < points[i, 1] < hi[k, 1]
                    and lo[k, 2] < points[i, 2] < hi[k, 2]):
                inside = True
                break
        out[i] = inside


def inside_any(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(n,) bool: whether each point (n, 3) [m] lies inside any of the boxes lo, hi (K, 3) [m] (compiled: the
    per-frame test of which IMU samples' poses need pybullet's contact query)."""
    out = np.empty(len(points), dtype=np.bool_)
    _inside_any(np.ascontiguousarray(points, dtype=np.float64), lo, hi, out)
    return out


def samples_in(step0: int, n_steps: int, steps_per_imu: int) -> int:
    """IMU samples at the steps step0 + 1 ... step0 + n_steps (those divisible by steps_per_imu)."""
    return (step0 + n_steps) // steps_per_imu - step0 // steps_per_imu


# -- the onboard loop (envs.onboard.OnboardLoop at each IMU sample), compiled ------------------------------------
# Columns of an onboard state row (B, ONBOARD_DIM): the attitude filter, the velocity filter, the cascade's
# memories, the reference shaper and the frame's setpoint and state-source estimate (OnboardLoop.compiled).
(OB_Q, OB_BIAS, OB_VEL_F, OB_DPOS, OB_F_SUM, OB_F_N, OB_ACC_OFF, OB_RPM_SUM, OB_VEL_INT, OB_RATE_INT,
 OB_PREV_VEL_ERR, OB_HAS_PREV_VEL_ERR, OB_PREV_OMEGA, OB_HAS_PREV_OMEGA, OB_VEL_REF, OB_ACC_REF, OB_POS_SP,
 OB_HAS_POS_SP, OB_VEL_SP, OB_YAW_SP0, OB_YAW_RATE, OB_T, OB_POS, OB_VEL) = (
    0, 4, 7, 10, 13, 15, 16, 19, 20, 23, 26, 29, 30, 33, 34, 37, 40, 43, 44, 47, 48, 49, 50, 53)
# The start-up calibration: s left, samples so far, the still samples' accelerometer sum [m/s^2] and count, and
# whether the accelerometer offset (OB_ACC_OFF) is known.
OB_CALIB_LEFT, OB_CALIB_N, OB_REST_SUM, OB_REST_N, OB_HAS_ACC_OFF = 56, 57, 58, 61, 62
ONBOARD_DIM = 63
# Indices of the compiled controllers' constants (cascade_constants, OnboardLoop.compiled).
(OC_KP, OC_KI, OC_TRUST_LO, OC_TRUST_HI, OC_DT, OC_IMU_PROP, OC_SHAPING, OC_REF_OMEGA, OC_MAX_JERK, OC_MAX_ACC,
 OC_POS_KP, OC_VEL_KP, OC_VEL_KI, OC_VEL_KD, OC_VEL_INT_LIM, OC_VEL_MAX, OC_ATT_KP, OC_RATE_MAX,
 OC_RATE_KP, OC_RATE_KI, OC_RATE_KD, OC_RATE_INT_LIM, OC_MASS, OC_WEIGHT, OC_TAN_TILT, OC_F_MIN, OC_F_MAX,
 OC_INERTIA, OC_MIX, OC_MAX_W2) = (
    0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 13, 16, 19, 22, 23, 24, 27, 30, 33, 36, 39, 40, 41, 42, 43, 44, 45, 48, 64)
# The onboard loop's start-up: the hover speed it holds [rpm] and the accelerometer's reading at rest [m/s^2]
# (estimator.imu_calibration.IMU_AT_REST).
OC_HOVER, OC_ACC_AT_REST = 65, 66
ONBOARD_CONSTS = 69


@numba.njit(cache=True, nogil=True)
def _clip(x, lim):
    return -lim if x < -lim else (lim if x > lim else x)


# envs.rotations.matrix_to_rotvec9, compiled: the oracle's controller and the core share its arithmetic.
_matrix_to_rotvec = numba.njit(cache=True, nogil=True)(matrix_to_rotvec9)


@numba.njit(cache=True, nogil=True)
def _onboard_step(st, oc, t, gyro_acc, cmd):
    """One IMU sample of the onboard loop (OnboardLoop.__call__ after its start-up calibration): the Mahony
    update (envs.attitude), the velocity filter's propagation (envs.onboard), the reference shaper, the cascade
    and the mixer (envs.controller); the rpm command goes to cmd (4,)."""
    dt = oc[OC_DT]
    gx, gy, gz, fx, fy, fz = gyro_acc[0], gyro_acc[1], gyro_acc[2], gyro_acc[3], gyro_acc[4], gyro_acc[5]
    ki, kp = oc[OC_KI], oc[OC_KP]
    # The start-up calibration (AttitudeFilter.update): the gyro bias is the still samples' running mean, no
    # integral term; the onboard loop keeps the still samples for the accelerometer offset.
    calibrating = st[OB_CALIB_LEFT] > 1e-12
    if calibrating:
        if oc[OC_IMU_PROP] != 0.0:
            st[OB_REST_SUM] += fx
            st[OB_REST_SUM + 1] += fy
            st[OB_REST_SUM + 2] += fz
            st[OB_REST_N] += 1.0
        st[OB_CALIB_N] += 1.0
        n = st[OB_CALIB_N]
        st[OB_BIAS] += (gx - st[OB_BIAS]) / n
        st[OB_BIAS + 1] += (gy - st[OB_BIAS + 1]) / n
        st[OB_BIAS + 2] += (gz - st[OB_BIAS + 2]) / n
        st[OB_CALIB_LEFT] -= dt
        ki = 0.0
    # Mahony (envs.attitude._mahony_step), bias from its integral term
    qx, qy, qz, qw = st[OB_Q], st[OB_Q + 1], st[OB_Q + 2], st[OB_Q + 3]
    ux, uy, uz = 2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
    norm = (fx * fx + fy * fy + fz * fz) ** 0.5
    trust = ((norm > oc[OC_TRUST_LO]) and (norm < oc[OC_TRUST_HI])) * 1.0 / max(norm, 1e-9)
    ax, ay, az = fx * trust, fy * trust, fz * trust
    ex, ey, ez = ay * uz - az * uy, az * ux - ax * uz, ax * uy - ay * ux
    bx = st[OB_BIAS] - ki * ex * dt
    by = st[OB_BIAS + 1] - ki * ey * dt
    bz = st[OB_BIAS + 2] - ki * ez * dt
    wx, wy, wz = (gx - bx + kp * ex) * dt, (gy - by + kp * ey) * dt, (gz - bz + kp * ez) * dt
    angle = (wx * wx + wy * wy + wz * wz) ** 0.5
    half = 0.5 * angle
    k = math.sin(half) / max(angle, 1e-12) if angle > 1e-8 else 0.5 - angle * angle / 48.0
    dx, dy, dz, dw = wx * k, wy * k, wz * k, math.cos(half)
    rx = qw * dx + qx * dw + qy * dz - qz * dy
    ry = qw * dy - qx * dz + qy * dw + qz * dx
    rz = qw * dz + qx * dy - qy * dx + qz * dw
    rw = qw * dw - qx * dx - qy * dy - qz * dz
    n = (rx * rx + ry * ry + rz * rz + rw * rw) ** 0.5
    qx, qy, qz, qw = rx / n, ry / n, rz / n, rw / n
    st[OB_Q], st[OB_Q + 1], st[OB_Q + 2], st[OB_Q + 3] = qx, qy, qz, qw
    st[OB_BIAS], st[OB_BIAS + 1], st[OB_BIAS + 2] = bx, by, bz
    if calibrating:  # held still: the hover speed open loop
        for i in range(4):
            cmd[i] = oc[OC_HOVER]
        return

    # the velocity filter (OnboardLoop._propagate) or the source's velocity held over the frame
    if oc[OC_IMU_PROP] != 0.0:
        if st[OB_HAS_ACC_OFF] == 0.0:  # the first sample after the calibration: the still samples' mean offset
            n = st[OB_REST_N]
            for i in range(3):
                st[OB_ACC_OFF + i] = st[OB_REST_SUM + i] / n - oc[OC_ACC_AT_REST + i] if n > 0.0 else 0.0
            st[OB_HAS_ACC_OFF] = 1.0
        st[OB_F_SUM] += fx
        st[OB_F_SUM + 1] += fy
        st[OB_F_N] += 1.0
        awx, awy, awz = _to_world(qx, qy, qz, qw, fx - st[OB_ACC_OFF], fy - st[OB_ACC_OFF + 1],
                                  fz - st[OB_ACC_OFF + 2])
        st[OB_VEL_F] += awx * dt
        st[OB_VEL_F + 1] += awy * dt
        st[OB_VEL_F + 2] += (awz - GRAVITY_MPS2) * dt
        st[OB_DPOS] += st[OB_VEL_F] * dt
        st[OB_DPOS + 1] += st[OB_VEL_F + 1] * dt
        st[OB_DPOS + 2] += st[OB_VEL_F + 2] * dt
        px, py, pz = st[OB_POS] + st[OB_DPOS], st[OB_POS + 1] + st[OB_DPOS + 1], st[OB_POS + 2] + st[OB_DPOS + 2]
        vx, vy, vz = st[OB_VEL_F], st[OB_VEL_F + 1], st[OB_VEL_F + 2]
    else:
        h = t - st[OB_T]
        vx, vy, vz = st[OB_VEL], st[OB_VEL + 1], st[OB_VEL + 2]
        px, py, pz = st[OB_POS] + vx * h, st[OB_POS + 1] + vy * h, st[OB_POS + 2] + vz * h

    # the setpoint: the shaped velocity reference (OnboardLoop._shape_reference) or the frame's setpoint
    yaw_sp = st[OB_YAW_SP0] + st[OB_YAW_RATE] * (t - st[OB_T])
    has_pos = st[OB_HAS_POS_SP] != 0.0
    if not has_pos and oc[OC_SHAPING] != 0.0:
        w = oc[OC_REF_OMEGA]
        j0 = w * w * (st[OB_VEL_SP] - st[OB_VEL_REF]) - 2.0 * w * st[OB_ACC_REF]
        j1 = w * w * (st[OB_VEL_SP + 1] - st[OB_VEL_REF + 1]) - 2.0 * w * st[OB_ACC_REF + 1]
        j2 = w * w * (st[OB_VEL_SP + 2] - st[OB_VEL_REF + 2]) - 2.0 * w * st[OB_ACC_REF + 2]
        s = min(1.0, oc[OC_MAX_JERK] / max(math.sqrt(j0 * j0 + j1 * j1 + j2 * j2), 1e-12))
        st[OB_ACC_REF] += j0 * s * dt
        st[OB_ACC_REF + 1] += j1 * s * dt
        st[OB_ACC_REF + 2] += j2 * s * dt
        a0, a1, a2 = st[OB_ACC_REF], st[OB_ACC_REF + 1], st[OB_ACC_REF + 2]
        s = min(1.0, oc[OC_MAX_ACC] / max(math.sqrt(a0 * a0 + a1 * a1 + a2 * a2), 1e-12))
        st[OB_ACC_REF], st[OB_ACC_REF + 1], st[OB_ACC_REF + 2] = a0 * s, a1 * s, a2 * s
        st[OB_VEL_REF] += st[OB_ACC_REF] * dt
        st[OB_VEL_REF + 1] += st[OB_ACC_REF + 1] * dt
        st[OB_VEL_REF + 2] += st[OB_ACC_REF + 2] * dt
        cx, cy, cz = st[OB_VEL_REF], st[OB_VEL_REF + 1], st[OB_VEL_REF + 2]
        ffx, ffy, ffz = st[OB_ACC_REF], st[OB_ACC_REF + 1], st[OB_ACC_REF + 2]
    else:
        ffx = ffy = ffz = 0.0
        if has_pos:
            cx, cy, cz = _position_command(oc, st[OB_POS_SP], st[OB_POS_SP + 1], st[OB_POS_SP + 2], st[OB_VEL_SP],
                                           st[OB_VEL_SP + 1], st[OB_VEL_SP + 2], px, py, pz)
        else:
            cx, cy, cz = st[OB_VEL_SP], st[OB_VEL_SP + 1], st[OB_VEL_SP + 2]

    st[OB_RPM_SUM] = _cascade(st, oc, dt, vx, vy, vz, qx, qy, qz, qw, gx, gy, gz, cx, cy, cz, ffx, ffy, ffz, yaw_sp,
                              st[OB_YAW_RATE], cmd)


@numba.njit(cache=True, nogil=True)
def _cascade(st, oc, dt, vx, vy, vz, qx, qy, qz, qw, gx, gy, gz, cx, cy, cz, ffx, ffy, ffz, yaw_sp, yaw_rate, cmd):
    """CascadedController.compute from its velocity command (cx, cy, cz) [m/s] on: the velocity PID with the
    acceleration feed-forward ff [m/s^2], the thrust vector and desired attitude at yaw_sp [rad], the attitude and
    body-rate loops (yaw_rate [rad/s] feed-forward) and the mixer; the memories in st's OB_ columns, the rpm
    command into cmd (4,); returns the command's sum [rpm]."""
    # velocity PID -> acceleration command (CascadedController.compute)
    ex, ey, ez = cx - vx, cy - vy, cz - vz
    lim = oc[OC_VEL_INT_LIM]
    ix = _clip(st[OB_VEL_INT] + oc[OC_VEL_KI] * ex * dt, lim)
    iy = _clip(st[OB_VEL_INT + 1] + oc[OC_VEL_KI + 1] * ey * dt, lim)
    iz = _clip(st[OB_VEL_INT + 2] + oc[OC_VEL_KI + 2] * ez * dt, lim)
    st[OB_VEL_INT], st[OB_VEL_INT + 1], st[OB_VEL_INT + 2] = ix, iy, iz
    ax = oc[OC_VEL_KP] * ex + ix + ffx
    ay = oc[OC_VEL_KP + 1] * ey + iy + ffy
    az = oc[OC_VEL_KP + 2] * ez + iz + ffz
    if st[OB_HAS_PREV_VEL_ERR] != 0.0 and dt > 0.0:
        ax = ax + oc[OC_VEL_KD] * (ex - st[OB_PREV_VEL_ERR]) / dt
        ay = ay + oc[OC_VEL_KD + 1] * (ey - st[OB_PREV_VEL_ERR + 1]) / dt
        az = az + oc[OC_VEL_KD + 2] * (ez - st[OB_PREV_VEL_ERR + 2]) / dt
    st[OB_PREV_VEL_ERR], st[OB_PREV_VEL_ERR + 1], st[OB_PREV_VEL_ERR + 2] = ex, ey, ez
    st[OB_HAS_PREV_VEL_ERR] = 1.0

    # thrust vector within the tilt and thrust limits; desired attitude; collective thrust
    m = oc[OC_MASS]
    f_max = oc[OC_F_MAX]
    tz_ = min(max(m * az + oc[OC_WEIGHT], oc[OC_F_MIN]), f_max)
    tx_, ty_ = m * ax, m * ay
    fxy = math.hypot(tx_, ty_)
    fxy_max = min(tz_ * oc[OC_TAN_TILT], math.sqrt(max(f_max * f_max - tz_ * tz_, 0.0)))
    if fxy > fxy_max:
        s = fxy_max / fxy
        tx_, ty_ = tx_ * s, ty_ * s
    n = math.sqrt(tx_ * tx_ + ty_ * ty_ + tz_ * tz_)
    zx, zy, zz = tx_ / n, ty_ / n, tz_ / n
    hx, hy = math.cos(yaw_sp), math.sin(yaw_sp)
    yx, yy, yz = -zz * hy, zz * hx, zx * hy - zy * hx
    n = math.sqrt(yx * yx + yy * yy + yz * yz)
    yx, yy, yz = yx / n, yy / n, yz / n
    xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
    r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
    r10, r11, r12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
    r20, r21, r22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
    thrust = max(tx_ * r02 + ty_ * r12 + tz_ * r22, 0.0)
    ex, ey, ez = _matrix_to_rotvec(
        r00 * xx + r10 * xy + r20 * xz, r00 * yx + r10 * yy + r20 * yz, r00 * zx + r10 * zy + r20 * zz,
        r01 * xx + r11 * xy + r21 * xz, r01 * yx + r11 * yy + r21 * yz, r01 * zx + r11 * zy + r21 * zz,
        r02 * xx + r12 * xy + r22 * xz, r02 * yx + r12 * yy + r22 * yz, r02 * zx + r12 * zy + r22 * zz)

    # attitude P -> body-rate command, body-rate PID (D on the gyro) -> torque J alpha + w x J w
    ff = yaw_rate
    cx = _clip(oc[OC_ATT_KP] * ex + ff * r20, oc[OC_RATE_MAX])
    cy = _clip(oc[OC_ATT_KP + 1] * ey + ff * r21, oc[OC_RATE_MAX + 1])
    cz = _clip(oc[OC_ATT_KP + 2] * ez + ff * r22, oc[OC_RATE_MAX + 2])
    ex, ey, ez = cx - gx, cy - gy, cz - gz
    lim = oc[OC_RATE_INT_LIM]
    ix = _clip(st[OB_RATE_INT] + oc[OC_RATE_KI] * ex * dt, lim)
    iy = _clip(st[OB_RATE_INT + 1] + oc[OC_RATE_KI + 1] * ey * dt, lim)
    iz = _clip(st[OB_RATE_INT + 2] + oc[OC_RATE_KI + 2] * ez * dt, lim)
    st[OB_RATE_INT], st[OB_RATE_INT + 1], st[OB_RATE_INT + 2] = ix, iy, iz
    ax = oc[OC_RATE_KP] * ex + ix
    ay = oc[OC_RATE_KP + 1] * ey + iy
    az = oc[OC_RATE_KP + 2] * ez + iz
    if st[OB_HAS_PREV_OMEGA] != 0.0 and dt > 0.0:
        ax = ax - oc[OC_RATE_KD] * (gx - st[OB_PREV_OMEGA]) / dt
        ay = ay - oc[OC_RATE_KD + 1] * (gy - st[OB_PREV_OMEGA + 1]) / dt
        az = az - oc[OC_RATE_KD + 2] * (gz - st[OB_PREV_OMEGA + 2]) / dt
    st[OB_PREV_OMEGA], st[OB_PREV_OMEGA + 1], st[OB_PREV_OMEGA + 2] = gx, gy, gz
    st[OB_HAS_PREV_OMEGA] = 1.0
    jx, jy, jz = oc[OC_INERTIA], oc[OC_INERTIA + 1], oc[OC_INERTIA + 2]
    tau_x = jx * ax + gy * jz * gz - gz * jy * gy
    tau_y = jy * ay + gz * jx * gx - gx * jz * gz
    tau_z = jz * az + gx * jy * gy - gy * jx * gx

    # mixer (CascadedController.mix): yaw torque reduced first when a motor would leave [0, max_rpm]
    top = oc[OC_MAX_W2]
    base = np.empty(4)
    yaw = np.empty(4)
    lo_ok = True
    for i in range(4):
        r = OC_MIX + 4 * i
        base[i] = oc[r] * thrust + oc[r + 1] * tau_x + oc[r + 2] * tau_y
        yaw[i] = oc[r + 3] * tau_z
        w2 = base[i] + yaw[i]
        if w2 < 0.0 or w2 > top:
            lo_ok = False
    s = 1.0
    if not lo_ok:
        for i in range(4):
            if yaw[i] > 0.0:
                s = min(s, (top - base[i]) / yaw[i])
            elif yaw[i] < 0.0:
                s = min(s, -base[i] / yaw[i])
        s = max(s, 0.0)
    total = 0.0
    for i in range(4):
        w2 = base[i] + s * yaw[i] if not lo_ok else base[i] + yaw[i]
        w2 = top if w2 > top else (w2 if w2 > 0.0 else 0.0)
        cmd[i] = math.sqrt(w2)
        total += cmd[i]
    return total


@numba.njit(cache=True, nogil=True)
def _position_command(oc, tx, ty, tz, fx, fy, fz, px, py, pz):
    """The cascade's position loop: pos_kp (target - pos) + the velocity feed-forward, its norm bounded by
    vel_max_mps (CascadedController.compute with a position setpoint)."""
    cx = oc[OC_POS_KP] * (tx - px) + fx
    cy = oc[OC_POS_KP + 1] * (ty - py) + fy
    cz = oc[OC_POS_KP + 2] * (tz - pz) + fz
    speed = math.sqrt(cx * cx + cy * cy + cz * cz)
    if speed > oc[OC_VEL_MAX]:
        s = oc[OC_VEL_MAX] / speed
        cx, cy, cz = cx * s, cy * s, cz * s
    return cx, cy, cz


# Columns of a setpoint table row (SetpointTracker): position [m], velocity [m/s], acceleration [m/s^2] (world),
# yaw [rad], yaw rate [rad/s].
SETPOINT_DIM = 11


@numba.njit(cache=True, nogil=True)
def _track_step(st, oc, table, rate_hz, t, truth, gyro_acc, cmd):
    """One IMU sample of envs.controller.SetpointTracker: the cascade on the true position, velocity and attitude
    truth (13,) and the gyro, towards the table's row nearest t [s] at rate_hz; the rpm command into cmd (4,)."""
    last = table.shape[0] - 1
    k = min(max(int(round(t * rate_hz)), 0), last)
    sp = table[k]
    cx, cy, cz = _position_command(oc, sp[0], sp[1], sp[2], sp[3], sp[4], sp[5], truth[0], truth[1], truth[2])
    st[OB_RPM_SUM] = _cascade(st, oc, oc[OC_DT], truth[7], truth[8], truth[9], truth[3], truth[4], truth[5],
                              truth[6], gyro_acc[0], gyro_acc[1], gyro_acc[2], cx, cy, cz, sp[6], sp[7], sp[8],
                              sp[9], sp[10], cmd)


_NO_CONSTS = np.zeros(ONBOARD_CONSTS)  # the kernels' arguments of a run without a compiled controller
_NO_TABLE = np.zeros((1, SETPOINT_DIM))
