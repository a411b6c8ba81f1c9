"""Sensor models: what each sensor reports given the plant's truth.

Numbers: shared REFERENCE_DATA.md section 4 (values marked [verify] there are
config defaults in :mod:`framework.config.sim`). Every model draws from its own
seeded generator, so a seed fixes every reading and one sensor's settings do
not change another's noise. ``ideal`` turns noise, bias, gain errors,
hysteresis and quantisation off; rates and delays stay.
"""

from __future__ import annotations

import math

import numpy as np

from framework.config.device import JointSpec, MountSpec
from framework.config.sim import ImuModelConfig, InsoleModelConfig, LoadCellModelConfig
from framework.signals import FloatArray
from hal.sim.terrain import clip

GRAVITY = 9.81


def planar_to_sensor(fx: float, fz: float, pitch: float) -> tuple[float, float]:
    """World (x, z) components into a frame pitched by ``pitch`` about +y."""
    c, s = math.cos(pitch), math.sin(pitch)
    return c * fx - s * fz, s * fx + c * fz


class EncoderModel:
    """Output-side position from a motor-side incremental encoder (quantised
    to one count through the gear), velocity as the drive computes it (count
    difference over a window), torque as the drive reports it."""

    def __init__(self, spec: JointSpec, torque_noise_nm: float, ideal: bool,
                 rng: np.random.Generator) -> None:
        self.resolution_rad = 2.0 * math.pi / (spec.encoder_counts_per_rev * spec.gear_ratio)
        self.torque_noise = 0.0 if ideal else torque_noise_nm
        self.ideal = ideal
        self.rng = rng

    def position(self, q: float) -> float:
        if self.ideal:
            return q
        return round(q / self.resolution_rad) * self.resolution_rad

    def torque(self, applied_nm: float) -> float:
        if self.torque_noise == 0.0:
            return applied_nm
        return applied_nm + self.torque_noise * float(self.rng.standard_normal())


class LoadCellModel:
    """y = sat((I + X) w + b(t) + n) on (fx, fy, fz, mx, my, mz), sensor frame."""

    def __init__(self, config: LoadCellModelConfig, mount: MountSpec, ideal: bool,
                 rng: np.random.Generator) -> None:
        self.fs = np.array(config.full_scale, dtype=float)
        self.mount = mount
        self.ideal = ideal
        self.rng = rng
        ratio = np.outer(self.fs, 1.0 / self.fs)
        cross = rng.uniform(-config.crosstalk_fs, config.crosstalk_fs, (6, 6)) * ratio
        np.fill_diagonal(cross, 0.0)
        self.gain = np.eye(6) + (0.0 if ideal else 1.0) * cross
        self.drift_sd = config.drift_fs_per_min * self.fs
        self.noise_sd = config.noise_fs * self.fs
        self.bias = np.zeros(6)
        self.t_last: float | None = None
        self.saturated = False
        # Plain floats and work buffers of the per-tick path.
        self._mount = (mount.x_m, mount.z_m, mount.pitch_rad)
        self._neg_fs = -self.fs
        self._true = np.zeros(6)
        self._draw = np.zeros(6)
        self._scaled = np.zeros(6)

    def sample(self, t: float, socket_wrench: FloatArray, socket_pitch: float) -> FloatArray:
        """Reading at ``t`` for the human's wrench on the prosthesis (world fx,
        fz, my about +y at the socket origin) with the socket at ``socket_pitch``."""
        fx, fz, my = socket_wrench.tolist()
        mx, mz, mount_pitch = self._mount
        pitch = socket_pitch + mount_pitch
        # Moment about the sensor point, offset (x_m, z_m) in the socket frame.
        c, s = math.cos(socket_pitch), math.sin(socket_pitch)
        rx = c * mx + s * mz
        rz = -s * mx + c * mz
        my_p = my - rz * fx + rx * fz
        sx, sz = planar_to_sensor(fx, fz, pitch)
        true = self._true
        true[:] = (sx, 0.0, sz, 0.0, my_p, 0.0)
        if self.ideal:
            return true.copy()
        draw = self._draw
        if self.t_last is not None and t > self.t_last:
            step = math.sqrt((t - self.t_last) / 60.0)
            self.rng.standard_normal(out=draw)
            draw *= np.multiply(self.drift_sd, step, out=self._scaled)
            self.bias += draw
        self.t_last = t
        y = np.dot(self.gain, true)
        y += self.bias
        self.rng.standard_normal(out=draw)
        draw *= self.noise_sd
        y += draw
        self.saturated = bool(np.greater(np.abs(y, out=self._scaled), self.fs).any())
        return np.asarray(clip(y, self._neg_fs, self.fs, out=y))


