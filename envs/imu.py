"""Six-axis IMU model (Bosch BMI088, the Crazyflie 2.1's IMU), batched over environments (docs/design.md section 5).

Gyro:          omega_B + b_g + n_g   [rad/s]
Accelerometer: f_B + b_a + n_a       [m/s^2],  f_B = R_WB^T (a_W - g_W), so a level drone at rest reads (0, 0, +9.81)

n are white, discretised from the continuous densities as sigma_d = sigma_c * sqrt(rate); b is a per-flight
turn-on bias plus a random walk advanced by sigma_w * sqrt(1 / rate) per sample; outputs saturate at the
sensor's full-scale range.

In flight (each term off at its zero default; envs.realism sets them with their sources):

- Lever arm: an IMU at r from the centre of mass reads f_B + alpha x r + omega x (omega x r), alpha the
  body angular acceleration (finite difference of the body rate between samples).
- Scale factor and cross-axis sensitivity: the true signal is multiplied by I + S + C, S diagonal and C
  off-diagonal, both drawn per flight.
- Temperature: the offsets drift by k dT(t), k drawn per flight per axis, the board warming by
  dT(t) = warmup_delta_k (1 - exp(-t / warmup_tau_s)) from the IMU's reset.
- Rotor vibration: each rotor's imbalance shakes the airframe once per revolution with an amplitude
  proportional to its speed squared (a rotating force in the rotor plane plus an axial part). The
  sensor samples it at `sensor_rate_hz`, where the flight controller's 2nd-order Butterworth low-pass
  (cutoffs `acc_lpf_hz`, `gyro_lpf_hz`) scales and shifts each rotor's line by its response at that
  rate; the stream is then read at `rate_hz`, which aliases what the filter passed. Each rotor's phase is
  integrated from its speed between samples; amplitudes and phases are drawn per rotor per flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from envs.quadrotor import STANDARD_GRAVITY_MPS2
from estimator.constants import GRAVITY_MPS2
from estimator.rotations import quat_to_matrix


@dataclass(frozen=True)
class ImuConfig:
    """IMU sample rate, noise, bias and range. ``noise=False`` gives the exact, bias-free signal;
    ``noise_scale`` multiplies every stochastic term (white noise, bias random walk, turn-on bias)."""

    rate_hz: float = 200.0  # Hz, the paper's IMU stream (docs/design.md section 5)
    gyro_noise_density: float = 2.44e-4  # rad/s/sqrt(Hz), BMI088 datasheet 0.014 deg/s/sqrt(Hz)
    acc_noise_density: float = 1.72e-3  # m/s^2/sqrt(Hz), BMI088 datasheet 175 ug/sqrt(Hz)
    # rad/s^2/sqrt(Hz) and m/s^3/sqrt(Hz), bias random walk (Kalibr's model). The BMI088 datasheet gives no
    # bias instability; these are Allan-variance figures of its predecessor in Bosch's consumer line, the
    # BMI055 of an Intel RealSense D435i (rpng ar_table_dataset, kalibr_imu_chain.yaml, "values from allan
    # plots": 4.13e-5 and 1.11e-6). The EuRoC figures (ADIS16448, 3.0e-3 and 1.94e-5, Burri et al. 2016) are a
    # filter's tuning values, inflated over the sensor's Allan curve, and as a simulation's truth would drift
    # the accelerometer bias by 0.012 m/s^2 in 15 s, as much as the rotor-drag signal of 0.07 m/s of
    # horizontal velocity.
    gyro_bias_random_walk: float = 1.11e-6
    acc_bias_random_walk: float = 4.13e-5
    # rad/s and m/s^2, 1-sigma per axis: BMI088 datasheet typical zero-rate offset +-1 deg/s and zero-g offset
    # +-20 mg, read as one standard deviation.
    gyro_turn_on_bias_std: float = math.radians(1.0)
    acc_turn_on_bias_std: float = 0.020 * STANDARD_GRAVITY_MPS2
    gyro_saturation: float = math.radians(2000.0)  # rad/s, BMI088 largest gyro range +-2000 deg/s
    acc_saturation: float = 24.0 * STANDARD_GRAVITY_MPS2  # m/s^2, BMI088 largest accel range +-24 g
    noise: bool = True
    noise_scale: float = 1.0  # dimensionless, >= 0
    # In-flight errors (module docstring); the zero defaults are the datasheet model.
    gyro_scale_std: float = 0.0  # 1-sigma per-axis gyro scale-factor error (fraction), drawn per flight
    acc_scale_std: float = 0.0  # 1-sigma per-axis accelerometer scale-factor error (fraction), per flight
    gyro_cross_axis_std: float = 0.0  # 1-sigma gyro cross-axis sensitivity (fraction), per flight
    acc_cross_axis_std: float = 0.0  # 1-sigma accelerometer cross-axis sensitivity (fraction), per flight
    gyro_temp_coeff_std: float = 0.0  # rad/s/K, 1-sigma per-axis zero-rate offset temperature coefficient
    acc_temp_coeff_std: float = 0.0  # m/s^2/K, 1-sigma per-axis zero-g offset temperature coefficient
    warmup_delta_k: float = 0.0  # K, the IMU's temperature rise from its reset to steady state
    warmup_tau_s: float = 120.0  # s, time constant of that rise
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, IMU position from the centre of mass, body
    vibration_acc_mps2: float = 0.0  # m/s^2, per-rotor vibration amplitude at vibration_ref_rpm, unfiltered
    vibration_gyro_rad_s: float = 0.0  # rad/s, per-rotor angular vibration amplitude at vibration_ref_rpm
    vibration_spread: float = 0.0  # lognormal sigma of each rotor's amplitude (propeller-to-propeller), per flight
    vibration_axial_ratio: float = 0.5  # axial (body z) vibration as a fraction of the in-plane amplitude
    vibration_ref_rpm: float = 18054.0  # rpm, the hover speed of the 42 g vehicle (QuadrotorParams.hover_rpm)
    sensor_rate_hz: float = 1000.0  # Hz, rate at which the flight controller reads and filters the IMU
    acc_lpf_hz: float = 0.0  # Hz, accelerometer low-pass cutoff at sensor_rate_hz; 0 = unfiltered
    gyro_lpf_hz: float = 0.0  # Hz, gyro low-pass cutoff at sensor_rate_hz; 0 = unfiltered

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "noise":
                if not isinstance(value, bool):
                    raise ValueError(f"ImuConfig.noise={value!r}: expected a bool")
                continue
            if f.name == "lever_arm_m":
                if len(value) != 3 or not all(isinstance(v, (int, float)) and abs(v) < 0.1 for v in value):
                    raise ValueError(f"ImuConfig.lever_arm_m={value!r}: expected three numbers within +-0.1 m")
                continue
            positive = f.name in ("rate_hz", "gyro_saturation", "acc_saturation", "warmup_tau_s",
                                  "vibration_ref_rpm", "sensor_rate_hz")
            finite = isinstance(value, (int, float)) and math.isfinite(value)
            if not (finite and (value > 0 if positive else value >= 0)):
                bound = "> 0" if positive else ">= 0"
                raise ValueError(f"ImuConfig.{f.name}={value!r}: expected a finite number {bound}")
        for name in ("acc_lpf_hz", "gyro_lpf_hz"):
            if getattr(self, name) >= 0.5 * self.sensor_rate_hz:
                raise ValueError(f"ImuConfig.{name}={getattr(self, name)!r}: expected a cutoff below half "
                                 f"sensor_rate_hz ({0.5 * self.sensor_rate_hz} Hz)")
        for name in ("gyro_scale_std", "acc_scale_std", "gyro_cross_axis_std", "acc_cross_axis_std"):
            if getattr(self, name) >= 0.2:
                raise ValueError(f"ImuConfig.{name}={getattr(self, name)!r}: expected a fraction below 0.2")

    @property
    def vibrates(self) -> bool:
        """Whether `Imu.measure` adds rotor vibration (and so needs the rotor speeds)."""
        return self.noise and (self.vibration_acc_mps2 > 0 or self.vibration_gyro_rad_s > 0)

    @property
    def dt_s(self) -> float:
        """Sample interval [s]."""
        return 1.0 / self.rate_hz

    @property
    def gyro_sigma_d(self) -> float:
        """Per-sample gyro white-noise standard deviation [rad/s] (noise on, scale included)."""
        return self.gyro_noise_density * math.sqrt(self.rate_hz) * self.noise_scale

    @property
    def acc_sigma_d(self) -> float:
        """Per-sample accelerometer white-noise standard deviation [m/s^2] (noise on, scale included)."""
        return self.acc_noise_density * math.sqrt(self.rate_hz) * self.noise_scale


def specific_force_body(acc_world: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Specific force f_B = R_WB^T (a_W - g_W) [m/s^2], (B, 3), of world accelerations acc_world (B, 3) [m/s^2]
    at attitudes quat (B, 4) (x, y, z, w); g_W = (0, 0, -9.81)."""
    a = np.asarray(acc_world, dtype=np.float64) + np.array([0.0, 0.0, GRAVITY_MPS2])
    return (a[..., None, :] @ quat_to_matrix(quat))[..., 0, :]  # a^T R = (R^T a)^T


