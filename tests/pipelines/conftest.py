"""Shared by the command tests: a small simulated store and two held-out logs."""

import hashlib

import pandas as pd
import pytest

from velheal.estimator import ReferenceStore
from velheal.healing.reference import rows_of_frame
from velheal.models.logio import load_vehicle, write_log
from velheal.sim import maneuvers as M
from velheal.sim.simulator import Road, Run, simulate


@pytest.fixture(scope="session")
def world(tmp_path_factory):
    """A store from 8 simulated runs of two vehicles, and two held-out logs of a third vehicle."""
    root = tmp_path_factory.mktemp("world")
    runs = []
    for key in ("d_class", "c_class"):
        v = load_vehicle(key)
        for mu in (0.5, 0.9):
            runs.append(Run(v, M.lane_change(60, 60.0 * mu), Road.uniform(mu), name=f"{key}_dlc_{mu}"))
            runs.append(Run(v, M.sine_steer(45, 50.0 * mu, 0.5, 3), Road.uniform(mu), name=f"{key}_sine_{mu}"))
    rows = [rows_of_frame(r.frame, r.run.vehicle, r.run.name, "original", r.run.road.nominal_mu)
            for r in simulate(runs)]
    store = ReferenceStore.from_rows(pd.concat(rows, ignore_index=True))
    store.write(root / "base")
    test_vehicle = load_vehicle("e_class")
    logs = []
    for name, man in (("slc", M.lane_change(55, 45.0, double=False)), ("sine", M.sine_steer(50, 35.0, 0.4, 2))):
        res = simulate(Run(test_vehicle, man, Road.uniform(0.7)))
        logs.append(write_log(root / "logs" / f"{name}.parquet", res.frame, test_vehicle, test={"mu": 0.7}))
    return root, root / "base", logs


def _tree_digest(folder):
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def tree_digest():
    """``tree_digest(folder)``: SHA-256 of every file under ``folder``, by relative path."""
    return _tree_digest
