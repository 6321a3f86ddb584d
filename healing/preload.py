"""What the local pools' fork server imports once for its workers (``executor.SIMULATOR_PRELOAD``): the
simulator's and the sweep's modules and pyarrow, not pandas (the workers write their runs' logs from the
simulator's columns; 0.25 s less before the first runs), and, when numba holds it on disk, the step loop's
compiled build (0.03 s:
its load skips numba's registries, ``velheal.jitcache``), so that every worker forked from
the server starts with them. Never compiles: with no build on disk a worker compiles it, and says so
(``executor.start_workers``)."""

import gc
import sys

gc.disable()  # the imports make some 10^5 objects and no garbage: collecting through them cost 0.1 s of CPU

import pyarrow.parquet  # noqa: F401 (the workers write their runs' Parquet files; pandas they never need)

from . import sweep  # noqa: F401

try:
    from velheal.sim.simulator import load_cached_kernel

    load_cached_kernel()
except Exception as exc:  # the workers then load or compile it themselves; the server must stay up
    print(f"velheal: the fork server could not load the simulator's step loop: {exc!r}", file=sys.stderr)
gc.freeze()  # what the imports made lives as long as the server and its workers: the collector skips it
gc.enable()  # for the workers forked from the server
