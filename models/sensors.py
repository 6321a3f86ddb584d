"""Automotive-grade sensor noise for logged tests: IMU noise and bias, wheel-speed encoder, steering angle.

``apply_sensor_noise`` corrupts the measured channels of a logged test (``swa``, ``omega_*``, ``ax``, ``ay``,
``yaw_rate``) and leaves everything else, in particular the ground truth ``vx`` and ``vy``, untouched. It is a
pure function of the frame, the noise description and the seed: same inputs, same bytes.

Models, per channel:

* accelerometer (``ax``, ``ay``): constant bias (one draw per run) + white sensor noise of the given noise
  density over the Nyquist band of the log + white vehicle vibration that passes the sensor's low-pass filter;
* gyro (``yaw_rate``): constant bias + white noise from the noise density;
* wheel speeds (``omega_*``): a tooth-wheel encoder. The wheel angle is integrated from the true spin rate,
  tooth edges are found where it crosses the (slightly uneven) tooth pitch, edge times get electronic jitter
  and the ECU timer resolution, and the reported speed is the nominal angle between the first and last edge
  inside the sample interval divided by their time difference (period measurement, as ABS ECUs do); with fewer
  than two edges in the interval the last tooth period is used, bounded by the time since the last edge, and
  the speed reads 0 after ``wheel_stop_timeout_s`` without an edge. Optionally rounded to the CAN signal
  resolution;
* steering-wheel angle (``swa``): constant offset + quantisation to the sensor resolution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

G = 9.81  # m/s^2
WHEEL_COLUMNS = ("omega_fl", "omega_fr", "omega_rl", "omega_rr")
MEASURED_COLUMNS = ("swa", *WHEEL_COLUMNS, "ax", "ay", "yaw_rate")

# Substeps per log sample used to integrate the wheel angle and locate tooth edges (40 Hz -> 2 kHz).
_ENCODER_SUBSTEPS = 50


@dataclass(frozen=True)
class SensorNoise:
    """Sensor error parameters (defaults: ESC sensor cluster, ABS wheel-speed sensors, steering-angle sensor).

    Bias entries are standard deviations of a constant offset drawn once per run; noise densities are white.
    """

    # Accelerometer. Automotive MEMS accelerometers of ESC/airbag grade specify 100-300 ug/sqrt(Hz); we take
    # the upper end (assumption). Offset: a Hyundai ESP yaw-rate/lateral-G sensor shop manual gives +-0.09 g
    # within life and temperature, uncompensated; the ESC compensates most of it at standstill, so 0.1 m/s^2
    # (~0.01 g) residual is assumed.
    accel_noise_density_ug_per_rthz: float = 300.0
    accel_bias_std_mps2: float = 0.1
    # Body vibration (road, powertrain) inside the sensor's 20-40 Hz bandwidth: assumption, typical of logged
    # passenger-car accelerometer signals on smooth asphalt.
    accel_vibration_std_mps2: float = 0.05
    # Gyro (yaw rate). Automotive MEMS gyros: 0.004-0.02 deg/s/sqrt(Hz) (car-grade selection guides); the
    # upper end is taken. Offset: the same shop manual gives 3.75 deg/s within life, uncompensated; 0.3 deg/s
    # residual after standstill offset compensation is assumed.
    gyro_noise_density_dps_per_rthz: float = 0.02
    gyro_bias_std_dps: float = 0.3
    # Wheel-speed encoder: ABS tone rings carry 43-48 teeth (48 taken). Tooth pitch error (manufacturing and
    # run-out) 0.3 % of a pitch, fixed per wheel; edge jitter of the active sensor and ECU input capture 10
    # us; ECU timer resolution 1 us (assumptions within the ranges of production hardware).
    wheel_teeth_per_rev: int = 48
    wheel_pitch_error_std_frac: float = 0.003
    wheel_edge_jitter_s: float = 10e-6
    wheel_timer_resolution_s: float = 1e-6
    wheel_stop_timeout_s: float = 0.3
    # CAN wheel-speed signal resolution: production DBCs use 1/100 to 1/32 kph; 1/32 kph taken. Applied only
    # when the wheel radius is known (``apply_sensor_noise(..., wheel_radius_m=...)``).
    wheel_speed_lsb_kph: float = 1.0 / 32.0
    # Steering-angle sensor: 0.1 deg resolution at the steering wheel (typical optical/magnetic SAS); offset
    # after the straight-ahead calibration 0.3 deg (assumption).
    swa_resolution_deg: float = 0.1
    swa_bias_std_deg: float = 0.3

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"SensorNoise.{f.name} must be a finite number >= 0, got {v!r}")
        if not isinstance(self.wheel_teeth_per_rev, int) or self.wheel_teeth_per_rev < 1:
            raise ValueError(f"SensorNoise.wheel_teeth_per_rev must be a positive integer, "
                             f"got {self.wheel_teeth_per_rev!r}")
        if self.wheel_stop_timeout_s <= 0:
            raise ValueError("SensorNoise.wheel_stop_timeout_s must be > 0")

    @classmethod
    def none(cls) -> SensorNoise:
        """No bias, no white noise, perfect encoder teeth, no jitter, no quantisation of swa or CAN."""
        return cls(accel_noise_density_ug_per_rthz=0.0, accel_bias_std_mps2=0.0, accel_vibration_std_mps2=0.0,
                   gyro_noise_density_dps_per_rthz=0.0, gyro_bias_std_dps=0.0, wheel_pitch_error_std_frac=0.0,
                   wheel_edge_jitter_s=0.0, wheel_timer_resolution_s=0.0, wheel_speed_lsb_kph=0.0,
                   swa_resolution_deg=0.0, swa_bias_std_deg=0.0)

    def as_dict(self) -> dict[str, float | int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _quantise(x: np.ndarray, step: float) -> np.ndarray:
    return x if step <= 0 else np.round(x / step) * step


def encoder_wheel_speed(t_s: np.ndarray, omega_rad_s: np.ndarray, noise: SensorNoise,
                        rng: np.random.Generator) -> np.ndarray:
    """Wheel spin rate as a tooth-wheel encoder and an ABS ECU report it at the sample times ``t_s`` (rad/s).

    ``omega_rad_s`` is the true spin rate at ``t_s`` (negative values are read as standing still).
    """
    t_out = np.asarray(t_s, dtype=float)
    w_out = np.maximum(np.asarray(omega_rad_s, dtype=float), 0.0)
    # Pre-roll: the wheel turned at its first rate before the log began, so the first samples have edges.
    dt0 = float(t_out[1] - t_out[0]) if len(t_out) > 1 else 0.025
    t = np.concatenate([[t_out[0] - noise.wheel_stop_timeout_s - dt0], t_out])
    w = np.concatenate([w_out[:1], w_out])
    n_teeth = noise.wheel_teeth_per_rev
    pitch = 2.0 * math.pi / n_teeth
    # Draws in a fixed order: phase, pitch errors, jitter.
    phase = rng.uniform(0.0, pitch)
    pitch_err = rng.normal(0.0, noise.wheel_pitch_error_std_frac * pitch, n_teeth)
    pitch_err -= pitch_err.mean()  # the ring closes on itself
    # Wheel angle on a fine grid: omega linear between samples, angle by the trapezoidal rule.
    s = np.linspace(0.0, 1.0, _ENCODER_SUBSTEPS, endpoint=False)
    tf = np.concatenate([(t[:-1, None] + np.diff(t)[:, None] * s[None, :]).ravel(), t[-1:]])
    wf = np.interp(tf, t, w)
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (wf[1:] + wf[:-1]) * np.diff(tf))])
    # Tooth edges: edge k sits at k*pitch + phase + error of tooth (k mod N).
    k_max = int(math.floor((theta[-1] - phase) / pitch)) if theta[-1] > phase else -1
    k = np.arange(k_max + 1)
    theta_edge = k * pitch + phase + pitch_err[k % n_teeth]
    keep = (theta_edge > theta[0]) & (theta_edge <= theta[-1])
    k, theta_edge = k[keep], theta_edge[keep]
    # Invert the (non-decreasing) angle: first time the wheel reaches each edge angle.
    idx = np.clip(np.searchsorted(theta, theta_edge, side="left"), 1, len(theta) - 1)
    th0, th1 = theta[idx - 1], theta[idx]
    frac = np.where(th1 > th0, (theta_edge - th0) / np.where(th1 > th0, th1 - th0, 1.0), 1.0)
    t_edge = tf[idx - 1] + frac * (tf[idx] - tf[idx - 1])
    t_edge = t_edge + rng.normal(0.0, noise.wheel_edge_jitter_s, t_edge.size)
    t_edge = _quantise(t_edge, noise.wheel_timer_resolution_s)
    order = np.argsort(t_edge, kind="stable")
    t_edge = t_edge[order]
    k = k[order]
    # Report at each sample: period measurement over the edges of the last sample interval.
    dt = np.diff(t, prepend=t[0] - (t[1] - t[0] if len(t) > 1 else 0.025))
    hi = np.searchsorted(t_edge, t, side="right") - 1  # last edge at or before t_i
    lo = np.searchsorted(t_edge, t - dt, side="right")  # first edge after t_i - dt
    out = np.zeros_like(t)
    many = (hi - lo) >= 1
    if many.any():
        span_t = t_edge[hi[many]] - t_edge[lo[many]]
        # the ECU counts teeth between the edges (nominal pitch), so pitch errors show as noise
        span_theta = (k[hi[many]] - k[lo[many]]) * pitch
        out[many] = np.where(span_t > 0, span_theta / np.where(span_t > 0, span_t, 1.0), 0.0)
    few = ~many & (hi >= 1)
    if few.any():
        h = hi[few]
        period = np.maximum(t_edge[h] - t_edge[h - 1], 1e-9) / np.maximum(k[h] - k[h - 1], 1)
        since = t[few] - t_edge[h]
        val = pitch / np.maximum(period, since)
        out[few] = np.where(since > noise.wheel_stop_timeout_s, 0.0, val)
    return out[1:]


def apply_sensor_noise(frame: pd.DataFrame, noise: SensorNoise, seed: int,
                       wheel_radius_m: float | None = None) -> pd.DataFrame:
    """A copy of ``frame`` with the measured channels corrupted by ``noise``; seeded and deterministic.

    ``frame`` needs ``t`` (s, strictly increasing) and every measured column: ``swa`` (rad), ``omega_fl`` ..
    ``omega_rr`` (rad/s), ``ax``, ``ay`` (m/s^2), ``yaw_rate`` (rad/s). Other columns, the ground truth
    ``vx``, ``vy`` among them, are copied unchanged. ``wheel_radius_m`` (R_e) expresses the CAN wheel-speed
    resolution ``noise.wheel_speed_lsb_kph`` in rad/s; without it that rounding is skipped (the encoder model
    still applies).
    """
    if not isinstance(noise, SensorNoise):
        raise TypeError(f"noise must be a SensorNoise, got {type(noise).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    missing = [c for c in ("t", *MEASURED_COLUMNS) if c not in frame.columns]
    if missing:
        raise ValueError(f"apply_sensor_noise: frame lacks column(s) {', '.join(missing)}")
    if wheel_radius_m is not None and not (math.isfinite(wheel_radius_m) and 0 < wheel_radius_m <= 1.0):
        raise ValueError(f"wheel_radius_m must lie in (0, 1] m, got {wheel_radius_m!r}")
    t = frame["t"].to_numpy(dtype=float)
    if len(t) < 2:
        raise ValueError(f"apply_sensor_noise: needs at least 2 rows, has {len(t)}")
    for c in ("t", *MEASURED_COLUMNS):
        if not np.isfinite(frame[c].to_numpy(dtype=float)).all():
            raise ValueError(f"apply_sensor_noise: column '{c}' has non-finite values")
    if (np.diff(t) <= 0).any():
        i = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"apply_sensor_noise: column 't' is not strictly increasing at row {i + 2}")

    dt = float(np.median(np.diff(t)))
    band_hz = 0.5 / dt  # white noise over the Nyquist band of the log
    n = len(t)
    # One independent stream per channel, in a fixed order: adding a channel later changes no other channel.
    streams = dict(zip(MEASURED_COLUMNS, (np.random.default_rng(s) for s in
                                          np.random.SeedSequence(int(seed)).spawn(len(MEASURED_COLUMNS)))))
    out = frame.copy()

    for c in ("ax", "ay"):
        rng = streams[c]
        bias = rng.normal(0.0, noise.accel_bias_std_mps2)
        sigma = noise.accel_noise_density_ug_per_rthz * 1e-6 * G * math.sqrt(band_hz)
        white = rng.normal(0.0, 1.0, n) * math.hypot(sigma, noise.accel_vibration_std_mps2)
        out[c] = frame[c].to_numpy(dtype=float) + bias + white

    rng = streams["yaw_rate"]
    bias = math.radians(rng.normal(0.0, noise.gyro_bias_std_dps))
    sigma = math.radians(noise.gyro_noise_density_dps_per_rthz) * math.sqrt(band_hz)
    out["yaw_rate"] = frame["yaw_rate"].to_numpy(dtype=float) + bias + rng.normal(0.0, sigma, n)

    lsb_rad_s = (noise.wheel_speed_lsb_kph / 3.6 / wheel_radius_m) if wheel_radius_m else 0.0
    for c in WHEEL_COLUMNS:
        w = encoder_wheel_speed(t, frame[c].to_numpy(dtype=float), noise, streams[c])
        out[c] = _quantise(w, lsb_rad_s)

    rng = streams["swa"]
    offset = math.radians(rng.normal(0.0, noise.swa_bias_std_deg))
    swa = frame["swa"].to_numpy(dtype=float) + offset
    out["swa"] = _quantise(swa, math.radians(noise.swa_resolution_deg))
    return out


__all__ = ["MEASURED_COLUMNS", "WHEEL_COLUMNS", "SensorNoise", "apply_sensor_noise", "encoder_wheel_speed"]
