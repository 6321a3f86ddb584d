"""A synthetic feature table shaped like vehicle reference data, for the reduction's tests and benchmark."""

from __future__ import annotations

import numpy as np
import pandas as pd


SYNTHETIC_COLUMNS = ("vx", "vy", "delta", "swa", "ay", "ax", "yaw_rate", "yaw_accel", "omega_fl", "omega_fr",
                     "omega_rl", "omega_rr", "vy_prev", "beta")


def synthetic_features(n_rows: int, seed: int = 0) -> pd.DataFrame:
    """A feature table shaped like vehicle reference data (SI units, 14 columns), for tests and benchmarks.

    Like the thesis's fig. 3.1 (half of 252k points in |vy| < 1 kph, |WA| < 1 deg, "most of the tests start and
    end with zero steering"): 52 % of the samples are the start and end of tests, straight at 0-1 m/s (road-wheel
    angle ~ N(0, 0.2 deg), |vy| ~ 0.02 m/s: the huge dense cluster); 1 % straight running at one of eight test
    speeds (30-120 kph); 39 % cornering at the test speeds (|angle| 1-5 deg); 8 % sparse edges (up to +-12 deg,
    large sideslip, any speed 3-40 m/s).
    """
    rng = np.random.default_rng(seed)
    n = int(n_rows)
    group = rng.choice(4, size=n, p=[0.52, 0.01, 0.39, 0.08])  # 0 start/stop, 1 straight, 2 cornering, 3 edge
    deg = np.pi / 180.0
    test_speeds_mps = np.linspace(30.0, 120.0, 8) / 3.6
    at_test_speed = rng.choice(test_speeds_mps, n) + rng.normal(0.0, 0.5, n)
    vx = np.select([group == 0, group == 3], [rng.uniform(0.0, 1.0, n), rng.uniform(3.0, 40.0, n)], at_test_speed)
    sign = rng.choice([-1.0, 1.0], n)
    delta = np.select([group <= 1, group == 2],
                      [rng.normal(0.0, 0.2 * deg, n), sign * rng.uniform(1.0 * deg, 5.0 * deg, n)],
                      rng.uniform(-12 * deg, 12 * deg, n))
    wheelbase_m, track_m, radius_m, ratio = 2.86, 1.62, 0.34, 17.4
    ay = np.clip(vx ** 2 * delta / wheelbase_m / (1 + 0.002 * vx ** 2), -9.0, 9.0)
    r = ay / np.maximum(vx, 0.5)
    noise = np.choose(group, [0.02, 0.04, 0.1, 0.5])
    vy = -np.where(group == 3, 0.24, 0.06) * vx * ay / 9.81 + rng.normal(0.0, 1.0, n) * noise
    half = 0.5 * track_m * r
    cols = {
        "vx": vx, "vy": vy, "delta": delta, "swa": delta * ratio, "ay": ay + rng.normal(0, 0.1, n),
        "ax": rng.normal(0.0, np.choose(group, [0.3, 0.3, 0.5, 2.0])), "yaw_rate": r,
        "yaw_accel": rng.normal(0.0, 1.0, n) * np.choose(group, [0.02, 0.02, 0.1, 0.6]),
        "omega_fl": (vx - half) / radius_m, "omega_fr": (vx + half) / radius_m,
        "omega_rl": (vx - half) / radius_m * (1 + rng.normal(0, 0.002, n)),
        "omega_rr": (vx + half) / radius_m * (1 + rng.normal(0, 0.002, n)),
        "vy_prev": vy + rng.normal(0.0, 0.02, n), "beta": np.arctan2(vy, np.maximum(vx, 0.5)),
    }
    return pd.DataFrame({c: cols[c] for c in SYNTHETIC_COLUMNS})


__all__ = ["SYNTHETIC_COLUMNS", "synthetic_features"]
