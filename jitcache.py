"""Loading velheal's numba builds from the disk cache without the compiler's registries (shared utility).

numba's ``Cache.load_overload`` refreshes the CPU target context before it loads a cached build: it imports and
installs every implementation registry of the compiler (numpy's linear algebra pulls in ``scipy.linalg``),
0.3 s of every process's first call of a cached function, which a build that is already compiled does not need
to be loaded and called. :func:`load_without_refresh` changes only the load of the dispatchers given: their
build comes from the cache with numba's reference-counting runtime initialised (for builds compiled with it),
and a cache miss compiles as before, numba's compiler refreshing the context itself. Standard library and numba
only; numba is imported by the caller.
"""

from __future__ import annotations

from typing import Any


def load_without_refresh(*objects: Any) -> int:
    """Make each numba dispatcher among ``objects`` (``njit`` functions with ``cache=True``; anything else is
    passed over, so a module may give its namespace's values) load its cached build without refreshing the
    target context first. Returns how many were changed: none with another numba's cache layout, or with
    caching switched off (a dispatcher without a disk cache), which then load as numba does."""
    from numba.core.dispatcher import Dispatcher

    changed = 0
    for dispatcher in objects:
        cache = getattr(dispatcher, "_cache", None) if isinstance(dispatcher, Dispatcher) else None
        load = getattr(cache, "_load_overload", None)
        guard = getattr(cache, "_guard_against_spurious_io_errors", None)
        if load is None or guard is None:
            continue
        cache.load_overload = _loader(load, guard, dispatcher.targetoptions.get("_nrt", True))
        changed += 1
    return changed


def _loader(load, guard, nrt: bool):
    def load_overload(sig, target_context):
        if nrt:  # what a build that counts references calls (NRT_*): registered once per process
            from numba.core.runtime import rtsys

            rtsys.initialize(target_context)
        with guard():
            return load(sig, target_context)
        return None  # the guard swallowed a spurious I/O error: compile instead

    return load_overload


__all__ = ["load_without_refresh"]
