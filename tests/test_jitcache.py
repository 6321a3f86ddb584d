"""The numba builds of the estimators and the simulator load from the disk cache without numba's registries."""

import subprocess
import sys

import numba
import numpy as np
import pytest

from velheal.estimator import fused, gpr, nw, selection
from velheal.jitcache import load_without_refresh
from velheal.sim import kernel

MODULES = (selection, gpr, nw, fused, kernel)

PROBE = """
import sys
REGISTRY = "numba.np.polynomial.polynomial_functions"  # imported by a refresh of the target context only
import numpy as np
from velheal.estimator import fused, gpr, nw, selection
from velheal.estimator.nw import NWSettings, bandwidth, nw_from_distances
from velheal.estimator.selection import EllipsoidSelector, radii
if sys.argv[1] == "numba":  # numba's own load: the target context refreshed first
    for module in (selection, gpr, nw, fused):
        for f in vars(module).values():
            if "load_overload" in getattr(getattr(f, "_cache", None), "__dict__", {}):
                del f._cache.load_overload
rng = np.random.default_rng(0)
X = rng.uniform(size=(2000, 2))
y = np.sin(2 * np.pi * X[:, 0]) + X[:, 1] ** 2
sel = EllipsoidSelector(X, np.zeros(2), np.ones(2), radii(np.array([0.5, 0.5]), 0.05, "uniform"))
est = []
for q in rng.uniform(0.1, 0.9, size=(50, 2)):
    d, idx, _ = sel.select(sel.scaled(q), 20, 400)
    est.append(nw_from_distances(d, y[idx], bandwidth(d, NWSettings())))
print(np.array(est).tobytes().hex() == sys.stdin.read().strip(), REGISTRY in sys.modules)
"""


def _cached_dispatchers(module):
    return [f for f in vars(module).values()
            if isinstance(f, numba.core.dispatcher.Dispatcher) and f._cache.__class__.__name__ != "NullCache"]


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.__name__)
def test_every_cached_build_of_the_module_loads_without_refresh(module):
    found = _cached_dispatchers(module)
    assert found and all("load_overload" in vars(f._cache) for f in found)


def test_only_numba_dispatchers_are_changed():
    assert load_without_refresh(1, "text", np.zeros(2), print) == 0


def test_the_estimators_give_the_same_numbers_as_with_numbas_own_load():
    """A fresh process estimating loads the estimators' builds without the compiler's registries and gets the
    same bits as when numba refreshes its target context before loading them."""
    from velheal.estimator.nw import NWSettings, bandwidth, nw_from_distances
    from velheal.estimator.selection import EllipsoidSelector, radii

    rng = np.random.default_rng(0)
    X = rng.uniform(size=(2000, 2))
    y = np.sin(2 * np.pi * X[:, 0]) + X[:, 1] ** 2
    sel = EllipsoidSelector(X, np.zeros(2), np.ones(2), radii(np.array([0.5, 0.5]), 0.05, "uniform"))
    est = []
    for q in rng.uniform(0.1, 0.9, size=(50, 2)):  # compiled (and cached) here if this checkout is fresh
        d, idx, _ = sel.select(sel.scaled(q), 20, 400)
        est.append(nw_from_distances(d, y[idx], bandwidth(d, NWSettings())))
    expected = np.array(est).tobytes().hex()
    seen = {how: subprocess.run([sys.executable, "-c", PROBE, how], input=expected, capture_output=True, text=True,
                                check=True).stdout.split() for how in ("velheal", "numba")}
    assert seen == {"velheal": ["True", "False"], "numba": ["True", "True"]}
