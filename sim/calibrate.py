"""Calibration: the simulator's parameters of one car, identified from its logged tests (issue 10).

Only what a production car measures enters: the logged ``swa`` and ``vx`` drive the replay (the regen path:
steering applied directly, speed tracked by the driver), and the residuals are the replay's ``yaw_rate``,
``ay``, ``ax`` and four wheel speeds against the log's, each divided by that channel's noise. ``vy`` and the
sideslip never enter: the logs are cut to ``USED_COLUMNS`` before anything else happens.

Steps (``calibrate``):

1. coarse start: a small grid of common cornering-stiffness scales (and frictions between the friction the
   log proves and the prior) replayed as one batch; the best point is kept only if it clearly beats the prior;
2. identifiability: the finite-difference Jacobian of the scaled residuals (the perturbed parameter sets are
   parallel vehicles of one batched model) gives the Fisher information; candidates are taken in the
   registry's order of priority and kept while every kept parameter's standard deviation stays below its
   ``resolution`` (forward selection), the reason recorded for each one left out;
3. ``scipy.optimize.least_squares`` (bounded, trust region) on the kept parameters, with the batched Jacobian;
4. at the fit the Fisher information is evaluated again with each channel's variance set from its residual
   and its correlation time (model error counts as noise), which gives the reported sigmas; a parameter whose
   sigma then exceeds ``AT_FIT_FACTOR`` times its resolution, and friction where the log's peak use of the
   friction circle is below ``NEAR_LIMIT`` of the fitted value, return to their priors and the rest is
   refitted (at most ``MAX_FITS`` fits). Friction never goes below what the logs prove (its lower bound).

A replay that diverges or ends early is a penalty, never a crash: each sample it did not reach costs ``PENALTY``
per channel, or twice the RMS scaled residual of the prior car's replay where that is larger (so that on a log
the prior follows badly, failing is never the cheaper answer); a parameter set whose replay failed is never
taken as the coarse start.
Candidates live in ``CANDIDATES``: one line per parameter (a ``[simulator]`` key or sidecar field, its bounds,
scale, finite-difference step and the channels it acts on), in the order of priority; a key the ``Vehicle``
does not know (yet) is skipped, and a parameter set the ``Vehicle`` refuses counts as a failed replay.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from velheal.models.logio import TILT_COLUMNS, LoggedTest
from velheal.models.vehicle import G, SIMULATOR_KEYS, Vehicle, VehicleError

from .maneuvers import replay
from .regen import logged_road
from .simulator import DriverSettings, Run, StopConditions, simulate

RESIDUAL_CHANNELS = ("yaw_rate", "ay", "ax", "omega_fl", "omega_fr", "omega_rl", "omega_rr")
INPUT_COLUMNS = ("t", "swa", "vx")
USED_COLUMNS = INPUT_COLUMNS + RESIDUAL_CHANNELS
# Noise floors per channel (SI units): sensor bias and white noise of models.sensors' defaults, rounded up
# (gyro 0.3 deg/s bias; accelerometer 0.1 m/s^2 bias + vibration; wheel-speed encoder at 40 Hz).
NOISE_FLOOR = {"yaw_rate": 0.006, "ay": 0.12, "ax": 0.12, "omega_fl": 0.15, "omega_fr": 0.15,
               "omega_rl": 0.15, "omega_rr": 0.15}
# The four wheel speeds measure one motion (speed and yaw of the body) and share their errors (rolling radius,
# slip): together they weigh as one channel, each wheel's scaled residual is halved.
CHANNEL_WEIGHT = {"yaw_rate": 1.0, "ay": 1.0, "ax": 1.0, "omega_fl": 0.5, "omega_fr": 0.5, "omega_rl": 0.5,
                  "omega_rr": 0.5}
PENALTY = 30.0  # scaled residual of a sample the replay did not reach (diverged or stopped early)
NEAR_LIMIT = 0.85  # friction counts as identified only where the log uses this share of it (friction_peak_use)
FRICTION_SMOOTH_S = 0.25  # moving average of the acceleration vector before its peak is taken
DEFAULT_MU = 1.0  # road friction assumed when neither the log nor the car states one (dry asphalt)
FRICTION = "mu"


@dataclass(frozen=True)
class Candidate:
    """One calibratable parameter.

    ``scale`` "log": theta = ln(value / prior), bounds are factors of the prior; "linear": theta = value - prior,
    bounds absolute. ``resolution`` (theta units) is the one-sigma uncertainty below which the parameter counts
    as identified; it is also the finite-difference step and the optimiser's ``x_scale``.
    """

    key: str
    lower: float
    upper: float
    scale: str
    resolution: float
    channels: tuple[str, ...]

    def value(self, prior: float, theta: float) -> float:
        return prior * math.exp(theta) if self.scale == "log" else prior + theta

    def theta(self, prior: float, value: float) -> float:
        return math.log(value / prior) if self.scale == "log" else value - prior

    def theta_bounds(self, prior: float) -> tuple[float, float]:
        if self.scale == "log":
            return math.log(self.lower), math.log(self.upper)
        return self.lower - prior, self.upper - prior


LATERAL = ("yaw_rate", "ay")
WHEELS = ("omega_fl", "omega_fr", "omega_rl", "omega_rr")
CANDIDATES: tuple[Candidate, ...] = (
    Candidate("c_alpha_front_n_per_rad", 0.4, 2.5, "log", 0.03, LATERAL),
    Candidate("c_alpha_rear_n_per_rad", 0.4, 2.5, "log", 0.03, LATERAL),
    Candidate(FRICTION, 0.1, 1.5, "linear", 0.03, (*LATERAL, "ax", *WHEELS)),
    Candidate("yaw_inertia_kgm2", 0.6, 1.6, "log", 0.06, LATERAL),
    Candidate("steer_lag_s", 0.25, 20.0, "log", 0.15, LATERAL),
    Candidate("cg_height_m", 0.6, 1.5, "log", 0.05, (*LATERAL, "ax", *WHEELS)),
    Candidate("roll_stiffness_front_share", 0.3, 0.8, "linear", 0.05, LATERAL),
    Candidate("roll_centre_height_front_m", -0.1, 0.3, "linear", 0.03, LATERAL),
    Candidate("roll_centre_height_rear_m", -0.1, 0.3, "linear", 0.03, LATERAL),
    Candidate("roll_steer_front", -0.15, 0.15, "linear", 0.01, LATERAL),
    Candidate("roll_steer_rear", -0.15, 0.15, "linear", 0.01, LATERAL),
    Candidate("fiala_shape", 0.5, 1.6, "log", 0.05, LATERAL),
    Candidate("combined_slip_coupling", 0.0, 1.5, "linear", 0.05, (*LATERAL, "ax", *WHEELS)),
    Candidate("friction_load_sensitivity", 0.0, 0.4, "linear", 0.03, LATERAL),
    Candidate("c_alpha_peak_load_ratio", 0.5, 2.98, "log", 0.05, LATERAL),
    Candidate("steering_ratio", 0.8, 1.25, "log", 0.01, LATERAL),
    Candidate("max_drive_accel_g", 0.3, 2.5, "log", 0.05, ("ax", *WHEELS)),
    Candidate("power_to_mass_w_per_kg", 0.3, 3.0, "log", 0.05, ("ax", *WHEELS)),
    Candidate("max_brake_decel_g", 0.3, 2.0, "log", 0.05, ("ax", *WHEELS)),
)
# At the fit, where model error counts as noise, a parameter must still be known to within this many times its
# resolution to stay fitted (the sensor-noise test at the start uses the resolution itself).
AT_FIT_FACTOR = 3.0
MAX_FITS = 3
AT_BOUND = ("keep", "prior")  # calibrate(at_bound=...): a parameter the fit ends at its bound keeps it, or its prior
COARSE_STIFFNESS_SCALES = (0.7, 0.85, 1.0, 1.2, 1.45)
COARSE_GAIN = 0.98  # the coarse start replaces the prior only if it lowers the cost by more than 2 %
# A log at its limit proves less friction than the road has (its smoothed peak is reached by a few samples):
# the coarse start also tries frictions up to this multiple of the proven bound, and a lower CG (a car that
# holds more grip than its prior's CG height allows tips up in the replay).
COARSE_FRICTION_OVER_PROOF = 1.3
COARSE_CG_SCALES = (1.0, 0.8)
# Tire forms the coarse start tries beside the prior's: (fiala_shape, c_alpha_peak_load_ratio). A Magic-Formula
# tire whose stiffness and friction are both linear in load (CommonRoad's multi-body tire, K_y = PKY1 F_z)
# sits in another basin of the least squares than Fiala's curve on Pacejka's saturating load curve: the fit
# started from the prior's form compensates with stiffnesses 1.4-1.9x the tire's (issue 10).
COARSE_TIRE_FORMS = ((1.5, 5.9),)
# Held at the prior car's value unless the caller frees them: the yaw inertia of a sidecar is a measured number
# (CONTRACT.md 1), and r and ay alone trade it against the cornering stiffnesses along a valley whose floor does
# not fix the front/rear balance that sets vy (measured on a BMW step steer: inertia free 1.6 x its value, vy
# correlation -0.35; held, 0.97).
# Roll steer is held too: in a steady turn it scales an axle's force per g exactly as a change of its cornering
# stiffness does, so only transients separate them; freed on logs without them it trades against the
# stiffnesses and friction (a mu 0.2 harsh steer lost its identified friction).
HELD_BY_DEFAULT = ("yaw_inertia_kgm2", "roll_steer_front", "roll_steer_rear", "combined_slip_coupling")
HELD_WHY = {"yaw_inertia_kgm2": "measured", "roll_steer_front": "only transients separate it from the stiffness",
            "roll_steer_rear": "only transients separate it from the stiffness",
            "combined_slip_coupling": "only braking or driving in a turn shows it; not identifiable beside the "
                                      "stiffnesses and CG height on the shipped logs"}


class CalibrationError(ValueError):
    """The logs cannot be calibrated together (e.g. not one car); ``field`` names what is wrong."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