class Imu:
    """A batch of ``num_envs`` independent IMUs sharing one configuration.

    Args:
        config: noise, bias and range settings.
        num_envs: batch size B; every array in and out is (B, 3).

    ``bias_gyro`` and ``bias_acc`` (B, 3) hold the bias that the next ``measure`` adds.
    """

    def __init__(self, config: ImuConfig | None = None, num_envs: int = 1) -> None:
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"Imu num_envs={num_envs!r}: expected an int >= 1")
        self.config = config if config is not None else ImuConfig()
        self.num_envs = num_envs
        self.bias_gyro = np.zeros((num_envs, 3))
        self.bias_acc = np.zeros((num_envs, 3))
        c = self.config
        on = c.noise and c.noise_scale > 0.0
        self._stochastic = on
        self._rw_gyro = c.gyro_bias_random_walk * math.sqrt(c.dt_s) * c.noise_scale
        self._rw_acc = c.acc_bias_random_walk * math.sqrt(c.dt_s) * c.noise_scale
        self._sigma = np.array([c.gyro_sigma_d, c.acc_sigma_d, self._rw_gyro, self._rw_acc])[:, None, None]
        # Per-flight in-flight error state (module docstring), drawn by reset().
        self._in_flight = on and any(getattr(c, n) > 0 for n in (
            "gyro_scale_std", "acc_scale_std", "gyro_cross_axis_std", "acc_cross_axis_std",
            "gyro_temp_coeff_std", "acc_temp_coeff_std", "vibration_acc_mps2", "vibration_gyro_rad_s"))
        self._lever = np.asarray(c.lever_arm_m, dtype=np.float64)
        self._has_lever = bool(np.any(self._lever != 0.0))
        lx, ly, lz = self._lever
        self._lever_skew = np.array([[0.0, -lz, ly], [lz, 0.0, -lx], [-ly, lx, 0.0]])  # [r]x
        self._acc_lpf = _butterworth(c.acc_lpf_hz, c.sensor_rate_hz)
        self._gyro_lpf = _butterworth(c.gyro_lpf_hz, c.sensor_rate_hz)
        self.gyro_matrix = np.broadcast_to(np.eye(3), (num_envs, 3, 3)).copy()
        self.acc_matrix = np.broadcast_to(np.eye(3), (num_envs, 3, 3)).copy()
        self._temp_gyro = np.zeros((num_envs, 3))  # rad/s/K
        self._temp_acc = np.zeros((num_envs, 3))  # m/s^2/K
        self._elapsed = np.zeros(num_envs)  # s since reset
        self._prev_omega: np.ndarray | None = None
        self._rotor_amp = np.ones((num_envs, 4))
        self._rotor_phase = np.zeros((num_envs, 4))  # rad
        self._rotor_axial_phase = np.zeros((num_envs, 4))  # rad, axial vibration's offset from the in-plane one

    def reset(self, rng: np.random.Generator, env_ids: np.ndarray | None = None) -> None:
        """Start new flights for env_ids (all when None): draw each one's turn-on biases."""
        ids = np.arange(self.num_envs) if env_ids is None else np.asarray(env_ids, dtype=np.int64).reshape(-1)
        self._prev_omega = None  # the lever arm's rate difference starts afresh with each flight
        if not self._stochastic:
            self.bias_gyro[ids] = 0.0
            self.bias_acc[ids] = 0.0
            return
        c = self.config
        draw = rng.standard_normal((2, len(ids), 3))
        self.bias_gyro[ids] = draw[0] * (c.gyro_turn_on_bias_std * c.noise_scale)
        self.bias_acc[ids] = draw[1] * (c.acc_turn_on_bias_std * c.noise_scale)
        self._elapsed[ids] = 0.0
        if not self._in_flight:
            return
        n = len(ids)
        self.gyro_matrix[ids] = _sensitivity(rng, n, c.gyro_scale_std, c.gyro_cross_axis_std)
        self.acc_matrix[ids] = _sensitivity(rng, n, c.acc_scale_std, c.acc_cross_axis_std)
        self._temp_gyro[ids] = c.gyro_temp_coeff_std * rng.standard_normal((n, 3))
        self._temp_acc[ids] = c.acc_temp_coeff_std * rng.standard_normal((n, 3))
        self._rotor_amp[ids] = np.exp(c.vibration_spread * rng.standard_normal((n, 4)))
        self._rotor_phase[ids] = rng.uniform(0.0, 2.0 * math.pi, (n, 4))
        self._rotor_axial_phase[ids] = rng.uniform(0.0, 2.0 * math.pi, (n, 4))

    def measure(self, omega_body: np.ndarray, specific_force_body: np.ndarray,
                rng: np.random.Generator, rotor_rpm: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One sample per env: (gyro [rad/s], acc [m/s^2]), each (B, 3), from the true body rate and specific
        force at the centre of mass (B, 3). Adds the lever arm, sensitivity errors, rotor vibration
        (rotor_rpm (B, 4) [rpm], M1..M4, required when `config.vibrates`), the current bias and white
        noise, then advances the bias by one sample interval and saturates. With noise off the inputs come
        back unchanged (up to the lever arm and saturation) and rng is not used."""
        omega = np.asarray(omega_body, dtype=np.float64)
        force = np.asarray(specific_force_body, dtype=np.float64)
        shape = (self.num_envs, 3)
        if omega.shape != shape or force.shape != shape:
            raise ValueError(f"Imu.measure: omega_body {omega.shape} and specific_force_body {force.shape} "
                             f"must both be {shape}")
        c = self.config
        if self._has_lever:
            # alpha x r = alpha @ [r]x and omega x (omega x r) = omega (omega . r) - r |omega|^2.
            r = self._lever
            force = force + omega * (omega @ r)[:, None] - r * (omega * omega).sum(axis=1, keepdims=True)
            if self._prev_omega is not None:
                force = force + ((omega - self._prev_omega) * c.rate_hz) @ self._lever_skew
        self._prev_omega = omega.copy()
        if self._stochastic:
            n = rng.standard_normal((4,) + shape) * self._sigma
            if self._in_flight:
                gyro, acc = self._in_flight_errors(omega, force, self.bias_gyro + n[0], self.bias_acc + n[1],
                                                   rotor_rpm)
            else:
                gyro = omega + self.bias_gyro + n[0]
                acc = force + self.bias_acc + n[1]
            self.bias_gyro += n[2]
            self.bias_acc += n[3]
        else:
            gyro, acc = omega.copy(), force.copy()
        # Saturation with the bare ufuncs: np.clip's Python wrapper costs more than the clipping on (B, 3).
        np.minimum(np.maximum(gyro, -c.gyro_saturation, out=gyro), c.gyro_saturation, out=gyro)
        np.minimum(np.maximum(acc, -c.acc_saturation, out=acc), c.acc_saturation, out=acc)
        return gyro, acc

    def _in_flight_errors(self, omega: np.ndarray, force: np.ndarray, gyro_err: np.ndarray,
                          acc_err: np.ndarray, rotor_rpm: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Sensitivity matrices on the true signal, then the bias and noise terms gyro_err / acc_err, the
        temperature drift and the rotor vibration (module docstring); advances the flight clock."""
        c = self.config
        warm = c.warmup_delta_k * (1.0 - np.exp(-self._elapsed / c.warmup_tau_s))[:, None]  # K
        gyro = (self.gyro_matrix @ omega[:, :, None])[:, :, 0] + gyro_err + self._temp_gyro * warm
        acc = (self.acc_matrix @ force[:, :, None])[:, :, 0] + acc_err + self._temp_acc * warm
        self._elapsed += c.dt_s
        if c.vibrates:
            if rotor_rpm is None:
                raise ValueError("Imu.measure: rotor_rpm (B, 4) is required when ImuConfig vibration is on")
            rpm = np.asarray(rotor_rpm, dtype=np.float64).reshape(self.num_envs, 4)
            w = rpm * (2.0 * math.pi / 60.0)  # rad/s
            # Phase at this sample: the previous one advanced by the rotor speed over one interval.
            self._rotor_phase = np.mod(self._rotor_phase + _SPIN * w * c.dt_s, 2.0 * math.pi)
            level = self._rotor_amp * (rpm / c.vibration_ref_rpm) ** 2 * c.noise_scale  # (B, 4)
            f_hz = w / (2.0 * math.pi)
            zi = np.exp(-2j * math.pi * f_hz / c.sensor_rate_hz)  # z^-1 of each rotor's line
            acc = acc + _vibration(c.vibration_acc_mps2 * level, self._rotor_phase, self._rotor_axial_phase,
                                   _response(self._acc_lpf, zi), c.vibration_axial_ratio)
            gyro = gyro + _vibration(c.vibration_gyro_rad_s * level, self._rotor_phase + 0.5 * math.pi,
                                     self._rotor_axial_phase, _response(self._gyro_lpf, zi),
                                     c.vibration_axial_ratio)
        return gyro, acc


# Propeller spin about body +z, M1..M4 (envs.quadrotor.QuadrotorParams.spin_directions): the sense in which
# each rotor's imbalance force turns.
_SPIN = np.array([1.0, -1.0, 1.0, -1.0])


def _sensitivity(rng: np.random.Generator, n: int, scale_std: float, cross_std: float) -> np.ndarray:
    """(n, 3, 3) sensitivity matrices I + diag(scale) + off-diagonal cross-axis terms."""
    m = cross_std * rng.standard_normal((n, 3, 3))
    m[:, np.arange(3), np.arange(3)] = scale_std * rng.standard_normal((n, 3))
    return np.eye(3) + m


def _butterworth(cutoff_hz: float, rate_hz: float) -> tuple[float, float, float] | None:
    """(b0, a1, a2) of the 2nd-order Butterworth low-pass with cutoff_hz at rate_hz (bilinear transform,
    prewarped: the Crazyflie firmware's lpf2p; b1 = 2 b0, b2 = b0); None where cutoff_hz is 0 (no filter)."""
    if cutoff_hz <= 0.0:
        return None
    ohm = math.tan(math.pi * cutoff_hz / rate_hz)
    c = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
    return (ohm * ohm / c, 2.0 * (ohm * ohm - 1.0) / c, (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / c)


def _response(coeffs: tuple[float, float, float] | None, zi: np.ndarray) -> np.ndarray:
    """Complex response of a `_butterworth` filter at z^-1 = zi. A digital filter's response is periodic in
    its sample rate, so a line above the Nyquist rate gets its alias's gain."""
    if coeffs is None:
        return np.ones_like(zi)
    b0, a1, a2 = coeffs
    return b0 * (1.0 + zi) ** 2 / (1.0 + a1 * zi + a2 * zi * zi)


def _vibration(amp: np.ndarray, phase: np.ndarray, axial_phase: np.ndarray, response: np.ndarray,
               axial_ratio: float) -> np.ndarray:
    """(B, 3) vibration summed over four rotors: a force of amplitude amp (B, 4) turning in the rotor plane
    at phase (B, 4) plus an axial part, each line scaled and shifted by the filter response (B, 4)."""
    a = amp * np.abs(response)
    theta = phase + np.angle(response)
    return np.stack([(a * np.cos(theta)).sum(axis=1), (a * np.sin(theta)).sum(axis=1),
                     (axial_ratio * a * np.cos(theta + axial_phase)).sum(axis=1)], axis=1)
