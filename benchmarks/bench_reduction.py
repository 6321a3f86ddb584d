"""Benchmark: K-means reduction of 300 000 rows x 14 features (target <= 30 s on the 2-core machine).

Run: ``.venv/bin/python -m benchmarks.bench_reduction [n_rows]``; prints rows before/after and the time.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from tools.reduction_data import SYNTHETIC_COLUMNS, synthetic_features
from velheal.healing.reduction import ReductionSettings, normalise, reduce

TARGET_S = 30.0


def main(n_rows: int = 300_000) -> dict:
    frame = synthetic_features(n_rows, seed=0)
    x, _ = normalise(frame, SYNTHETIC_COLUMNS)
    t0 = time.perf_counter()
    keep = reduce(x, ReductionSettings(seed=0))
    elapsed_s = time.perf_counter() - t0
    dense = ((frame.vy.abs() < 1 / 3.6) & (frame.delta.abs() < np.radians(1.0))).to_numpy()
    kept = np.zeros(n_rows, dtype=bool)
    kept[keep] = True
    result = {"rows_before": n_rows, "rows_after": len(keep), "features": x.shape[1],
              "seconds": round(elapsed_s, 2), "dense_region_kept_share": round(float(kept[dense].mean()), 4),
              "target_s": TARGET_S, "ok": elapsed_s <= TARGET_S}
    print(f"reduction: {n_rows} -> {len(keep)} rows x {x.shape[1]} features in {elapsed_s:.1f} s "
          f"(target <= {TARGET_S:.0f} s); dense region |vy| < 1 kph, |delta| < 1 deg kept "
          f"{100 * kept[dense].mean():.1f} %")
    return result


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 300_000)