class InsoleModel:
    """Tactilus-like piezoresistive cells: fixed and per-step gain errors,
    play-operator hysteresis (widest, ``hysteresis`` x recent peak, at half the
    peak; closed at zero load so an unloaded cell reads zero plus noise), white
    noise, clipping at zero and full scale, quantisation."""

    def __init__(self, config: InsoleModelConfig, n_cells: int, full_scale_kpa: float, ideal: bool,
                 rng: np.random.Generator) -> None:
        self.config = config
        self.fs = full_scale_kpa
        self.ideal = ideal
        self.rng = rng
        self.gain = 1.0 + (0.0 if ideal else config.gain_sd) * rng.standard_normal(n_cells)
        self.step_gain = np.ones(n_cells)
        self.output = np.zeros(n_cells)
        self.peak = np.zeros(n_cells)
        self.lsb = full_scale_kpa / (2 ** config.bits - 1)
        self.t_last: float | None = None
        self.saturated = False
        # Plain floats and work buffers of the scan (no config access or temporaries per scan).
        self._peak_memory_s = config.peak_memory_s
        self._width_scale = 4.0 * config.hysteresis
        self._noise_kpa = config.noise_fs * full_scale_kpa
        self._p, self._width, self._lo, self._hi, self._noise = (np.zeros(n_cells) for _ in range(5))

    def new_step(self) -> None:
        """Redraw the per-step gain (called at every foot strike)."""
        if not self.ideal:
            self.step_gain = 1.0 + self.config.step_gain_sd * self.rng.standard_normal(self.gain.size)

    def scan(self, t: float, true_kpa: FloatArray) -> FloatArray:
        """One scan of the true cell pressures (kPa); returns the reported map."""
        if self.ideal:
            out = clip(true_kpa, 0.0, self.fs)
            self.saturated = bool(true_kpa.max() > self.fs)
            return np.asarray(out)
        p = np.multiply(true_kpa, self.gain, out=self._p)
        p *= self.step_gain
        decay = 1.0 if self.t_last is None else math.exp(-(t - self.t_last) / self._peak_memory_s)
        self.t_last = t
        peak = self.peak
        peak *= decay
        np.maximum(peak, p, out=peak)
        # Play-operator width: hysteresis x peak at half the recent peak, closing to
        # zero at no load and at the peak (the loop of a real cell closes there).
        width = np.maximum(peak, 1e-9, out=self._width)
        np.divide(p, width, out=width)
        np.subtract(1.0, width, out=width)
        width *= p
        width *= self._width_scale
        np.maximum(width, 0.0, out=width)
        clip(self.output, np.subtract(p, width, out=self._lo), np.add(p, width, out=self._hi),
             out=self.output)
        noisy = self.rng.standard_normal(out=self._noise)
        noisy *= self._noise_kpa
        noisy += self.output
        self.saturated = bool(noisy.max() >= self.fs)
        clip(noisy, 0.0, self.fs, out=noisy)
        noisy /= self.lsb
        reading = np.rint(noisy)
        reading *= self.lsb
        return reading


class ImuModel:
    """MEMS IMU on the socket: onboard-filter orientation (pitch about y),
    gyro with bias instability and white noise, accelerometer (specific force,
    sensor frame) with turn-on bias and white noise."""

    def __init__(self, config: ImuModelConfig, mount: MountSpec, ideal: bool,
                 rng: np.random.Generator) -> None:
        self.config = config
        self.mount = mount
        self.ideal = ideal
        self.rng = rng
        bandwidth = math.sqrt(config.rate_hz / 2.0)
        self.gyro_sd = math.radians(config.gyro_noise_deg_s_rthz) * bandwidth
        self.accel_sd = config.accel_noise_ug_rthz * 1e-6 * GRAVITY * bandwidth
        instability = math.radians(config.gyro_bias_instability_deg_h) / 3600.0
        self.gyro_bias = instability * rng.standard_normal(3)
        self.gyro_walk = instability / math.sqrt(3600.0)  # per sqrt(s) [verify]
        self.accel_bias = config.accel_bias_mg * 1e-3 * GRAVITY * rng.uniform(-1.0, 1.0, 3)
        self.orientation_sd = math.radians(config.orientation_noise_deg)
        self.t_last: float | None = None
        self._mount = (mount.x_m, mount.z_m, mount.pitch_rad)
        if ideal:
            self.gyro_bias[:] = 0.0
            self.accel_bias[:] = 0.0

    def sample(self, t: float, q: FloatArray, qd: FloatArray,
               qdd: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(quat wxyz, gyro rad/s, accel m/s^2) for socket state (q, qd, qdd)."""
        pitch, rate, alpha = float(q[2]), float(qd[2]), float(qdd[2])
        mx, mz, mount_pitch = self._mount
        c, s = math.cos(pitch), math.sin(pitch)
        rx = c * mx + s * mz
        rz = -s * mx + c * mz
        ax = float(qdd[0]) + alpha * rz - rate * rate * rx
        az = float(qdd[1]) - alpha * rx - rate * rate * rz
        sensor_pitch = pitch + mount_pitch
        fx, fz = planar_to_sensor(ax, az + GRAVITY, sensor_pitch)
        gyro = np.array([0.0, rate, 0.0])
        accel = np.array([fx, 0.0, fz])
        if not self.ideal:
            if self.t_last is not None and t > self.t_last:
                self.gyro_bias += self.gyro_walk * math.sqrt(t - self.t_last) * self.rng.standard_normal(3)
            gyro += self.gyro_bias + self.gyro_sd * self.rng.standard_normal(3)
            accel += self.accel_bias + self.accel_sd * self.rng.standard_normal(3)
            sensor_pitch += self.orientation_sd * float(self.rng.standard_normal())
        self.t_last = t
        half = 0.5 * sensor_pitch
        quat = np.array([math.cos(half), 0.0, math.sin(half), 0.0])
        return quat, gyro, accel