@dataclass
class ParameterResult:
    key: str
    prior: float
    value: float
    identifiable: bool
    sigma: float | None = None
    lower_bound: float | None = None  # what the logs prove: friction of the road, the car's drive and brake limits
    reason: str = ""  # why not identifiable


@dataclass(frozen=True)
class FitTried:
    """One of the fits ``calibrate(restricted=...)`` tried: the candidate it held besides ``hold`` ("" for none),
    its scaled cost, its replays' score (NaN without ``score``) and what it fitted."""

    held: str
    cost: float
    score: float
    fitted: tuple[str, ...]


@dataclass
class Calibration:
    """The outcome: the calibrated vehicle, per-parameter results, residual RMS per channel before/after."""

    vehicle: Vehicle
    mu: float
    parameters: list[ParameterResult]
    residuals_before: dict[str, float]
    residuals_after: dict[str, float]
    logs: list[str]
    channels: tuple[str, ...]
    n_replays: int = 0
    failed_replays: int = 0
    wall_s: float = 0.0
    notes: list[str] = field(default_factory=list)
    cost: float = math.nan  # scaled least-squares cost of the result's replays
    fits: list[FitTried] = field(default_factory=list)  # the fits tried (``restricted``), the one kept first

    @property
    def fitted(self) -> list[str]:
        return [p.key for p in self.parameters if p.identifiable]

    def table(self) -> str:
        """The parameter and residual tables as text (the terminal report)."""
        lines = [f"{'parameter':28s} {'prior':>12s} {'value':>12s} {'sigma':>10s}  identifiable"]
        for p in self.parameters:
            sig = f"{p.sigma:10.4g}" if p.sigma is not None else " " * 10
            extra = f"  lower bound {p.lower_bound:.3f}" if p.lower_bound is not None else ""
            why = f" ({p.reason})" if p.reason and not p.identifiable else ""
            lines.append(f"{p.key:28s} {p.prior:12.5g} {p.value:12.5g} {sig}  "
                         f"{'yes' if p.identifiable else 'no'}{why}{extra}")
        lines.append("")
        lines.append(f"{'residual RMS':28s} {'before':>12s} {'after':>12s}")
        for c in self.channels:
            lines.append(f"{c:28s} {self.residuals_before[c]:12.5g} {self.residuals_after[c]:12.5g}")
        return "\n".join(lines)


