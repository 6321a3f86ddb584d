"""What a simulation is given and gives back: roads, stop conditions, drivers, runs and their results, with the
step loop's output channels; importable without the simulator itself (numba, MuJoCo) or pandas, so that a
process that only prepares runs and writes their logs (``velheal regen``) never imports the simulator."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from velheal.models.logformat import TILT_LIMIT_RAD
from velheal.models.sensors import SensorNoise, apply_sensor_noise
from velheal.models.vehicle import G, Vehicle

from .maneuvers import Maneuver

if TYPE_CHECKING:
    import pandas as pd

# The step loop's 40 Hz output channels (``sim.kernel`` writes them in this order): the rows of a ``SimResult``.
CHANNELS = (
    "t", "swa", "omega_fl", "omega_fr", "omega_rl", "omega_rr", "ax", "ay", "yaw_rate", "vx", "vy",
    "beta", "delta", "x", "y", "psi", "roll", "pitch", "vx_target", "drive_torque", "brake_torque",
    "alpha_fl", "alpha_fr", "alpha_rl", "alpha_rr", "kappa_fl", "kappa_fr", "kappa_rl", "kappa_rr",
    "fz_fl", "fz_fr", "fz_rl", "fz_rr", "fx_fl", "fx_fr", "fx_rl", "fx_rr",
    "fy_fl", "fy_fr", "fy_rl", "fy_rr", "mu_fl", "mu_fr", "mu_rl", "mu_rr",
)

MAX_TILT_RAD = TILT_LIMIT_RAD  # |bank|, |grade|: the logged-test format's limit
SAMPLE_DT_S = 0.025  # 40 Hz output, as the logged-test format


@dataclass(frozen=True)
class Road:
    """Road friction per corner as a piecewise-constant schedule: rows (t_start_s, mu_fl, mu_fr, mu_rl, mu_rr);
    and the road's bank and grade relative to the car's heading: rows (t_s, bank_rad, grade_rad), linear between
    rows and held beyond them, empty for a level road.

    Bank phi > 0: the car's left side is up (an accelerometer at rest reads ay = g sin phi cos theta); grade
    theta > 0: uphill (ax = g sin theta at rest). ``sim.kernel._gravity_tilt`` applies them.
    """

    schedule: tuple[tuple[float, float, float, float, float], ...]
    tilt: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self) -> None:
        if not self.schedule:
            raise ValueError("road schedule is empty")
        for row in self.schedule:
            if len(row) != 5 or not all(0.0 < m <= 2.0 for m in row[1:]):
                raise ValueError(f"road schedule row {row}: needs (t, 4 friction values in (0, 2])")
        times = [row[0] for row in self.tilt if len(row) == 3]
        for row in self.tilt:
            if len(row) != 3 or not all(math.isfinite(x) for x in row) or max(map(abs, row[1:])) > MAX_TILT_RAD:
                raise ValueError(f"road tilt row {row}: needs (t, bank_rad, grade_rad), finite, |angles| <= "
                                 f"{MAX_TILT_RAD} rad")
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("road tilt rows: times must be strictly increasing")

    def tilted(self, bank_rad: float = 0.0, grade_rad: float = 0.0) -> Road:
        """This road with a constant bank and grade."""
        return Road(self.schedule, ((0.0, float(bank_rad), float(grade_rad)),))

    @property
    def is_level(self) -> bool:
        return all(row[1] == 0.0 and row[2] == 0.0 for row in self.tilt)

    def bank_grade(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Bank and grade (rad) at times ``t``: two arrays of shape (n,)."""
        t = np.asarray(t, dtype=float)
        if not self.tilt:
            return np.zeros(t.shape), np.zeros(t.shape)
        rows = np.array(self.tilt, dtype=float)
        return np.interp(t, rows[:, 0], rows[:, 1]), np.interp(t, rows[:, 0], rows[:, 2])

    @classmethod
    def uniform(cls, mu: float) -> Road:
        return cls(((0.0, mu, mu, mu, mu),))

    @classmethod
    def split(cls, mu_left: float, mu_right: float) -> Road:
        return cls(((0.0, mu_left, mu_right, mu_left, mu_right),))

    @classmethod
    def change(cls, t_s: float, mu_before: float, mu_after: float) -> Road:
        return cls(((0.0,) + (mu_before,) * 4, (t_s,) + (mu_after,) * 4))

    def mu(self, t) -> np.ndarray:
        """Friction per corner at times ``t``: shape (n, 4)."""
        t = np.asarray(t, dtype=float)
        starts = np.array([r[0] for r in self.schedule])
        vals = np.array([r[1:] for r in self.schedule])
        i = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
        return vals[i]

    @property
    def nominal_mu(self) -> float:
        return float(np.mean(self.schedule[0][1:]))


