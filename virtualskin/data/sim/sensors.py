"""Sensor models of the simulated robot: exact (``ideal``) or noisy as datasheets say (``realistic``).

Every number of ``REALISTIC`` is a standard deviation of white noise per sample unless it is
called a bias (a constant drawn once per run) or a random walk (per √s); where it comes
from is in docs/simulate.md. White noise given by a datasheet as a noise density
``ρ`` [unit/√Hz] is sampled at the log rate with bandwidth ``rate / 2``: ``σ = ρ √(rate/2)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, fields, replace
from typing import NamedTuple

import numpy as np

from virtualskin.data.sim.kernel import sensor_sample
from virtualskin.errors import SimulationError
from virtualskin.models.conventions import FloatArray

G0 = 9.80665
DEG = np.pi / 180.0


@dataclass(frozen=True)
class NoiseSpec:
    """Sensor noise numbers (SI units); zero everywhere means ideal sensors.

    Encoders: ``encoder_bits`` (0 = no quantization), ``joint_position`` [rad],
    ``joint_velocity`` [rad/s]. Joint torque sensors: ``joint_torque`` [N·m], offset bounded
    by ``joint_torque_offset`` [N·m]. Drives that report their torque from motor current
    (``tau_est``): white current-sensing noise ``motor_torque`` [N·m at the joint]. F/T:
    ``ft_force``/``ft_torque`` [N]/[N·m] per axis, a constant bias bounded by
    ``ft_force_bias``/``ft_torque_bias``. IMU: accelerometer noise density
    ``accel_density`` [m/s²/√Hz] and bias bound ``accel_bias`` [m/s²], gyro noise density
    ``gyro_density`` [rad/s/√Hz] and bias bound ``gyro_bias`` [rad/s], orientation
    noise ``orientation_tilt``/``orientation_yaw`` [rad] and yaw random walk
    ``orientation_yaw_walk`` [rad/√s]. Odometry: position noise ``odom_position`` [m],
    position random walk ``odom_position_walk`` [m/√s], yaw random walk ``odom_yaw_walk``
    [rad/√s], tilt noise ``odom_tilt`` [rad], twist noise ``odom_linear`` [m/s],
    ``odom_angular`` [rad/s].
    """

    name: str
    encoder_bits: int = 0
    joint_position: float = 0.0
    joint_velocity: float = 0.0
    joint_torque: float = 0.0
    joint_torque_offset: float = 0.0
    motor_torque: float = 0.0
    ft_force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ft_torque: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ft_force_bias: float = 0.0
    ft_torque_bias: float = 0.0
    accel_density: float = 0.0
    accel_bias: float = 0.0
    gyro_density: float = 0.0
    gyro_bias: float = 0.0
    orientation_tilt: float = 0.0
    orientation_yaw: float = 0.0
    orientation_yaw_walk: float = 0.0
    odom_position: float = 0.0
    odom_position_walk: float = 0.0
    odom_yaw_walk: float = 0.0
    odom_tilt: float = 0.0
    odom_linear: float = 0.0
    odom_angular: float = 0.0
    torque_constant: float = 0.0

    def accel_sigma(self, rate: float) -> float:
        """Per-sample accelerometer noise [m/s²] at the log rate ``rate`` [Hz]."""
        return self.accel_density * float(np.sqrt(rate / 2.0))

    def gyro_sigma(self, rate: float) -> float:
        """Per-sample gyro noise [rad/s] at the log rate ``rate`` [Hz]."""
        return self.gyro_density * float(np.sqrt(rate / 2.0))

    @property
    def encoder_step(self) -> float:
        """Encoder quantization step [rad] (0 when not quantized)."""
        return 2.0 * np.pi / 2 ** self.encoder_bits if self.encoder_bits else 0.0


IDEAL = NoiseSpec("ideal")

REALISTIC = NoiseSpec(
    "realistic",
    # 14-bit single-turn absolute encoder on the joint side (e.g. AMS AS5047P / AS5048A:
    # 14 bit, 0.022°/LSB), plus 1 LSB of electrical noise.
    encoder_bits=14,
    joint_position=2.0 * np.pi / 2 ** 14,
    # Velocity from the drive (differentiated, filtered encoder): 0.02 rad/s rms.
    joint_velocity=0.02,
    # Strain-gauge joint torque sensors: noise 0.2 N·m rms, residual offset up to 0.3 N·m.
    joint_torque=0.2,
    joint_torque_offset=0.3,
    # tau_est of a current-sensing drive: no datasheet number; assumed 0.1 N·m rms at the
    # joint (the torque-constant error, drawn per run, is the config's).
    motor_torque=0.1,
    # ATI Mini45 (SI-580-20) resolution: Fx, Fy, Fz 1/4 N; Tx, Ty 1/188 N·m, Tz 1/376 N·m.
    ft_force=(0.25, 0.25, 0.25),
    ft_torque=(1 / 188, 1 / 188, 1 / 376),
    ft_force_bias=1.5,
    ft_torque_bias=0.05,
    # Bosch BMI088: accel noise density 175 µg/√Hz, zero-g offset ±20 mg (typ.);
    # gyro noise density 0.014 °/s/√Hz, zero-rate offset ±1 °/s (typ.).
    accel_density=175e-6 * G0,
    accel_bias=20e-3 * G0,
    gyro_density=0.014 * DEG,
    gyro_bias=1.0 * DEG,
    # Orientation of the IMU's own attitude filter (tilt from gravity, yaw integrated):
    # 0.1° rms tilt, 0.2° rms yaw noise, yaw random walk 0.05°/√s.
    orientation_tilt=0.1 * DEG,
    orientation_yaw=0.2 * DEG,
    orientation_yaw_walk=0.05 * DEG,
    # Base odometry (kinematic-inertial filter): 1 mm noise, 1 mm/√s position walk,
    # 0.05°/√s yaw walk, 0.1° tilt noise; twist 0.01 m/s and the gyro's angular noise.
    odom_position=1e-3,
    odom_position_walk=1e-3,
    odom_yaw_walk=0.05 * DEG,
    odom_tilt=0.1 * DEG,
    odom_linear=0.01,
    odom_angular=0.014 * DEG * np.sqrt(500.0),
    torque_constant=1.0,
)

NOISE_MODELS: dict[str, NoiseSpec] = {"ideal": IDEAL, "realistic": REALISTIC}


def noise_model(name: str) -> NoiseSpec:
    """The named noise model; the error lists the choices."""
    if name not in NOISE_MODELS:
        raise SimulationError(f"unknown noise model '{name}'; models: "
                              + ", ".join(NOISE_MODELS))
    return NOISE_MODELS[name]


IDEAL_SENSORS: dict[str, tuple[str, ...]] = {
    "joint_torque": ("joint_torque", "joint_torque_offset", "motor_torque", "torque_constant"),
    "joint_velocity": ("joint_velocity",),
    "encoders": ("joint_position", "encoder_bits"),
    "ft": ("ft_force", "ft_torque", "ft_force_bias", "ft_torque_bias"),
    "imu_acc": ("accel_density", "accel_bias"),
    "gyro": ("gyro_density", "gyro_bias"),
    "imu_orientation": ("orientation_tilt", "orientation_yaw", "orientation_yaw_walk"),
    "odometry": ("odom_position", "odom_position_walk", "odom_yaw_walk", "odom_tilt",
                 "odom_linear", "odom_angular"),
}
"""Per sensor of ``--ideal-sensor``, the ``NoiseSpec`` fields that are zero when it is exact."""


def _zero(value: object) -> object:
    """The zero of a ``NoiseSpec`` field's value (a tuple keeps its length)."""
    if isinstance(value, tuple):
        return tuple(0.0 for _ in value)
    return type(value)(0)  # type: ignore[call-arg]


