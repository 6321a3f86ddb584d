"""velheal: vehicle velocity estimation with local kernel methods, and healing of their reference data.

Subpackages, each depending only on those before it: :mod:`velheal.models` (vehicle, tire, log format),
:mod:`velheal.sim` (the MuJoCo vehicle), :mod:`velheal.estimator` (features, store, NW, GPR; none of ours),
:mod:`velheal.healing` (reference library, reduction, regeneration, manifolds), :mod:`velheal.pipelines`
(the command line).
"""


def __getattr__(name: str) -> str:
    """``__version__``, read from the installed distribution on first use (importing ``importlib.metadata``
    costs every process 0.04 s, and only the sweep's record asks for it)."""
    if name != "__version__":
        raise AttributeError(f"module 'velheal' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        value = version("velheal")
    except PackageNotFoundError:  # running from a source tree that was never installed
        value = "0+unknown"
    globals()["__version__"] = value
    return value
