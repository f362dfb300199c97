"""Crazyflie 2.1 rigid-body dynamics in pybullet: motors with first-order lag, thrust, yaw torque, rotor drag.

Frames and units follow docs/design.md section 3: world z up, body FLU, quaternions (x, y, z, w), SI units.
Gravity is not applied here: the world sets it once with
``p.setGravity(0, 0, -GRAVITY_MPS2, physicsClientId=client)`` and pybullet applies m g to the body.

Motor layout (X configuration, Bitcraze numbering, seen from above, x forward, y left)::

        M4 (CW)    M1 (CCW)          ^ x
              \\    /                  |
               +--+            y <---+
              /    \\
        M3 (CCW)   M2 (CW)

M1 front-right (+x, -y), M2 back-right (-x, -y), M3 back-left (-x, +y), M4 front-left (+x, +y).
A propeller spinning counter-clockwise seen from above (angular velocity +z) pushes a drag reaction
torque -km w^2 about body z on the airframe; a clockwise one +km w^2. This is gym-pybullet-drones'
cf2x convention (props 0..3 = M1..M4, z torque -w0^2 + w1^2 - w2^2 + w3^2).

Per physics step the integrator calls::

    quad.apply(rpm_cmd, dt, state)   # advance motors, apply wrench for this step
    p.stepSimulation(physicsClientId=client)
    state = quad.state()             # one read of position, orientation and velocities
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from envs.rotations import rotate_to_body
from estimator.constants import GRAVITY_MPS2
from estimator.rotations import quat_to_matrix

STANDARD_GRAVITY_MPS2 = 9.80665  # m/s^2, the "g" of datasheets (gram-force, sensor ranges in g)
RPM_TO_RAD_S = 2.0 * math.pi / 60.0  # (rad/s) per rpm

# Crazyflie 2.1 without decks: 27 g (Bitcraze Crazyflie 2.1 datasheet, "Weight: 27 g").
_CF21_MASS_KG = 0.027
# Six TOFSense-M 8x8 modules of 2.5 g each, 15 g in all (TIO-Former paper, section IV-A "Flight Benchmark").
# The companion computer is not in the paper's mass budget and is not modelled.
_TOF_MODULE_MASS_KG = 0.0025
_TOF_MODULES = 6
# The modules sit on the faces of a cube around the centre of mass, 0.02 m out (ToFConfig.mount_offset_m).
# Assumed symmetric, so the deck moves no centre of mass; each axis gets four of the six point masses.
_TOF_MODULE_RADIUS_M = 0.02
_DECK_INERTIA_KG_M2 = 4.0 * _TOF_MODULE_MASS_KG * _TOF_MODULE_RADIUS_M**2  # 4.0e-6 kg m^2 per axis
# Crazyflie 2.x inertia from Forster 2015 system identification as used in gym-pybullet-drones cf2x.urdf
# (ixx = iyy = 1.4e-5, izz = 2.17e-5 kg m^2), for the 27 g airframe.
_CF21_INERTIA_KG_M2 = (1.4e-5, 1.4e-5, 2.17e-5)
_KF_N_PER_RPM2 = 3.16e-10  # N / rpm^2, Forster 2015 via gym-pybullet-drones cf2x.urdf "kf"
# Total static thrust of the four stock brushed motors: about 60 gram-force (gym-pybullet-drones cf2x:
# thrust2weight 2.25 x 27 g = 60.75 g). With the 15 g deck the thrust-to-weight ratio is 60 / 42 = 1.43,
# at the Crazyflie 2.1's 15 g payload limit (Bitcraze datasheet).
_MAX_THRUST_N = 0.060 * STANDARD_GRAVITY_MPS2


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical parameters of a Crazyflie 2.1 carrying the six-sensor ToF deck (SI units)."""

    mass_kg: float = _CF21_MASS_KG + _TOF_MODULES * _TOF_MODULE_MASS_KG  # kg, 27 g airframe + 15 g deck
    # kg m^2, principal moments about body x, y, z: cf2x.urdf airframe + deck point masses (see above).
    inertia_kg_m2: tuple[float, float, float] = tuple(i + _DECK_INERTIA_KG_M2 for i in _CF21_INERTIA_KG_M2)
    arm_m: float = 0.0397  # m, centre to motor axis, gym-pybullet-drones cf2x.urdf "arm"
    kf: float = _KF_N_PER_RPM2  # N / rpm^2, thrust per motor = kf * rpm^2
    km: float = 7.94e-12  # N m / rpm^2, drag torque per motor = km * rpm^2 (Forster 2015, cf2x.urdf "km")
    max_rpm: float = math.sqrt(_MAX_THRUST_N / (4.0 * _KF_N_PER_RPM2))  # rpm, 21,576 rpm for 60 g total
    # s, first-order motor time constant. Bitcraze, "Measuring propeller RPM, part 3" (2015): a step from
    # zero to full PWM reaches ~25 krpm in about 180 ms, i.e. ~6 time constants of a first-order lag.
    motor_tau_s: float = 0.03
    # kg / rad, rotor drag F_B = -diag(drag_xy, drag_xy, drag_z) * sum_i(w_i [rad/s]) * v_B
    # (Forster 2015 via gym-pybullet-drones BaseAviary DRAG_COEFF_XY, DRAG_COEFF_Z).
    drag_xy: float = 9.1785e-7
    drag_z: float = 10.311e-7
    # m, collision box half extents: 92 x 92 mm motor-to-motor footprint (Bitcraze datasheet) x 30 mm
    # height (airframe, battery and the up/down ToF modules).
    collision_half_extents_m: tuple[float, float, float] = (0.046, 0.046, 0.015)
    # Per-flight variation, drawn by Quadrotor.vary (zero: every flight has the nominal values above).
    drag_scale_std: float = 0.0  # 1-sigma relative variation of drag_xy and drag_z (lognormal), per flight
    thrust_spread_std: float = 0.0  # 1-sigma relative variation of each rotor's kf and km, per flight

    def __post_init__(self) -> None:
        for name in ("mass_kg", "arm_m", "kf", "km", "max_rpm", "motor_tau_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"QuadrotorParams.{name}={value!r}: expected a finite value > 0")
        for name in ("drag_xy", "drag_z", "drag_scale_std", "thrust_spread_std"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"QuadrotorParams.{name}={value!r}: expected a finite value >= 0")
        for name in ("inertia_kg_m2", "collision_half_extents_m"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(v) and v > 0.0 for v in value):
                raise ValueError(f"QuadrotorParams.{name}={value!r}: expected three finite values > 0")
        if self.drag_scale_std > 0.5 or self.thrust_spread_std > 0.2:
            raise ValueError(f"QuadrotorParams drag_scale_std={self.drag_scale_std!r} (<= 0.5) or "
                             f"thrust_spread_std={self.thrust_spread_std!r} (<= 0.2) out of range")
        ixx, iyy, izz = self.inertia_kg_m2
        if ixx + iyy < izz or ixx + izz < iyy or iyy + izz < ixx:
            raise ValueError(f"QuadrotorParams.inertia_kg_m2={self.inertia_kg_m2!r}: violates the triangle "
                             "inequality of principal moments (not a physical rigid body)")
        if self.max_thrust_n <= self.mass_kg * GRAVITY_MPS2:
            raise ValueError(f"QuadrotorParams.max_rpm={self.max_rpm!r}: max thrust {self.max_thrust_n:.4f} N "
                             f"must exceed the weight {self.mass_kg * GRAVITY_MPS2:.4f} N")

    @property
    def hover_rpm(self) -> float:
        """Rotor speed [rpm] at which the four motors together lift the weight m g."""
        return math.sqrt(self.mass_kg * GRAVITY_MPS2 / (4.0 * self.kf))

    @property
    def max_thrust_n(self) -> float:
        """Total thrust [N] of the four motors at max_rpm."""
        return 4.0 * self.kf * self.max_rpm**2

    @property
    def motor_positions_m(self) -> np.ndarray:
        """(4, 3) motor hub positions [m] in the body frame, order M1..M4 (module docstring)."""
        d = self.arm_m / math.sqrt(2.0)
        return np.array([[d, -d, 0.0], [-d, -d, 0.0], [-d, d, 0.0], [d, d, 0.0]])

    @property
    def spin_directions(self) -> np.ndarray:
        """(4,) propeller spin about body +z, M1..M4: +1 counter-clockwise seen from above, -1 clockwise."""
        return np.array([1.0, -1.0, 1.0, -1.0])

    @property
    def allocation_matrix(self) -> np.ndarray:
        """(4, 4) map from squared rotor speeds [rpm^2] to (thrust [N], torque x, y, z [N m]) in the body frame.

        Row 0: sum of kf w^2; rows 1-2: r x (0, 0, kf w^2) = (y kf w^2, -x kf w^2); row 3: -spin * km w^2.
        """
        r = self.motor_positions_m
        return np.stack([
            np.full(4, self.kf),
            self.kf * r[:, 1],
            -self.kf * r[:, 0],
            -self.km * self.spin_directions,
        ])


@dataclass(slots=True)
class QuadState:
    """Rigid-body state read from pybullet once per step."""

    pos: np.ndarray  # (3,) m, centre of mass in the world frame
    quat: np.ndarray  # (4,) (x, y, z, w), rotation R_WB body -> world
    vel: np.ndarray  # (3,) m/s, world frame
    omega_body: np.ndarray  # (3,) rad/s, body frame


class Quadrotor:
    """One Crazyflie as a single pybullet rigid body, driven by four lagged motors.

    Args:
        client_id: pybullet physics client; every call passes it.
        params: physical parameters.

    The body is a box (``params.collision_half_extents_m``) with the vehicle's mass and principal inertia at its
    centre, and no pybullet linear or angular damping: rotor drag is the only aerodynamic force.
    """

    def __init__(self, client_id: int, params: QuadrotorParams | None = None) -> None:
        self.client_id = client_id
        self.params = params if params is not None else QuadrotorParams()
        prm = self.params
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(prm.collision_half_extents_m),
                                     physicsClientId=client_id)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=list(prm.collision_half_extents_m),
                                  rgbaColor=[0.15, 0.15, 0.15, 1.0], physicsClientId=client_id)
        self.body_id = p.createMultiBody(baseMass=prm.mass_kg, baseCollisionShapeIndex=col,
                                         baseVisualShapeIndex=vis, basePosition=[0.0, 0.0, 0.0],
                                         baseInertialFramePosition=[0.0, 0.0, 0.0], physicsClientId=client_id)
        p.changeDynamics(self.body_id, -1, mass=prm.mass_kg, localInertiaDiagonal=list(prm.inertia_kg_m2),
                         linearDamping=0.0, angularDamping=0.0, physicsClientId=client_id)
        # Hot-path constants as plain floats: four motors are faster in Python than through numpy.
        alloc = prm.allocation_matrix
        self._alloc_rows = [row.tolist() for row in alloc]
        self._max_rpm = float(prm.max_rpm)
        # kg/rad x (rad/s)/rpm: the drag coefficients act on the summed rotor speed in rad/s, we sum rpm.
        self._drag_xy = prm.drag_xy * RPM_TO_RAD_S
        self._drag_z = prm.drag_z * RPM_TO_RAD_S
        self._lag_dt = -1.0
        self._lag_keep = 0.0
        self._rpm = [0.0, 0.0, 0.0, 0.0]
        self._drag_state: QuadState | None = None  # the state whose body velocity _drag_vb holds
        self._drag_vb = (0.0, 0.0, 0.0)
        self._air = (0.0, 0.0, 0.0)  # m/s, world velocity of the air the rotors move through
        self.reset(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))

    @property
    def motor_rpm(self) -> np.ndarray:
        """(4,) current rotor speeds [rpm], M1..M4."""
        return np.array(self._rpm)

    def reset(self, pos: np.ndarray, quat: np.ndarray, vel: np.ndarray | None = None,
              omega_body: np.ndarray | None = None, motor_rpm: float | np.ndarray = 0.0) -> None:
        """Place the body at pos [m] with attitude quat (x, y, z, w), world velocity vel [m/s], body rate
        omega_body [rad/s] (both default zero) and rotor speeds motor_rpm [rpm] (scalar or (4,))."""
        quat = np.asarray(quat, dtype=np.float64)
        quat = quat / np.linalg.norm(quat)
        vel = np.zeros(3) if vel is None else np.asarray(vel, dtype=np.float64)
        omega_body = np.zeros(3) if omega_body is None else np.asarray(omega_body, dtype=np.float64)
        r = quat_to_matrix(quat)
        p.resetBasePositionAndOrientation(self.body_id, np.asarray(pos, dtype=np.float64).tolist(), quat.tolist(),
                                          physicsClientId=self.client_id)
        p.resetBaseVelocity(self.body_id, vel.tolist(), (r @ omega_body).tolist(), physicsClientId=self.client_id)
        rpm = np.broadcast_to(np.clip(np.asarray(motor_rpm, dtype=np.float64), 0.0, self._max_rpm), (4,))
        self._rpm = rpm.tolist()
        # pybullet refreshes contacts only in stepSimulation; without this, the first contact check after
        # a reset would still see the contacts of the pose before it (a crash carried into the next flight).
        p.performCollisionDetection(physicsClientId=self.client_id)

    @property
    def air_velocity(self) -> tuple[float, float, float]:
        """World velocity of the surrounding air [m/s]: rotor drag acts on the velocity relative to it."""
        return self._air

    @air_velocity.setter
    def air_velocity(self, value: tuple[float, float, float]) -> None:
        self._air = tuple(float(v) for v in value)
        self._drag_state = None

    def vary(self, rng: np.random.Generator) -> None:
        """Draw this flight's drag coefficients and per-rotor thrust and torque coefficients around the
        nominal ones (params.drag_scale_std, params.thrust_spread_std); a no-op when both are zero."""
        prm = self.params
        if prm.drag_scale_std <= 0 and prm.thrust_spread_std <= 0:
            return
        drag = math.exp(prm.drag_scale_std * rng.standard_normal())
        self._drag_xy = prm.drag_xy * RPM_TO_RAD_S * drag
        self._drag_z = prm.drag_z * RPM_TO_RAD_S * drag
        rotor = 1.0 + prm.thrust_spread_std * rng.standard_normal(4)
        self._alloc_rows = [(row * rotor).tolist() for row in prm.allocation_matrix]

    def flight_coefficients(self) -> tuple[np.ndarray, float, float]:
        """This flight's (allocation rows (4, 4) on rpm^2, k_xy, k_z [kg/rad x (rad/s)/rpm]) as `vary` drew them:
        what `apply` uses, for the compiled core (envs.flight_core) to fly the same vehicle."""
        return np.array(self._alloc_rows), self._drag_xy, self._drag_z

    def apply(self, rpm_cmd: np.ndarray, dt: float, state: QuadState | None = None) -> None:
        """Advance the motors by dt [s] towards rpm_cmd (4,) [rpm] and apply this step's wrench.

        Call once before each ``p.stepSimulation``; pybullet clears external forces after the step.
        The motor lag is discretised exactly, w <- c + (w - c) exp(-dt / tau), with c clipped to
        [0, max_rpm]; thrust, torques and rotor drag use the updated speeds. ``state`` (the one read after
        the previous step) supplies attitude and velocity for the drag; without it they are read here.
        """
        if dt != self._lag_dt:
            self._lag_dt = dt
            self._lag_keep = math.exp(-dt / self.params.motor_tau_s)
        keep = self._lag_keep
        top = self._max_rpm
        w = self._rpm
        for i, c in enumerate(rpm_cmd.tolist() if isinstance(rpm_cmd, np.ndarray) else rpm_cmd):
            c = 0.0 if c < 0.0 else (top if c > top else c)
            w[i] = c + (w[i] - c) * keep
        w2 = [w[0] * w[0], w[1] * w[1], w[2] * w[2], w[3] * w[3]]
        a_t, a_x, a_y, a_z = self._alloc_rows
        thrust = a_t[0] * w2[0] + a_t[1] * w2[1] + a_t[2] * w2[2] + a_t[3] * w2[3]
        tau_x = a_x[0] * w2[0] + a_x[1] * w2[1] + a_x[2] * w2[2] + a_x[3] * w2[3]
        tau_y = a_y[0] * w2[0] + a_y[1] * w2[1] + a_y[2] * w2[2] + a_y[3] * w2[3]
        tau_z = a_z[0] * w2[0] + a_z[1] * w2[1] + a_z[2] * w2[2] + a_z[3] * w2[3]

        ax, ay, az = self._air
        if state is None:
            _, q = p.getBasePositionAndOrientation(self.body_id, physicsClientId=self.client_id)
            v, _ = p.getBaseVelocity(self.body_id, physicsClientId=self.client_id)
            vbx, vby, vbz = rotate_to_body(q, (v[0] - ax, v[1] - ay, v[2] - az))  # airspeed in B
        else:
            # One state serves several physics steps (it is read at the IMU rate): rotate it once.
            if state is not self._drag_state:
                vx, vy, vz = state.vel.tolist()
                self._drag_state = state
                self._drag_vb = rotate_to_body(state.quat.tolist(), (vx - ax, vy - ay, vz - az))
            vbx, vby, vbz = self._drag_vb
        w_sum = w[0] + w[1] + w[2] + w[3]
        kxy = -self._drag_xy * w_sum
        # Force and torque in the body (LINK) frame at the centre of mass. pybullet >= 3.2 (bullet3 PR #3950)
        # applies LINK_FRAME base torques in the body frame; older builds had LINK/WORLD swapped (issue #1949),
        # tests/test_quadrotor.py checks the frame.
        p.applyExternalForce(self.body_id, -1, (kxy * vbx, kxy * vby, thrust - self._drag_z * w_sum * vbz),
                             (0.0, 0.0, 0.0), p.LINK_FRAME, physicsClientId=self.client_id)
        p.applyExternalTorque(self.body_id, -1, (tau_x, tau_y, tau_z), p.LINK_FRAME, physicsClientId=self.client_id)

    def state(self) -> QuadState:
        """Read position, orientation, world velocity and body angular velocity from pybullet once."""
        pos, q = p.getBasePositionAndOrientation(self.body_id, physicsClientId=self.client_id)
        v, om = p.getBaseVelocity(self.body_id, physicsClientId=self.client_id)
        # omega_B = R^T omega_W (pybullet reports the angular velocity in the world frame).
        return QuadState(np.array(pos), np.array(q), np.array(v), np.array(rotate_to_body(q, om)))

    def velocity(self) -> tuple[float, float, float]:
        """World velocity [m/s] alone, as Python floats (one pybullet query, for the accelerometer's
        finite difference)."""
        return p.getBaseVelocity(self.body_id, physicsClientId=self.client_id)[0]

    def contacts(self) -> list[int]:
        """Sorted ids of the other bodies touching the drone after the last ``p.stepSimulation``."""
        points = p.getContactPoints(bodyA=self.body_id, physicsClientId=self.client_id)
        return sorted({pt[2] for pt in points if pt[2] != self.body_id})