def with_ideal_sensors(spec: NoiseSpec, sensors: Iterable[str]) -> NoiseSpec:
    """``spec`` with the named sensors (keys of ``IDEAL_SENSORS``) exact: their noise, bias,
    quantization and random walk zero. The other fields and the name stay, so a
    ``SensorModel`` of the result draws the same random numbers as one of ``spec`` (a zero
    field multiplies its draw): the other sensors' readings are identical for one seed.
    The error lists the choices."""
    names = list(sensors)
    unknown = [name for name in names if name not in IDEAL_SENSORS]
    if unknown:
        raise SimulationError(f"unknown ideal sensor '{unknown[0]}'; sensors: "
                              + ", ".join(IDEAL_SENSORS))
    values = {f.name: getattr(spec, f.name) for f in fields(spec)}
    zeros = {key: _zero(values[key]) for name in names for key in IDEAL_SENSORS[name]}
    return replace(spec, **zeros)  # type: ignore[arg-type]


def _small_rotation(x: float, y: float, z: float) -> FloatArray:
    """Rotation matrix of the rotation vector ``(x, y, z)`` [rad] (Rodrigues, scalar maths)."""
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return np.eye(3)
    kx, ky, kz = x / angle, y / angle, z / angle
    s, c = math.sin(angle), math.cos(angle)
    t = 1.0 - c
    return np.array([
        [c + t * kx * kx, t * kx * ky - s * kz, t * kx * kz + s * ky],
        [t * kx * ky + s * kz, c + t * ky * ky, t * ky * kz - s * kx],
        [t * kx * kz - s * ky, t * ky * kz + s * kx, c + t * kz * kz]])


