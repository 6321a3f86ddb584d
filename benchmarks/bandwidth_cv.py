"""NW bandwidth check by cross-validation that leaves whole tests out (issue 3): grouped 5-fold CV on the base
store's rows over the bandwidth factor c of the median rule h = c * median neighbour distance.

Run after `velheal demo` (reads out/demo/stores/base) or pass the store path. Writes benchmarks/results/bandwidth_cv.md.
"""

import sys
from pathlib import Path

from velheal.estimator import ReferenceStore
from velheal.estimator.validation import cross_validate

store = ReferenceStore.load(sys.argv[1] if len(sys.argv) > 1 else "out/demo/stores/base")
table = cross_validate(store, "vy", "nw", "default", grid={"bandwidth_factor": [0.25, 0.5, 1.0, 2.0, 4.0]},
                       group="test", n_folds=5, max_rows_per_fold=2000, seed=0)
print(table.to_string(index=False))
out = Path(__file__).parent / "results" / "bandwidth_cv.md"
out.write_text("# NW bandwidth factor, grouped 5-fold CV (whole tests held out), base store, vy RMSE m/s\n\n```\n"
               + table.to_string(index=False) + "\n```\n")
