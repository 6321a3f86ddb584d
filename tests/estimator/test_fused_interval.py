"""The fused vy interval: its calibration recovers a planted error-variance model and covers 95 % of fresh logs
drawn from it; the stream reports the interval of that model."""

import numpy as np
import pytest

from velheal.estimator.features import DT_S
from velheal.estimator.fused import FusedEstimator, FusedNoise, calibrate_vy_interval, vy_interval_extra

PLANTED = {"interval_disagreement": 0.6, "interval_floor_mps": 0.01, "interval_relative": 0.1}


def planted_logs(seed: int, n_logs: int, n: int = 400, rho: float = 0.9) -> list[tuple]:
    """Logs (error, var_vy, disagreement2, vy) whose error is Gaussian with the standard deviation of the interval
    model with :data:`PLANTED` weights (covariance weight 1), time-correlated as a filter's error is (AR(1), rho
    per sample): the 95 % quantile of |error| / s is 1.96 by construction."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT_S
    logs = []
    for _ in range(n_logs):
        phase = rng.uniform(0.0, 2 * np.pi)
        vy = rng.uniform(0.05, 0.5) * np.sin(2 * np.pi * rng.uniform(0.1, 0.6) * t + phase)
        var = (rng.uniform(0.002, 0.02) * (1.0 + 0.5 * np.sin(2 * np.pi * 0.2 * t + phase))) ** 2
        d2 = (rng.uniform(0.01, 0.15) * (1.0 + 0.8 * np.abs(np.sin(2 * np.pi * 0.3 * t)))) ** 2
        s = np.sqrt(var + PLANTED["interval_disagreement"] ** 2 * d2 + PLANTED["interval_floor_mps"] ** 2
                    + (PLANTED["interval_relative"] * vy) ** 2)
        u = np.empty(n)
        u[0] = rng.standard_normal()
        for k in range(1, n):
            u[k] = rho * u[k - 1] + np.sqrt(1.0 - rho * rho) * rng.standard_normal()
        logs.append((s * u, var, d2, vy))
    return logs


def coverage(log: tuple, noise: FusedNoise) -> float:
    e, var, d2, vy = log
    half = noise.interval_z * np.sqrt(noise.interval_covariance ** 2 * var + vy_interval_extra(noise, d2, vy))
    return float(np.mean(np.abs(e) <= half))


def test_calibration_recovers_the_planted_variance_model():
    fitted = calibrate_vy_interval(planted_logs(3, 60))
    assert fitted["interval_covariance"] == 1.0
    assert fitted["interval_disagreement"] == pytest.approx(PLANTED["interval_disagreement"], rel=0.1)
    assert fitted["interval_relative"] == pytest.approx(PLANTED["interval_relative"], rel=0.15)
    assert fitted["interval_floor_mps"] < 0.02
    assert fitted["interval_z"] == pytest.approx(1.96, abs=0.1)


def test_calibrated_interval_covers_95_percent_of_fresh_logs_and_a_wrong_one_does_not():
    noise = FusedNoise(**calibrate_vy_interval(planted_logs(3, 60)))
    fresh = planted_logs(4, 40)
    covs = np.array([coverage(log, noise) for log in fresh])
    assert 0.93 <= np.median(covs) <= 0.97
    assert 0.93 <= covs.mean() <= 0.97
    assert np.mean((covs >= 0.90) & (covs <= 0.99)) >= 0.8
    no_disagreement = FusedNoise(**{**calibrate_vy_interval(planted_logs(3, 60)), "interval_disagreement": 0.0})
    assert np.median([coverage(log, no_disagreement) for log in fresh]) < 0.85


def test_stream_reports_the_interval_of_the_variance_model(store, held_out_logs):
    """The stream's vy bounds are interval_z sqrt((interval_covariance sigma_vy)^2 + extra) of its own state: the
    formula the fit tool scores coverage with."""
    _name, df, v = held_out_logs[0]
    noise = FusedNoise(interval_covariance=1.3, interval_disagreement=0.7, interval_floor_mps=0.02,
                       interval_relative=0.2, interval_z=2.2)
    stream = FusedEstimator("nw", noise=noise).fit(store).stream(v, axle_stiffness_n_per_rad=(9e4, 1e5))
    got, want = [], []
    for row in df.itertuples(index=False):
        r = stream.step(dict(row._asdict()))
        if r.valid:
            var = stream.variance(1)  # the mixture of the two models (the first alone while the second has no weight)
            got.append(0.5 * (r.vy_upper - r.vy_lower))
            want.append(noise.interval_z * np.sqrt(noise.interval_covariance ** 2 * var
                                                   + vy_interval_extra(noise, stream.disagreement2, r.vy)))
    assert len(got) > 0.9 * len(df)
    np.testing.assert_allclose(got, want, rtol=1e-9)
