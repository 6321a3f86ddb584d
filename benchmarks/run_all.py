"""Run every benchmark script in this folder (``make bench``: ``python -m benchmarks.run_all`` from the
repository root, so that the benchmarks import the installed ``velheal`` and the test-data ``tools``)."""

import pathlib
import runpy
import sys

here = pathlib.Path(__file__).parent
for script in sorted(here.glob("bench_*.py")):
    print(f"== {script.name}", flush=True)
    sys.argv = [str(script)]
    runpy.run_module(f"benchmarks.{script.stem}", run_name="__main__")