@dataclass(frozen=True)
class StopConditions:
    """Thresholds that end a run (thesis section 6.4.1); ``None`` disables one. Non-finite always stops."""

    vx_max_kph: float | None = 150.0
    vy_max_kph: float | None = 15.0
    yaw_rate_max_deg_s: float | None = 50.0
    wheel_lift: bool = True

    @classmethod
    def none(cls) -> StopConditions:
        return cls(None, None, None, False)


@dataclass(frozen=True)
class DriverSettings:
    """Speed PID (acceleration units: m/s^2 per m/s of error), steering actuator, traction control and ABS."""

    kp: float = 2.0
    ki: float = 1.0
    kd: float = 0.05
    traction_control: bool = True
    abs: bool = True
    slip_on: float = 0.7  # TC/ABS start to cut torque at this fraction of the peak slip 3 mu F_z / C_kappa
    slip_band: float = 0.5  # ... and have cut it to zero this fraction of the peak slip later
    steer_rate_limit_deg_s: float | None = None  # at the steering wheel


@dataclass(frozen=True)
class Run:
    """One simulation: a vehicle, a maneuver, a road, a driver and stop conditions."""

    vehicle: Vehicle
    maneuver: Maneuver
    road: Road = field(default_factory=lambda: Road.uniform(0.9))
    stops: StopConditions = field(default_factory=StopConditions.none)
    driver: DriverSettings = field(default_factory=DriverSettings)
    name: str = "run"
    sensor_noise: SensorNoise | None = None  # measured channels corrupted after the run (seeded); truth kept
    seed: int = 0


@dataclass
class SimResult:
    """One run's outcome. ``frame``: its 40 Hz log (the contract's columns and the rest, ``stop_reason`` last),
    made from :meth:`columns` on first use, so that a caller that writes the columns (the sweep) does not pay for
    a DataFrame."""

    run: Run
    rows: np.ndarray  # (n, len(CHANNELS)): the kernel's samples, before the road's tilt and sensor noise
    stop_reason: str  # "" (ran to the end), or a stop condition's name, or "non_finite"
    stop_time_s: float
    status: str  # "ok" | "stopped" | "failed"
    _frame: pd.DataFrame | None = field(default=None, repr=False, compare=False)

    @property
    def failed(self) -> bool:
        return self.status == "failed"

    @property
    def noisy(self) -> bool:
        """Whether sensor noise corrupts the measured channels."""
        return self.run.sensor_noise is not None and len(self.rows) > 0

    def columns(self) -> dict[str, np.ndarray]:
        """The log's columns but ``stop_reason``, shapes (n,): those of ``frame`` when it was made or set (a noisy
        run's, a caller's edit), else from the rows without making it: the kernel's channels and, on a tilted
        road, the accelerometer's specific force (``ax``, ``ay``) and the road's ``bank_rad`` and ``grade_rad``."""
        if self._frame is not None or self.noisy:
            f = self.frame
            return {c: f[c].to_numpy() for c in f.columns if c != "stop_reason"}
        return self._kernel_columns()

    def _kernel_columns(self) -> dict[str, np.ndarray]:
        cols = {c: self.rows[:, i] for i, c in enumerate(CHANNELS)}
        road = self.run.road
        if not road.is_level:  # the accelerometer reads specific force; the log carries the road's tilt
            gx, gy = road_specific_force(road, cols["t"])
            cols["ax"], cols["ay"] = cols["ax"] + gx, cols["ay"] + gy
            cols["bank_rad"], cols["grade_rad"] = road.bank_grade(cols["t"])
        return cols

    @property
    def frame(self) -> pd.DataFrame:
        if self._frame is None:
            import pandas as pd

            frame = pd.DataFrame(self._kernel_columns())
            if self.noisy:
                r = self.run
                frame = apply_sensor_noise(frame, r.sensor_noise, r.seed, wheel_radius_m=r.vehicle.wheel_radius_m)
            frame["stop_reason"] = self.stop_reason
            self._frame = frame
        return self._frame

    @frame.setter
    def frame(self, value: pd.DataFrame) -> None:
        self._frame = value



def road_specific_force(road: Road, t) -> tuple[np.ndarray, np.ndarray]:
    """What an accelerometer reads of gravity on the road's bank and grade, in the heading frame (m/s^2):
    (g sin theta, g sin phi cos theta), added to the kinematic ax = u' - v r, ay = v' + u r. Shapes (n,)."""
    bank, grade = road.bank_grade(t)
    return G * np.sin(grade), G * np.sin(bank) * np.cos(grade)



__all__ = ["CHANNELS", "MAX_TILT_RAD", "SAMPLE_DT_S", "DriverSettings", "Road", "Run", "SimResult", "StopConditions",
           "road_specific_force"]