def _yaw(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Readings(NamedTuple):
    """One sample of every sensor of a robot without a ``[lowstate]`` drive
    (``SensorModel.sample``): joint ``position`` [rad], ``velocity`` [rad/s], ``effort``
    [N·m] ``(n_joints,)``; F/T ``ft`` ``(n_ft, 6)`` [N, N·m]; IMU ``accel`` [m/s²], ``gyro``
    [rad/s] ``(3,)``, ``R_imu`` (3, 3); odometry ``odom_position`` [m], ``odom_R`` (3, 3),
    ``odom_linear`` [m/s], ``odom_angular`` [rad/s]."""

    position: FloatArray
    velocity: FloatArray
    effort: FloatArray
    ft: FloatArray
    accel: FloatArray
    gyro: FloatArray
    R_imu: FloatArray
    odom_position: FloatArray
    odom_R: FloatArray
    odom_linear: FloatArray
    odom_angular: FloatArray


class SensorModel:
    """Noisy readings of one run: biases drawn at construction, drifts integrated per sample.

    ``spec``: noise numbers; ``n_joints``, ``n_ft``: sizes; ``rate``: log rate [Hz];
    ``seed``: seeds the generator (``numpy.random.default_rng``).
    """

    def __init__(self, spec: NoiseSpec, n_joints: int, n_ft: int, rate: float, seed: int
                 ) -> None:
        self.spec = spec
        self.rate = rate
        self.dt = 1.0 / rate
        self.ideal = spec == IDEAL or spec.name == "ideal"
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.n_joints = n_joints
        self.torque_offset = rng.uniform(-1, 1, n_joints) * spec.joint_torque_offset
        self.ft_bias = np.concatenate([
            rng.uniform(-1, 1, (n_ft, 3)) * spec.ft_force_bias,
            rng.uniform(-1, 1, (n_ft, 3)) * spec.ft_torque_bias], axis=1)
        self.ft_sigma = np.array([*spec.ft_force, *spec.ft_torque])
        self.accel_bias = rng.uniform(-1, 1, 3) * spec.accel_bias
        self.gyro_bias = rng.uniform(-1, 1, 3) * spec.gyro_bias
        self.accel_sigma = spec.accel_sigma(rate)
        self.gyro_sigma = spec.gyro_sigma(rate)
        self.imu_yaw_drift = 0.0
        self.odom_position_drift = np.zeros(3)
        self.odom_yaw_drift = 0.0
        s = spec
        self._kernel_scalars = np.array([
            s.joint_position, s.joint_velocity, s.joint_torque, s.encoder_step,
            self.accel_sigma, self.gyro_sigma, s.orientation_yaw_walk, np.sqrt(self.dt),
            s.orientation_yaw, s.orientation_tilt, s.odom_position_walk, s.odom_yaw_walk,
            s.odom_position, s.odom_tilt, s.odom_linear, s.odom_angular], dtype=float)

    # ------------------------------------------------------------------ per stream
    def joints(self, position: FloatArray, velocity: FloatArray, effort: FloatArray
               ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Encoder positions [rad], velocities [rad/s] and torque-sensor efforts [N·m]."""
        if self.ideal:
            return position, velocity, effort
        s, rng, n = self.spec, self.rng, self.n_joints
        pos = position + s.joint_position * rng.standard_normal(n)
        step = s.encoder_step
        if step:
            pos = np.round(pos / step) * step
        vel = velocity + s.joint_velocity * rng.standard_normal(n)
        eff = effort + self.torque_offset + s.joint_torque * rng.standard_normal(n)
        return pos, vel, eff

    def encoders(self, position: FloatArray, velocity: FloatArray
                 ) -> tuple[FloatArray, FloatArray]:
        """Encoder positions [rad] and velocities [rad/s] (as ``joints``, no torque sensor)."""
        if self.ideal:
            return position, velocity
        s, rng, n = self.spec, self.rng, self.n_joints
        pos = position + s.joint_position * rng.standard_normal(n)
        step = s.encoder_step
        if step:
            pos = np.round(pos / step) * step
        return pos, velocity + s.joint_velocity * rng.standard_normal(n)

    def ft(self, wrenches: FloatArray) -> FloatArray:
        """F/T readings ``(n_ft, 6)`` [N, N·m] from the true wrenches (same layout)."""
        if self.ideal:
            return wrenches
        noise = self.rng.standard_normal(wrenches.shape) * self.ft_sigma
        return wrenches + self.ft_bias + noise

    def imu(self, accel: FloatArray, gyro: FloatArray, R_world_sensor: FloatArray
            ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Proper acceleration [m/s²], angular velocity [rad/s] and orientation (matrix)."""
        if self.ideal:
            return accel, gyro, R_world_sensor
        s, rng = self.spec, self.rng
        acc = accel + self.accel_bias + self.accel_sigma * rng.standard_normal(3)
        gyr = gyro + self.gyro_bias + self.gyro_sigma * rng.standard_normal(3)
        self.imu_yaw_drift += s.orientation_yaw_walk * np.sqrt(self.dt) * rng.standard_normal()
        tilt = s.orientation_tilt * rng.standard_normal(2)
        yaw = self.imu_yaw_drift + s.orientation_yaw * rng.standard_normal()
        R_noise = _small_rotation(float(tilt[0]), float(tilt[1]), float(yaw))
        return acc, gyr, R_noise @ R_world_sensor

    def odometry(self, position: FloatArray, R_world_base: FloatArray, linear: FloatArray,
                 angular: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The robot's own base estimate: position, orientation, twist (base frame).

        Drift: a random walk of the position (world) and of the yaw, the whole pose rotated
        by the yaw drift about the world z axis through the origin; tilt is not drifting.
        """
        if self.ideal:
            return position, R_world_base, linear, angular
        s, rng = self.spec, self.rng
        root_dt = np.sqrt(self.dt)
        self.odom_position_drift += s.odom_position_walk * root_dt * rng.standard_normal(3)
        self.odom_yaw_drift += s.odom_yaw_walk * root_dt * rng.standard_normal()
        R_drift = _yaw(self.odom_yaw_drift)
        pos = (R_drift @ position + self.odom_position_drift
               + s.odom_position * rng.standard_normal(3))
        tilt = s.odom_tilt * rng.standard_normal(2)
        R = _small_rotation(float(tilt[0]), float(tilt[1]), 0.0) @ R_drift @ R_world_base
        lin = linear + s.odom_linear * rng.standard_normal(3)
        ang = angular + s.odom_angular * rng.standard_normal(3)
        return pos, R, lin, ang

    # ------------------------------------------------------------------ all at once
    def sample(self, position: FloatArray, velocity: FloatArray, effort: FloatArray,
               wrenches: FloatArray, accel: FloatArray, gyro: FloatArray,
               R_world_imu: FloatArray, base_position: FloatArray, R_world_base: FloatArray,
               linear: FloatArray, angular: FloatArray) -> Readings:
        """``joints``, ``ft``, ``imu`` and ``odometry`` of one sample, in that order, from
        one draw of the generator: the same numbers as the four calls (a block of standard
        normals is the sequence of the draws it replaces), the arithmetic compiled
        (``kernel.sensor_sample``)."""
        if self.ideal:
            return Readings(position, velocity, effort, wrenches, accel, gyro, R_world_imu,
                            base_position, R_world_base, linear, angular)
        values = self.sample_values(position, velocity, effort, wrenches, accel, gyro,
                                    R_world_imu, base_position, R_world_base, linear,
                                    angular)
        n, n_ft = self.n_joints, wrenches.size
        k = 3 * n + n_ft
        return Readings(values[0:n], values[n: 2 * n], values[2 * n: 3 * n],
                        values[3 * n: k].reshape(wrenches.shape), values[k: k + 3],
                        values[k + 3: k + 6], values[k + 6: k + 15].reshape(3, 3),
                        values[k + 15: k + 18], values[k + 18: k + 27].reshape(3, 3),
                        values[k + 27: k + 30], values[k + 30: k + 33])

    def sample_values(self, position: FloatArray, velocity: FloatArray, effort: FloatArray,
                      wrenches: FloatArray, accel: FloatArray, gyro: FloatArray,
                      R_world_imu: FloatArray, base_position: FloatArray,
                      R_world_base: FloatArray, linear: FloatArray, angular: FloatArray
                      ) -> FloatArray:
        """``sample``'s eleven readings one after the other in one float64 array
        ``(3 n_joints + 6 n_ft + 33,)``, the matrices row by row: the same numbers."""
        if self.ideal:
            return np.concatenate([np.ravel(np.asarray(x, dtype=float)) for x in (
                position, velocity, effort, wrenches, accel, gyro, R_world_imu,
                base_position, R_world_base, linear, angular)])
        z = self.rng.standard_normal(3 * self.n_joints + wrenches.size + 25)
        out = np.empty(3 * self.n_joints + wrenches.size + 33)
        self.imu_yaw_drift, self.odom_yaw_drift = sensor_sample(
            z, position, velocity, effort, wrenches, accel, gyro, R_world_imu, base_position,
            R_world_base, linear, angular, self._kernel_scalars, self.torque_offset,
            self.ft_bias, self.ft_sigma, self.accel_bias, self.gyro_bias,
            self.odom_position_drift, float(self.imu_yaw_drift), float(self.odom_yaw_drift),
            out)
        return out
