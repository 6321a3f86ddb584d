"""Cost of ``--method fused`` per 40 Hz step on top of the kernel estimate it uses (issue 12: at most 0.1 ms).

Same store, same samples, passes alternated: the fused stream (kernel inside, fed the filter's vx and vy) against
the kernel alone as the filter runs it (``speed='log'``) and against the default kernel (its own NW vx estimator
for the speed feature). Shipped noisy DLC log, base store.

    .venv/bin/python benchmarks/bench_fused.py --store /work/stores/base [--out benchmarks/results/bench_fused.md]
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from velheal.estimator import KernelEstimator, ReferenceStore
from velheal.estimator.fused import FusedEstimator
from velheal.healing.reference import vehicle_constants
from velheal.models.logio import data_root, read_log

PASSES = 5


def _per_step_ms(fn, n: int) -> float:
    """The step loop's own time (``attrs['elapsed_s']``), per sample."""
    return 1e3 * float(fn().attrs["elapsed_s"]) / n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", required=True)
    p.add_argument("--out")
    args = p.parse_args()
    warnings.simplefilter("ignore")
    store = ReferenceStore.load(args.store)
    test = read_log(data_root() / "logs" / "lat1_dlc_85kph_dry_noisy.parquet")
    v, c = vehicle_constants(test.vehicle), test.vehicle.axle_cornering_stiffness
    f, n = test.frame, len(test.frame)
    lines = ["# Fused estimator cost per 40 Hz step (ms)", "", f"{n} samples, passes alternated, median of {PASSES}.",
             "", "| kernel | fused | kernel as used (speed=log) | default kernel | fused - kernel as used |",
             "|---|---|---|---|---|"]
    for kernel in ("nw", "gpr"):
        fused = FusedEstimator(kernel).fit(store)
        alone = KernelEstimator("vy", kernel, speed="log").fit(store)
        default = KernelEstimator("vy", kernel).fit(store)
        fv = f.assign(vx=f["vx"])  # the kernel alone reads the log's vx as its speed: the fused filter supplies it
        fused.predict(f, v, axle_stiffness_n_per_rad=c)  # compile and warm caches
        alone.predict(fv, v)
        default.predict(f, v)
        a, b, d = [], [], []
        for _ in range(PASSES):
            a.append(_per_step_ms(lambda: fused.predict(f, v, axle_stiffness_n_per_rad=c), n))
            b.append(_per_step_ms(lambda: alone.predict(fv, v), n))
            d.append(_per_step_ms(lambda: default.predict(f, v), n))
        med = lambda x: sorted(x)[len(x) // 2]
        lines.append(f"| {kernel} | {med(a):.3f} | {med(b):.3f} | {med(d):.3f} | {med(a) - med(b):.3f} |")
        print(lines[-1], flush=True)
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