def used_frame(test: LoggedTest) -> pd.DataFrame:
    """The columns calibration may see (``USED_COLUMNS``, and the optional ``bank_rad``, ``grade_rad`` of the
    road), as float arrays; everything else is dropped."""
    missing = [c for c in USED_COLUMNS if c not in test.frame.columns]
    if missing:
        raise CalibrationError(f"{test.name}: column '{missing[0]}' is needed for calibration", missing[0])
    road = [c for c in TILT_COLUMNS if c in test.frame.columns]  # the road's bank and grade drive the replay too
    return test.frame.loc[:, list(USED_COLUMNS) + road].astype(float).reset_index(drop=True)


def channel_noise(frame: pd.DataFrame) -> dict[str, float]:
    """Noise standard deviation per residual channel: the white noise seen in the log, with the channel's floor."""
    return {c: math.hypot(_white_noise(frame[c].to_numpy(float)), NOISE_FLOOR[c]) for c in RESIDUAL_CHANNELS}


def _white_noise(x: np.ndarray) -> float:
    """Standard deviation of the white noise on ``x``: for white noise of std s the second difference has std
    s sqrt(6); the median absolute deviation makes it blind to the manoeuvre's own (smooth) changes."""
    d2 = np.diff(np.asarray(x, float), 2)
    return 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6.0) if len(d2) else 0.0


def _smoothed_accel_peak(frame: pd.DataFrame) -> tuple[float, float]:
    """Peak of the 0.25 s moving average of |(ax, ay)| (m/s^2), and what white noise can add to it."""
    ax, ay = frame["ax"].to_numpy(float), frame["ay"].to_numpy(float)
    a = np.hypot(ax, ay)
    w = max(1, int(round(FRICTION_SMOOTH_S / float(np.median(np.diff(frame["t"].to_numpy(float)))))))
    smooth = np.convolve(a, np.ones(w) / w, mode="valid") if len(a) >= w else a
    return float(np.max(smooth)), 3.0 * max(_white_noise(ax), _white_noise(ay)) / math.sqrt(w)


def friction_peak_use(frame: pd.DataFrame) -> float:
    """Peak use of the friction circle, |(ax, ay)| / g smoothed over 0.25 s: how near the log came to the limit
    (the best estimate, not a bound: it decides whether friction can be identified)."""
    return _smoothed_accel_peak(frame)[0] / G


LONGITUDINAL_HEADROOM = 1.1  # a speed controller tracks a log only with some force in reserve
AIR_DENSITY_KG_PER_M3 = 1.2


def longitudinal_lower_bounds(frame: pd.DataFrame, vehicle: Vehicle) -> dict[str, float]:
    """Drive and brake limits the log proves the car has, with ``LONGITUDINAL_HEADROOM`` for the controller.

    The longitudinal force the replay must produce is m (a_x + g f_rr + rho C_d A v_x^2 / (2 m)), with a_x
    smoothed like the friction bound: its peak over m g is the drive limit (``max_drive_accel_g``), its peak
    times v_x over m the power (``power_to_mass_w_per_kg``), the peak of the braking force less the
    resistances over m g the brake limit (``max_brake_decel_g``). A car whose limits lie below these cannot
    follow the log's speed, and every residual of its replay would speak of that, not of its tires.
    """
    t = frame["t"].to_numpy(float)
    w = max(1, int(round(FRICTION_SMOOTH_S / float(np.median(np.diff(t)))))) if len(t) > 1 else 1
    ax = frame["ax"].to_numpy(float)
    ax = np.convolve(ax, np.ones(w) / w, mode="same") if len(ax) >= w else ax
    vx = np.abs(frame["vx"].to_numpy(float))
    resist = G * vehicle.rolling_resistance + 0.5 * AIR_DENSITY_KG_PER_M3 * vehicle.drag_area_m2 * vx ** 2 \
        / vehicle.mass_kg
    need = ax + resist  # specific force the tires must give forward (negative: braking beyond resistance)
    h = LONGITUDINAL_HEADROOM
    return {"max_drive_accel_g": h * max(0.0, float(np.max(need))) / G,
            "power_to_mass_w_per_kg": h * max(0.0, float(np.max(need * vx))),
            "max_brake_decel_g": h * max(0.0, float(np.max(-need))) / G}


def friction_lower_bound(frame: pd.DataFrame) -> float:
    """Friction the log proves the road has: the peak of the smoothed |(ax, ay)| / g, less what noise can add.

    The tires' horizontal forces sum to m |a|, at most mu m g (no downforce). A 0.25 s moving average takes most
    of the white noise out; from its peak are subtracted three standard deviations of the noise left after
    averaging and the accelerometer's bias floor, so that noise alone never proves grip.
    """
    peak, noise = _smoothed_accel_peak(frame)
    return max(0.0, (peak - NOISE_FLOOR["ay"] - noise) / G)


def replay_runs(vehicle: Vehicle, mu: float, frames: Sequence[pd.DataFrame], names: Sequence[str],
                driver: DriverSettings) -> list[Run]:
    """The replays of logged tests (``used_frame``s) on ``vehicle`` at road friction ``mu``: each log's swa applied,
    its vx tracked, its bank and grade, no stop condition; one ``Run`` per log, in order."""
    return [Run(vehicle, replay(f["t"].to_numpy(), f["swa"].to_numpy(), f["vx"].to_numpy(),
                                name=f"calibration replay of {name}"),
                logged_road(f, float(mu)), StopConditions.none(), driver, name=name)
            for f, name in zip(frames, names)]


