"""Maneuver input profiles as small composable specs: a steering profile plus a speed profile.

A steering profile gives the steering-wheel angle swa(t) in rad, a speed profile the target vx(t) in m/s;
both are frozen dataclasses evaluated vectorised over a time array (shape (n,) -> (n,)). A ``Maneuver`` pairs
one of each with a duration. Angles in specs are in degrees at the steering wheel and speeds in kph where the
field name says so. Steering transitions are smoothed (cosine ramps of ``ramp_s``), as a driver or a
steering robot would apply them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

KPH = 1.0 / 3.6


def _ramp(t, t0, dur):
    """Smooth 0 -> 1 step (half-cosine) starting at t0 lasting dur seconds."""
    if dur <= 0:
        return (np.asarray(t) >= t0).astype(float)
    x = np.clip((np.asarray(t, dtype=float) - t0) / dur, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(math.pi * x)


# --- steering profiles ----------------------------------------------------------------------

@dataclass(frozen=True)
class NoSteer:
    def swa(self, t):
        return np.zeros_like(np.asarray(t, dtype=float))


@dataclass(frozen=True)
class StepSteer:
    """Step to ``swa_deg`` at ``t_start_s`` over ``ramp_s``, held."""

    swa_deg: float
    t_start_s: float = 1.0
    ramp_s: float = 0.15

    def swa(self, t):
        return math.radians(self.swa_deg) * _ramp(t, self.t_start_s, self.ramp_s)


@dataclass(frozen=True)
class RampSteer:
    """Steering increasing at ``rate_deg_s`` from ``t_start_s`` (slow ramp: quasi-steady cornering)."""

    rate_deg_s: float
    t_start_s: float = 1.0
    max_deg: float = 720.0

    def swa(self, t):
        t = np.asarray(t, dtype=float)
        return np.radians(np.clip(self.rate_deg_s * (t - self.t_start_s), -self.max_deg, self.max_deg)
                          * (t >= self.t_start_s))


@dataclass(frozen=True)
class SineSteer:
    """``cycles`` periods of a sine of ``amplitude_deg`` at ``freq_hz`` starting at ``t_start_s``."""

    amplitude_deg: float
    freq_hz: float
    cycles: float = 1.0
    t_start_s: float = 1.0

    def swa(self, t):
        t = np.asarray(t, dtype=float)
        tau = t - self.t_start_s
        on = (tau >= 0) & (tau <= self.cycles / self.freq_hz)
        return np.where(on, math.radians(self.amplitude_deg) * np.sin(2 * math.pi * self.freq_hz * tau), 0.0)


@dataclass(frozen=True)
class LaneChange:
    """Single lane change: one sine period of ``amplitude_deg`` over ``period_s``; double: two, opposite,
    separated by ``hold_s`` (a steering approximation of the ISO 3888 path)."""

    amplitude_deg: float
    period_s: float = 2.0
    double: bool = False
    hold_s: float = 1.0
    t_start_s: float = 1.0

    def swa(self, t):
        one = SineSteer(self.amplitude_deg, 1.0 / self.period_s, 1.0, self.t_start_s).swa(t)
        if not self.double:
            return one
        t2 = self.t_start_s + self.period_s + self.hold_s
        return one - SineSteer(self.amplitude_deg, 1.0 / self.period_s, 1.0, t2).swa(t)


@dataclass(frozen=True)
class Slalom:
    amplitude_deg: float
    freq_hz: float = 0.5
    cycles: int = 4
    t_start_s: float = 1.0

    def swa(self, t):
        return SineSteer(self.amplitude_deg, self.freq_hz, self.cycles, self.t_start_s).swa(t)


@dataclass(frozen=True)
class Flick:
    """Step steer of ``swa_deg`` held ``hold_s``, then a larger counter-steer of ``-counter_ratio * swa_deg``."""

    swa_deg: float
    counter_ratio: float = 1.5
    hold_s: float = 0.8
    ramp_s: float = 0.2
    t_start_s: float = 1.0

    def swa(self, t):
        first = _ramp(t, self.t_start_s, self.ramp_s)
        second = _ramp(t, self.t_start_s + self.ramp_s + self.hold_s, self.ramp_s)
        a = math.radians(self.swa_deg)
        return a * first - a * (1.0 + self.counter_ratio) * second


@dataclass(frozen=True)
class SteerSamples:
    """Replay of sampled steering (t in s, swa in rad), linear between samples."""

    t_s: tuple[float, ...]
    swa_rad: tuple[float, ...]

    def swa(self, t):
        return np.interp(np.asarray(t, dtype=float), self.t_s, self.swa_rad)


# --- speed profiles -------------------------------------------------------------------------

@dataclass(frozen=True)
class ConstantSpeed:
    speed_kph: float

    def vx(self, t):
        return np.full_like(np.asarray(t, dtype=float), self.speed_kph * KPH)


@dataclass(frozen=True)
class SpeedRamp:
    """From ``v0_kph`` to ``v1_kph`` at ``slope_mps2`` (signed by direction), starting at ``t_start_s``."""

    v0_kph: float
    v1_kph: float
    slope_mps2: float
    t_start_s: float = 1.0

    def vx(self, t):
        t = np.asarray(t, dtype=float)
        v0, v1 = self.v0_kph * KPH, self.v1_kph * KPH
        sgn = 1.0 if v1 >= v0 else -1.0
        v = v0 + sgn * abs(self.slope_mps2) * np.clip(t - self.t_start_s, 0.0, None)
        return np.minimum(v, v1) if sgn > 0 else np.maximum(v, v1)

    def duration_s(self) -> float:
        return self.t_start_s + abs(self.v1_kph - self.v0_kph) * KPH / abs(self.slope_mps2)


@dataclass(frozen=True)
class SpeedPoints:
    """Piecewise-linear speed through (t_s, speed_kph) points (acceleration and braking tests)."""

    t_s: tuple[float, ...]
    speed_kph: tuple[float, ...]

    def vx(self, t):
        return np.interp(np.asarray(t, dtype=float), self.t_s, np.asarray(self.speed_kph) * KPH)


@dataclass(frozen=True)
class SpeedSamples:
    """Replay of a sampled speed (t in s, vx in m/s)."""

    t_s: tuple[float, ...]
    vx_mps: tuple[float, ...]

    def vx(self, t):
        return np.interp(np.asarray(t, dtype=float), self.t_s, self.vx_mps)


@dataclass(frozen=True)
class Maneuver:
    """A steering profile, a speed profile and a duration (s)."""

    name: str
    steer: object
    speed: object
    duration_s: float
    params: dict = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        if not (self.duration_s > 0 and math.isfinite(self.duration_s)):
            raise ValueError(f"maneuver '{self.name}': duration_s must be positive, got {self.duration_s}")

    def swa(self, t):
        return self.steer.swa(t)

    def vx(self, t):
        return self.speed.vx(t)


# --- the named maneuvers ---------------------------------------------------------------------

def straight(speed_kph: float, duration_s: float = 10.0) -> Maneuver:
    return Maneuver("straight", NoSteer(), ConstantSpeed(speed_kph), duration_s, {"speed_kph": speed_kph})


def step_steer(speed_kph: float, swa_deg: float, duration_s: float = 8.0, t_start_s: float = 1.0) -> Maneuver:
    return Maneuver("step steer", StepSteer(swa_deg, t_start_s), ConstantSpeed(speed_kph), duration_s,
                    {"speed_kph": speed_kph, "swa_deg": swa_deg})


def ramp_steer(speed_kph: float, rate_deg_s: float, duration_s: float = 20.0) -> Maneuver:
    return Maneuver("ramp steer", RampSteer(rate_deg_s), ConstantSpeed(speed_kph), duration_s,
                    {"speed_kph": speed_kph, "rate_deg_s": rate_deg_s})


def sine_steer(speed_kph: float, amplitude_deg: float, freq_hz: float, cycles: float = 3.0) -> Maneuver:
    return Maneuver("sine steer", SineSteer(amplitude_deg, freq_hz, cycles), ConstantSpeed(speed_kph),
                    2.0 + cycles / freq_hz + 2.0,
                    {"speed_kph": speed_kph, "amplitude_deg": amplitude_deg, "freq_hz": freq_hz})


def lane_change(speed_kph: float, amplitude_deg: float, double: bool = True, period_s: float = 2.0) -> Maneuver:
    steer = LaneChange(amplitude_deg, period_s, double)
    dur = 1.0 + period_s * (2 if double else 1) + (steer.hold_s if double else 0.0) + 3.0
    return Maneuver("double lane change" if double else "single lane change", steer, ConstantSpeed(speed_kph),
                    dur, {"speed_kph": speed_kph, "amplitude_deg": amplitude_deg, "period_s": period_s})


def slalom(speed_kph: float, amplitude_deg: float, freq_hz: float = 0.5, cycles: int = 4) -> Maneuver:
    return Maneuver("slalom", Slalom(amplitude_deg, freq_hz, cycles), ConstantSpeed(speed_kph),
                    2.0 + cycles / freq_hz + 2.0,
                    {"speed_kph": speed_kph, "amplitude_deg": amplitude_deg, "freq_hz": freq_hz})


def flick(speed_kph: float, swa_deg: float, counter_ratio: float = 1.5, hold_s: float = 0.8,
          duration_s: float = 6.0) -> Maneuver:
    return Maneuver("flick", Flick(swa_deg, counter_ratio, hold_s), ConstantSpeed(speed_kph), duration_s,
                    {"speed_kph": speed_kph, "swa_deg": swa_deg, "counter_ratio": counter_ratio})


def acceleration_in_turn(swa_deg: float, slope_mps2: float, v0_kph: float = 10.0, v1_kph: float = 150.0,
                         t_settle_s: float = 3.0) -> Maneuver:
    """Constant steering (applied at t = 0.5 s), vx ramped from v0 to v1 at ``slope_mps2`` after settling."""
    speed = SpeedRamp(v0_kph, v1_kph, slope_mps2, t_settle_s)
    return Maneuver("acceleration in turn", StepSteer(swa_deg, 0.5, 0.5), speed, speed.duration_s() + 1.0,
                    {"swa_deg": swa_deg, "slope_mps2": slope_mps2})


def accel_brake(v_low_kph: float, v_high_kph: float, accel_mps2: float, brake_mps2: float,
                swa_deg: float = 0.0, steer_freq_hz: float = 0.0) -> Maneuver:
    """Accelerate from v_low to v_high, hold 2 s, brake back to v_low; optional sine steering throughout."""
    t1 = 1.0 + (v_high_kph - v_low_kph) * KPH / accel_mps2
    t2 = t1 + 2.0
    t3 = t2 + (v_high_kph - v_low_kph) * KPH / brake_mps2
    speed = SpeedPoints((0.0, 1.0, t1, t2, t3, t3 + 2.0),
                        (v_low_kph, v_low_kph, v_high_kph, v_high_kph, v_low_kph, v_low_kph))
    steer = (SineSteer(swa_deg, steer_freq_hz, steer_freq_hz * (t3 - 1.0), 1.0)
             if swa_deg and steer_freq_hz else NoSteer())
    return Maneuver("acceleration and braking", steer, speed, t3 + 2.0,
                    {"v_low_kph": v_low_kph, "v_high_kph": v_high_kph, "accel_mps2": accel_mps2,
                     "brake_mps2": brake_mps2, "swa_deg": swa_deg})


def replay(t_s, swa_rad, vx_mps, name: str = "replay") -> Maneuver:
    """The replay of a logged test: its swa applied directly, its vx as the speed target."""
    t = np.asarray(t_s, dtype=float)
    t = t - t[0]
    return Maneuver(name, SteerSamples(tuple(t), tuple(np.asarray(swa_rad, float))),
                    SpeedSamples(tuple(t), tuple(np.asarray(vx_mps, float))), float(t[-1]) + 1e-9)


__all__ = [
    "KPH",
    "ConstantSpeed",
    "Flick",
    "LaneChange",
    "Maneuver",
    "NoSteer",
    "RampSteer",
    "SineSteer",
    "Slalom",
    "SpeedPoints",
    "SpeedRamp",
    "SpeedSamples",
    "SteerSamples",
    "StepSteer",
    "accel_brake",
    "acceleration_in_turn",
    "flick",
    "lane_change",
    "ramp_steer",
    "replay",
    "sine_steer",
    "slalom",
    "step_steer",
    "straight",
]
