"""velheal: vehicle velocity estimation with local kernel methods, and healing of their reference data.

Subpackages, each depending only on those before it: :mod:`velheal.models` (vehicle, tire, log format),
:mod:`velheal.sim` (the MuJoCo vehicle), :mod:`velheal.estimator` (features, store, NW, GPR; none of ours),
:mod:`velheal.healing` (reference library, reduction, regeneration, manifolds), :mod:`velheal.pipelines`
(the command line).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("velheal")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"