@dataclass
class _Problem:
    """The logs, their replays' inputs and the bookkeeping of one calibration."""

    base: Vehicle
    logs: list[pd.DataFrame]
    names: list[str]
    mu_prior: float
    candidates: list[Candidate]
    priors: np.ndarray
    sigma: list[dict[str, float]]
    driver: DriverSettings
    progress: Callable[[str], None] | None
    threads: int = 1
    n_replays: int = 0
    failed: int = 0
    penalty: float = PENALTY
    failed_keys: set = field(default_factory=set)
    cache: dict = field(default_factory=dict)

    def params(self, theta: np.ndarray) -> tuple[Vehicle, float]:
        values = {c.key: c.value(p, t) for c, p, t in zip(self.candidates, self.priors, theta)}
        mu = values.pop(FRICTION, self.mu_prior)
        changes = {k: v for k, v in values.items() if v != getattr(self.base, k)}
        return (self.base.replace(**changes) if changes else self.base), mu

    @staticmethod
    def _key(theta: np.ndarray) -> tuple:
        return tuple(np.round(np.asarray(theta, float), 12))

    def failed_at(self, theta: np.ndarray) -> bool:
        """Whether a replay of this (already replayed) parameter set failed or the car was refused."""
        return self._key(theta) in self.failed_keys

    def replays(self, thetas: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Scaled residual vectors, one per parameter set; all sets and logs run as one batch."""
        keys = [self._key(t) for t in thetas]
        todo = [k for k in dict.fromkeys(keys) if k not in self.cache]
        if todo:
            runs, refused = [], set()
            for k in todo:
                try:
                    vehicle, mu = self.params(np.array(k))
                except VehicleError:  # e.g. a roll centre above the CG: no car, a penalty like a divergence
                    refused.add(k)
                    continue
                runs.extend(replay_runs(vehicle, mu, self.logs, self.names, self.driver))
            results = simulate(runs, threads=self.threads) if runs else []
            self.n_replays += len(runs)
            it = iter(results)
            for k in todo:
                if k in refused:
                    self.failed += len(self.logs)
                    self.failed_keys.add(k)
                    self.cache[k] = np.concatenate([self._residual(i, pd.DataFrame(), True)
                                                    for i in range(len(self.logs))])
                    continue
                parts = []
                for i, f in enumerate(self.logs):
                    res = next(it)
                    if res.failed:
                        self.failed += 1
                        self.failed_keys.add(k)
                    parts.append(self._residual(i, res.frame, res.failed))
                self.cache[k] = np.concatenate(parts)
        return [self.cache[k] for k in keys]

    def _residual(self, i: int, sim: pd.DataFrame, failed: bool) -> np.ndarray:
        log = self.logs[i]
        n_log = len(log)
        n = min(len(sim), n_log)  # a failed replay's frame holds the samples it reached
        out = np.full((len(RESIDUAL_CHANNELS), n_log), self.penalty)
        for j, c in enumerate(RESIDUAL_CHANNELS):
            if n:
                d = (sim[c].to_numpy(float)[:n] - log[c].to_numpy(float)[:n]) * (CHANNEL_WEIGHT[c]
                                                                                   / self.sigma[i][c])
                out[j, :n] = np.where(np.isfinite(d), d, self.penalty)
        return out.ravel()

    def channel_rms(self, theta: np.ndarray) -> dict[str, float]:
        """RMS of replay minus log per channel (SI units), over all logs."""
        r = self.replays([theta])[0]
        sums = dict.fromkeys(RESIDUAL_CHANNELS, 0.0)
        count = 0
        start = 0
        for i, f in enumerate(self.logs):
            block = r[start:start + len(RESIDUAL_CHANNELS) * len(f)].reshape(len(RESIDUAL_CHANNELS), len(f))
            start += block.size
            for j, c in enumerate(RESIDUAL_CHANNELS):
                sums[c] += float(np.sum((block[j] * self.sigma[i][c] / CHANNEL_WEIGHT[c]) ** 2))
            count += len(f)
        return {c: math.sqrt(sums[c] / count) for c in RESIDUAL_CHANNELS}

    def channel_blocks(self) -> list[np.ndarray]:
        """Row indices of each channel in a residual vector (all logs)."""
        idx = {c: [] for c in RESIDUAL_CHANNELS}
        start = 0
        for f in self.logs:
            for c in RESIDUAL_CHANNELS:
                idx[c].append(np.arange(start, start + len(f)))
                start += len(f)
        return [np.concatenate(idx[c]) for c in RESIDUAL_CHANNELS]

    def jacobian(self, theta: np.ndarray, which: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """Residual at ``theta`` and its forward-difference Jacobian in the candidates ``which`` (one batch)."""
        steps = []
        lo_hi = [self.candidates[j].theta_bounds(self.priors[j]) for j in range(len(self.candidates))]
        sets = [theta]
        for j in which:
            h = self.candidates[j].resolution
            if theta[j] + h > lo_hi[j][1]:
                h = -h  # at the upper bound: step back
            t = theta.copy()
            t[j] += h
            sets.append(t)
            steps.append(h)
        out = self.replays(sets)
        r0 = out[0]
        jac = np.empty((len(r0), len(which)))
        for col, (h, r) in enumerate(zip(steps, out[1:])):
            jac[:, col] = (r - r0) / h
        return r0, jac

    def say(self, text: str) -> None:
        if self.progress is not None:
            self.progress(text)


def _correlation_time(x: np.ndarray, max_lag: int = 40) -> float:
    """Integrated autocorrelation time of ``x`` in samples (1 for white noise): 1 + 2 sum of rho_k up to the
    first lag where rho falls below 0.05 (at most ``max_lag``)."""
    x = x - np.mean(x)
    var = float(np.dot(x, x))
    if var <= 0.0 or len(x) < 4:
        return 1.0
    tau = 1.0
    for k in range(1, min(max_lag, len(x) - 1) + 1):
        rho = float(np.dot(x[:-k], x[k:])) / var
        if rho < 0.05:
            break
        tau += 2.0 * rho
    return tau


def residual_weights(r: np.ndarray, blocks: Sequence[np.ndarray]) -> np.ndarray:
    """Weights of the scaled residuals in the Fisher information at a solution: per channel 1 / (s2 tau).

    s2 (at least 1) is the channel's mean squared scaled residual, so model error counts as noise; tau is its
    correlation time, so that a bias or a slow model error is not taken for many independent samples.
    """
    w = np.empty(len(r))
    for rows in blocks:
        w[rows] = 1.0 / (max(1.0, float(np.mean(r[rows] ** 2))) * _correlation_time(r[rows]))
    return w


def _selection(jac: np.ndarray, which: list[int], resolution: np.ndarray, weights: np.ndarray | None,
               names: Sequence[str]) -> tuple[list[int], dict[int, float], dict[int, str]]:
    """Forward selection on the Fisher information J^T W J, in the order of ``which`` (the registry's order is
    the priority): a parameter is kept if, with it, every kept parameter's sigma stays below its resolution.

    ``jac`` columns follow ``which``. Returns kept indices, their sigmas, and the reason for each one left out.
    """
    w = np.ones(jac.shape[0]) if weights is None else weights
    fim_all = jac.T @ (jac * w[:, None])
    keep: list[int] = []
    reasons: dict[int, str] = {}
    sig: dict[int, float] = {}
    for k in which:
        col = which.index(k)
        alone = 1.0 / math.sqrt(fim_all[col, col]) if fim_all[col, col] > 0 else math.inf
        if alone > resolution[k]:
            reasons[k] = "the logs do not excite it"
            continue
        trial = keep + [k]
        cols = [which.index(j) for j in trial]
        fim = fim_all[np.ix_(cols, cols)]
        d = 1.0 / np.sqrt(np.diag(fim))
        cov = np.linalg.pinv(fim * d[:, None] * d[None, :], rcond=1e-12) * d[:, None] * d[None, :]
        s = np.sqrt(np.maximum(np.diag(cov), 0.0))
        if np.all(s <= resolution[trial]):
            keep, sig = trial, {j: float(s[i]) for i, j in enumerate(trial)}
            continue
        corr = cov[-1, :-1] / (s[-1] * s[:-1] + 1e-300)
        partner = names[keep[int(np.argmax(np.abs(corr)))]]
        reasons[k] = f"not separable from {partner} on these logs"
    return keep, sig, reasons


# A score of a calibrated car's replays: (log's used_frame, replay frame) per log -> lower is better. vy-blind by
# construction: the log frames are cut to USED_COLUMNS.
ReplayScore = Callable[[Sequence[tuple[pd.DataFrame, pd.DataFrame]]], float]
# The front/rear stiffness balance that sets vy lies along a valley of r and ay (issue 10): the fits that hold
# one of them at the prior car's value end in other basins, and r and ay alone do not choose among them.
RESTRICTED_FITS = ("c_alpha_front_n_per_rad", "c_alpha_rear_n_per_rad")


def calibrate(tests: Sequence[LoggedTest], vehicle: Vehicle, *, mu: float | None = None,
              candidates: Sequence[Candidate] = CANDIDATES, hold: Sequence[str] = HELD_BY_DEFAULT,
              driver: DriverSettings | None = None, max_nfev: int = 20,
              progress: Callable[[str], None] | None = None, threads: int = 1,
              at_bound: str = "keep", restricted: Sequence[str] = (),
              score: ReplayScore | None = None) -> Calibration:
    """Identify ``vehicle``'s simulator parameters from ``tests``; see :func:`calibrate_one` for one fit.

    ``restricted``: candidate keys (e.g. ``RESTRICTED_FITS``); besides the fit of every free candidate, one fit
    per key with that key also held at the prior car's value. The fit kept has the lowest ``score`` of its
    replays (each log's ``used_frame`` and the calibrated car's replay of it; a replay that fails scores
    infinity), or without ``score`` the lowest scaled cost; ties keep the earliest (every candidate free).
    The result's ``fits`` lists every fit tried, ``n_replays`` and ``wall_s`` count them all.
    """
    free = {c.key for c in candidates} - set(hold)
    unknown = sorted(set(restricted) - {c.key for c in CANDIDATES})
    if unknown:
        raise CalibrationError(f"cannot restrict {', '.join(unknown)}: not a calibration candidate "
                               f"({', '.join(c.key for c in CANDIDATES)})", "restricted")
    variants = ["", *(k for k in dict.fromkeys(restricted) if k in free)]
    one = dict(mu=mu, candidates=candidates, driver=driver, max_nfev=max_nfev, progress=progress, threads=threads,
               at_bound=at_bound)
    if len(variants) == 1 and score is None:
        return calibrate_one(tests, vehicle, hold=hold, **one)
    t0 = time.perf_counter()
    frames = [used_frame(t) for t in tests] if score is not None else []
    tried: list[tuple[Calibration, float]] = []
    for i, extra in enumerate(variants):
        if progress is not None and len(variants) > 1:
            progress(f"fit {i + 1} of {len(variants)}: " + (f"{extra} held" if extra else "every candidate free"))
        cal = calibrate_one(tests, vehicle, hold=(*hold, *([extra] if extra else [])), **one)
        s = math.nan
        if score is not None:
            runs = replay_runs(cal.vehicle, cal.mu, frames, cal.logs, driver or DriverSettings())
            replays = simulate(runs, threads=threads)
            s = (math.inf if any(r.failed or len(r.frame) < len(f) for r, f in zip(replays, frames))
                 else float(score([(f, r.frame) for f, r in zip(frames, replays)])))
            if not math.isfinite(s):
                s = math.inf
        tried.append((cal, s))
    by = (lambda k: tried[k][1]) if score is not None else (lambda k: tried[k][0].cost)
    best = min(range(len(tried)), key=by)
    cal = tried[best][0]
    fits = [FitTried(variants[k], tried[k][0].cost, tried[k][1], tuple(tried[k][0].fitted))
            for k in [best, *(k for k in range(len(tried)) if k != best)]]
    criterion = "score of its replays" if score is not None else "scaled cost"
    if len(variants) > 1:
        listed = "; ".join(f"{f.held + ' held' if f.held else 'every candidate free'}: cost {f.cost:.4g}"
                           + (f", score {f.score:.4g}" if score is not None else "") for f in fits)
        cal.notes.append(f"{len(variants)} fits tried, the lowest {criterion} kept ({listed})")
        if variants[best]:
            for p in cal.parameters:
                if p.key == variants[best]:
                    p.reason = (f"held at the prior car's value: the fit that held it had the lowest {criterion} "
                                f"of {len(variants)}")
        if progress is not None:
            progress(f"  {cal.notes[-1]}")
    return dataclasses.replace(cal, fits=fits, n_replays=sum(c.n_replays + len(tests) * (score is not None)
                                                             for c, _ in tried),
                               failed_replays=sum(c.failed_replays for c, _ in tried),
                               wall_s=time.perf_counter() - t0)


def calibrate_one(tests: Sequence[LoggedTest], vehicle: Vehicle, *, mu: float | None = None,
                  candidates: Sequence[Candidate] = CANDIDATES, hold: Sequence[str] = HELD_BY_DEFAULT,
                  driver: DriverSettings | None = None, max_nfev: int = 20,
                  progress: Callable[[str], None] | None = None, threads: int = 1,
                  at_bound: str = "keep") -> Calibration:
    """Identify ``vehicle``'s simulator parameters from ``tests`` (logged tests of that car).

    ``mu``: the road friction prior when the logs do not state one (``[test] mu``); all logs must share one
    friction prior, since one road friction is fitted. ``hold``: candidate keys kept at the prior car's value
    (reported as held, not fitted). ``threads``: the replays of a batch advance in this many threads (the same
    numbers, sooner on as many cores). ``at_bound``: what becomes of a fitted parameter that ends at one of its
    calibration bounds (friction and the proven drive and brake limits aside, whose lower bounds the logs set):
    ``"keep"`` the bound as its value (with a note), ``"prior"`` it returns to its prior as not identifiable (the
    least squares pressed it against a limit no car of its kind passes: the model's form, not this parameter, is
    what the logs disagree with) and the rest is refitted. Returns a ``Calibration``; never raises on a diverging
    replay (it is a penalty).
    """
    if at_bound not in AT_BOUND:
        raise CalibrationError(f"at_bound must be one of {', '.join(AT_BOUND)}, got {at_bound!r}", "at_bound")
    t_start = time.perf_counter()
    if not tests:
        raise CalibrationError("calibration needs at least one log", "logs")
    frames = [used_frame(t) for t in tests]
    names = [t.path.name if t.path is not None else t.name for t in tests]
    priors_mu = [t.mu if t.mu is not None else (mu if mu is not None else (vehicle.mu or DEFAULT_MU))
                 for t in tests]
    if len({round(m, 9) for m in priors_mu}) > 1:
        raise CalibrationError("the logs state different road frictions "
                               f"({', '.join(f'{n}: {m:g}' for n, m in zip(names, priors_mu))}); calibrate logs "
                               "of one road together", "mu")
    mu_prior = float(priors_mu[0])
    known = {f.name for f in dataclasses.fields(Vehicle)} | {FRICTION}
    unknown = sorted(set(hold) - {c.key for c in CANDIDATES})
    if unknown:
        raise CalibrationError(f"cannot hold {', '.join(unknown)}: not a calibration candidate "
                               f"({', '.join(c.key for c in CANDIDATES)})", "hold")
    held = [c for c in candidates if c.key in known and c.key in hold]
    cands = [c for c in candidates if c.key in known and c.key not in hold]
    priors = np.array([mu_prior if c.key == FRICTION else float(getattr(vehicle, c.key)) for c in cands])
    for c, p in zip(cands, priors):
        if c.scale == "linear" and not c.lower <= p <= c.upper:
            raise CalibrationError(f"prior {c.key} = {p} lies outside its calibration bounds "
                                   f"[{c.lower}, {c.upper}]", c.key)
    prob = _Problem(vehicle, frames, names, mu_prior, cands, priors, [channel_noise(f) for f in frames],
                    driver or DriverSettings(), progress, threads)
    n = len(cands)
    lower_bound = max(friction_lower_bound(f) for f in frames)
    peak_use = max(friction_peak_use(f) for f in frames)
    i_mu = next((j for j, c in enumerate(cands) if c.key == FRICTION), None)
    res_tol = np.array([c.resolution for c in cands])
    lo = np.array([c.theta_bounds(p)[0] for c, p in zip(cands, priors)])
    hi = np.array([c.theta_bounds(p)[1] for c, p in zip(cands, priors)])
    notes: list[str] = []
    if i_mu is not None:  # the road has at least the friction the logs used
        lo[i_mu] = max(lo[i_mu], min(lower_bound - mu_prior, hi[i_mu] - 1e-6))
    keys = [c.key for c in cands]
    # the car has at least the drive and brake limits the logs used (its replay must follow their speed)
    proven = {k: max(b[k] for b in (longitudinal_lower_bounds(f, vehicle) for f in frames))
              for k in ("max_drive_accel_g", "power_to_mass_w_per_kg", "max_brake_decel_g")}
    raised: dict[int, float] = {}
    for j, c in enumerate(cands):
        if c.key in proven and proven[c.key] > priors[j]:
            limit = SIMULATOR_KEYS[c.key].hi
            raised[j] = min(proven[c.key], limit)
            lo[j] = c.theta(priors[j], raised[j])
            hi[j] = max(min(max(hi[j], lo[j] + c.resolution), c.theta(priors[j], limit)), lo[j] + 1e-6)

    theta_prior = np.zeros(n)
    cost = lambda th: float(np.sum(prob.replays([th])[0] ** 2))
    prob.say(f"calibrate: {len(frames)} log(s), {sum(len(f) for f in frames)} samples, {n} candidates, "
             f"friction prior {mu_prior:g}, the logs prove friction >= {lower_bound:.3f}")
    rms_before = prob.channel_rms(theta_prior)
    # where an unfitted parameter rests: its prior, except a friction prior below what the logs prove
    theta_base = theta_prior.copy()
    if i_mu is not None and lower_bound > mu_prior:
        theta_base[i_mu] = lo[i_mu]
        notes.append(f"the friction prior {mu_prior:g} is below what the logs prove ({lower_bound:.3f}): raised to it")
    for j, value in raised.items():
        theta_base[j] = lo[j]
        notes.append(f"{keys[j]}: the prior {priors[j]:.4g} is below what the logs' speed needs ({value:.4g}, with "
                     f"{LONGITUDINAL_HEADROOM - 1:.0%} headroom): raised to it")
    rms_base = float(np.sqrt(np.mean(prob.replays([theta_base])[0] ** 2)))
    if 2.0 * rms_base > prob.penalty:  # the prior follows the logs badly: failing must still cost more
        prob.penalty = 2.0 * rms_base
        prob.cache.clear()
        notes.append(f"the prior's replay is far from the logs (RMS scaled residual {rms_base:.3g}): a sample a "
                     f"replay does not reach costs {prob.penalty:.3g}")
    cost_prior = cost(theta_base)

    # 1. coarse start: common stiffness scale x friction (from the proven lower bound to above the prior) x CG
    index = {c.key: j for j, c in enumerate(cands)}
    i_cf, i_cr, i_h = (index.get(k) for k in ("c_alpha_front_n_per_rad", "c_alpha_rear_n_per_rad", "cg_height_m"))
    grid = []
    mus = [0.0]
    if i_mu is not None and lower_bound >= 0.1:  # the logs used some friction: try frictions down to it
        low = max(lower_bound, lo[i_mu] + mu_prior)
        mus = sorted({0.0, *(m - mu_prior for m in np.linspace(low, 1.1 * max(mu_prior, lower_bound), 4)[:3])})
        top = min(COARSE_FRICTION_OVER_PROOF * lower_bound, hi[i_mu] + mu_prior)
        if top > 1.1 * max(mu_prior, lower_bound):
            mus = sorted({*mus, *(m - mu_prior for m in np.linspace(1.1 * max(mu_prior, lower_bound), top, 2))})
    cg_scales = COARSE_CG_SCALES if i_h is not None else (1.0,)
    i_n, i_pk = index.get("fiala_shape"), index.get("c_alpha_peak_load_ratio")
    forms: list[tuple[float, float] | None] = [None]
    if i_n is not None and i_pk is not None:
        for shape, peak in COARSE_TIRE_FORMS:
            form = (math.log(shape / priors[i_n]), math.log(peak / priors[i_pk]))
            if lo[i_n] <= form[0] <= hi[i_n] and lo[i_pk] <= form[1] <= hi[i_pk]:
                forms.append(form)
    for s, dm, h, form in itertools.product(COARSE_STIFFNESS_SCALES, mus, cg_scales, forms):
        th = theta_base.copy()
        if form is not None:
            th[i_n], th[i_pk] = form
        for j in (i_cf, i_cr):
            if j is not None:
                th[j] = math.log(s)
        if i_mu is not None:
            th[i_mu] = float(np.clip(dm, lo[i_mu], hi[i_mu]))
        if i_h is not None:
            th[i_h] = float(np.clip(math.log(h), lo[i_h], hi[i_h]))
        grid.append(th)
    # one start per tire form: its best grid point if that clearly beats the prior, else the prior itself
    starts: list[tuple[np.ndarray, np.ndarray]] = [(theta_base, theta_base)]  # (start, where unfitted rests)
    if len(grid) > 1:
        costs = [math.inf if prob.failed_at(th) else float(np.sum(r ** 2))
                 for th, r in zip(grid, prob.replays(grid))]
        of_form = lambda th: None if i_n is None or i_pk is None else (th[i_n], th[i_pk])
        starts = []
        for form in dict.fromkeys(of_form(th) for th in grid):  # the prior's form first
            best = min((k for k, th in enumerate(grid) if of_form(th) == form), key=lambda k: costs[k])
            base = theta_base.copy()
            if form is not None:
                base[i_n], base[i_pk] = form  # a tire form is a choice of model: unfitted, its keys rest there
            if costs[best] < COARSE_GAIN * cost(base):
                starts.append((grid[best], base))
            elif not starts:  # the prior's form is always fitted, from the prior if no grid point beats it
                starts.append((base, base))
        prob.say(f"  coarse start: {len(grid)} replays, cost {cost_prior:.4g} at the prior, "
                 f"{min(costs):.4g} at the best grid point; {len(starts)} start(s) fitted")

    from scipy.optimize import least_squares

    def fit(theta_start: np.ndarray, free_idx: list[int]) -> np.ndarray:
        """Bounded least squares on ``free_idx``, the others held at ``theta_start``."""
        free = np.array(free_idx)

        def fun(x):
            th = theta_start.copy()
            th[free] = x
            return prob.replays([th])[0]

        def jac_fun(x):
            th = theta_start.copy()
            th[free] = x
            r, jac = prob.jacobian(th, free_idx)
            prob.say(f"    iteration: cost {float(np.sum(r ** 2)):.4g}, "
                     + ", ".join(f"{keys[k]} {cands[k].value(priors[k], th[k]):.4g}" for k in free_idx))
            return jac

        x0 = np.clip(theta_start[free], lo[free] + 1e-9, hi[free] - 1e-9)
        sol = least_squares(fun, x0, jac=jac_fun, bounds=(lo[free], hi[free]), x_scale=res_tol[free],
                            method="trf", max_nfev=max_nfev, xtol=1e-3, ftol=1e-4)
        out = theta_start.copy()
        out[free] = sol.x
        prob.say(f"  least squares on {[keys[k] for k in free_idx]}: cost {cost_prior:.4g} (prior) -> "
                 f"{2 * sol.cost:.4g} in {sol.nfev} evaluations ({prob.n_replays} replays so far)")
        return out

    def identify_and_fit(theta0: np.ndarray, theta_base: np.ndarray, notes: list[str]):
        """Steps 2-4 from ``theta0``; unfitted parameters rest at ``theta_base``. Returns the fitted theta, the
        fitted indices, their sigmas and the reasons for the others."""
        # 2. identifiability at the coarse start, channel variances from the sensor noise
        _, jac0 = prob.jacobian(theta0, list(range(n)))
        kept, _, reasons = _selection(jac0, list(range(n)), res_tol, None, keys)
        prob.say(f"  identifiable at the start: {[keys[k] for k in kept] or 'nothing'}")
        sigmas: dict[int, float] = {}
        theta = np.where(np.isin(np.arange(n), kept), theta0, theta_base)  # what is not fitted keeps its prior
        w = None
        for _ in range(MAX_FITS):
            if not kept:
                break
            # 3. least squares on them
            theta = fit(theta, kept)
            # 4. at the fit, each channel's variance from its residual (model error counts as noise); the weights
            # are those of the first (widest) fit, so that a narrower refit cannot talk itself out of everything
            r1, jac1 = prob.jacobian(theta, kept)
            if w is None:
                w = residual_weights(r1, prob.channel_blocks())
            kept2, sigmas, why = _selection(jac1, kept, AT_FIT_FACTOR * res_tol, w, keys)
            if at_bound == "prior":
                pressed = [k for k in kept2 if k != i_mu and k not in raised
                           and (theta[k] <= lo[k] + 1e-6 or theta[k] >= hi[k] - 1e-6)]
                for k in pressed:
                    kept2.remove(k)
                    side = "lower" if theta[k] <= lo[k] + 1e-6 else "upper"
                    why[k] = (f"the fit pressed it to its {side} calibration bound "
                              f"({cands[k].value(priors[k], theta[k]):.4g}): the model's form, not this parameter")
                if pressed:
                    _, sigmas, _ = _selection(jac1, kept2, np.full(n, np.inf), w, keys)
            if i_mu is not None and i_mu in kept2:
                mu_fit = cands[i_mu].value(priors[i_mu], theta[i_mu])
                if peak_use < NEAR_LIMIT * mu_fit:
                    kept2.remove(i_mu)
                    why[i_mu] = f"the logs use {peak_use / mu_fit:.0%} of the friction (< {NEAR_LIMIT:.0%})"
                    _, sigmas, _ = _selection(jac1, kept2, np.full(n, np.inf), w, keys)
            reasons.update(why)
            if kept2 == kept:
                break
            prob.say(f"  not identifiable at the fit: {[keys[k] for k in kept if k not in kept2]}; "
                     "those return to their priors, the rest is refitted")
            theta = np.where(np.isin(np.arange(n), kept2), theta, theta_base)
            kept = kept2
        else:
            if kept:
                notes.append(f"the identifiable set still changed after {MAX_FITS} fits; the last fit is kept")

        if kept:  # a fit must never leave the car worse than its prior (a long log can end a refit off its basin)
            cost_fit = cost(theta)
            if not cost_fit < cost_prior:
                notes.append(f"the fit ended with a scaled cost of {cost_fit:.4g} against {cost_prior:.4g} at the "
                             f"prior: the prior is kept ({', '.join(keys[k] for k in kept)} not identifiable from "
                             "these logs)")
                for k in kept:
                    reasons[k] = "the fit did not improve on the prior"
                kept, theta = [], theta_base.copy()
        return theta, kept, sigmas, reasons

    fits = []
    for start, base in starts:
        trial_notes: list[str] = []
        out = identify_and_fit(start, base, trial_notes)
        fits.append((cost(out[0]), out, trial_notes, base))
    best = min(range(len(fits)), key=lambda k: fits[k][0])
    _, (theta, kept, sigmas, reasons), trial_notes, theta_base = fits[best]
    notes.extend(trial_notes)
    if len(fits) > 1:
        def form_name(base: np.ndarray) -> str:
            if base[i_n] == 0.0 and base[i_pk] == 0.0:
                return "the prior's"
            return (f"fiala_shape {cands[i_n].value(priors[i_n], base[i_n]):.3g} with c_alpha_peak_load_ratio "
                    f"{cands[i_pk].value(priors[i_pk], base[i_pk]):.3g}")
        tried = "; ".join(f"{form_name(f[3])}: fitted cost {f[0]:.4g}" for f in fits)
        notes.append(f"tire form {form_name(fits[best][3])} kept, the lowest fitted cost of the forms tried ({tried})")
        prob.say(f"  {notes[-1]}")
    for k in kept:
        if theta[k] <= lo[k] + 1e-6 or theta[k] >= hi[k] - 1e-6:
            side = "lower" if theta[k] <= lo[k] + 1e-6 else "upper"
            notes.append(f"{keys[k]} ended at its {side} calibration bound (compensating for the model's form?)")
    rms_after = prob.channel_rms(theta)
    vehicle_out, mu_out = prob.params(theta)
    results = []
    for j, c in enumerate(cands):
        ident = j in kept
        value = c.value(priors[j], theta[j] if ident else theta_base[j])
        sigma = None
        if ident and j in sigmas:
            sigma = sigmas[j] * (value if c.scale == "log" else 1.0)
        bound = lower_bound if c.key == FRICTION else proven.get(c.key)
        results.append(ParameterResult(c.key, float(priors[j]), float(value), ident, sigma, bound,
                                       "" if ident else reasons.get(j, "the logs do not excite it")))
    for c in held:
        value = mu_prior if c.key == FRICTION else float(getattr(vehicle, c.key))
        results.append(ParameterResult(c.key, value, value, False, None,
                                       lower_bound if c.key == FRICTION else None,
                                       f"held at the prior car's value ({HELD_WHY.get(c.key, 'asked')}); free it "
                                       "to fit it"))
    order = [c.key for c in candidates]
    results.sort(key=lambda r: order.index(r.key))
    if not kept:  # nothing fitted: the prior car, with what the logs prove (friction, drive and brake limits)
        vehicle_out, mu_out = prob.params(theta_base)
    return Calibration(vehicle_out, float(mu_out), results, rms_before, rms_after, names, RESIDUAL_CHANNELS,
                       prob.n_replays, prob.failed, time.perf_counter() - t_start, notes,
                       cost(theta if kept else theta_base))


__all__ = ["CANDIDATES", "Calibration", "CalibrationError", "Candidate", "FitTried", "ParameterResult",
           "RESIDUAL_CHANNELS", "RESTRICTED_FITS", "ReplayScore", "USED_COLUMNS", "calibrate", "calibrate_one",
           "replay_runs", "channel_noise", "friction_lower_bound", "friction_peak_use",
           "longitudinal_lower_bounds", "used_frame"]
