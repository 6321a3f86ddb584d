"""Peak memory of every ``velheal`` command on the default data (issue 14 item 6: each under 2 GB).

The commands are the demo's steps, each run as its own process on the shipped data: build the base store,
regenerate lateral tests 3 and 4 at the default frictions, the default sweep, the three heals of the demo, the
calibration of the BMW 320i on the first 10 s of its step steer, ``estimate`` with every method, ``compare`` of
the six noisy lateral logs on four stores with every method, and (``--demo``) the whole ``velheal demo``.
Measured as in :mod:`benchmarks.scaling`: ``ru_maxrss`` of the command's process (``os.wait4``: the largest
single process) and the resident memory of its whole process tree sampled every 50 ms (worker processes and
their fork server included): the RSS sum (shared pages counted in every process: it errs high) and, every
200 ms, the PSS sum (each shared page split among its processes).

Run: ``python -m benchmarks.memory [--store BASE] [--demo]``; the table goes to
``benchmarks/results/memory.md``. Without ``--store`` the base store is built (that step is measured too).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.scaling import RESULTS, measure

LIMIT_MB = 2048
LATERAL = ("lat1_dlc_85kph_dry", "lat2_step_steer_70kph", "lat3_low_speed_step_steer_wet",
           "lat4_harsh_steer_ice_lt20kph", "lat5_low_speed_harsh_steer_wet", "lat6_flick_80kph")


def velheal(*args) -> list[str]:
    return [sys.executable, "-m", "velheal", *map(str, args)]


def commands(work: Path, base: Path | None) -> list[tuple[str, list[str]]]:
    from velheal.models.logio import data_root
    from velheal.pipelines.demo import CALIBRATION_LOG, CALIBRATION_S, split_log

    logs = data_root() / "logs"
    stores = work / "stores"
    first, _rest = split_log(logs / f"{CALIBRATION_LOG}_noisy.parquet", work / "eval", CALIBRATION_S)
    prior = logs / f"{CALIBRATION_LOG}_noisy.vehicle.toml"
    noisy = [logs / f"{n}_noisy.parquet" for n in LATERAL]
    out: list[tuple[str, list[str]]] = []
    if base is None:
        base = stores / "base"
        out.append(("build-reference", velheal("build-reference", "--out", base, "--quiet")))
    out += [
        ("regen lat3 (mu 0.3 0.5 0.7 0.9)", velheal("regen", logs / "lat3_low_speed_step_steer_wet_noisy.parquet",
                                                    "--out", work / "regen", "--quiet")),
        ("regen lat4 (mu 0.3 0.5 0.7 0.9)", velheal("regen", logs / "lat4_harsh_steer_ice_lt20kph_noisy.parquet",
                                                    "--out", work / "regen", "--quiet")),
        ("sweep (default grid, 320 runs)", velheal("sweep", "--out", work / "sweep", "--quiet")),
        ("heal regen", velheal("heal", "--reference", base, "--add", work / "regen", "--out",
                               stores / "healed_regen")),
        ("heal regen --mode thesis", velheal("heal", "--reference", base, "--add", work / "regen", "--out",
                                             stores / "healed_regen_thesis", "--mode", "thesis")),
        ("heal sweep", velheal("heal", "--reference", base, "--add", work / "sweep", "--out",
                               stores / "healed_manifold")),
        ("calibrate BMW 320i (first 10 s)", velheal("calibrate", first, "--vehicle", prior, "--out",
                                                    work / "cal" / "bmw_320i.vehicle.toml", "--quiet")),
    ]
    for method in ("nw", "gpr", "kf", "fused"):
        out.append((f"estimate vy --method {method}",
                    velheal("estimate", noisy[0], "--reference", base, "--target", "vy", "--method", method,
                            "--out", work / f"est_{method}.parquet")))
    out.append(("estimate vx --method nw", velheal("estimate", logs / "lon1_wide_speed_range_noisy.parquet",
                                                   "--reference", base, "--target", "vx", "--method", "nw",
                                                   "--out", work / "est_vx.parquet")))
    refs = [a for s in (base, stores / "healed_regen", stores / "healed_regen_thesis", stores / "healed_manifold")
            for a in ("--reference", s)]
    methods = [a for m in ("nw", "gpr", "kf", "fused") for a in ("--method", m)]
    out.append(("compare vy: 6 logs x 4 stores x nw gpr kf fused",
                velheal("compare", *noisy, *refs, *methods, "--target", "vy", "--out", work / "compare_vy",
                        "--quiet")))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", help="an existing base store (skips and does not measure build-reference)")
    ap.add_argument("--demo", action="store_true", help="also the whole `velheal demo` (about 5 min)")
    ap.add_argument("--work", help="work folder (default: a temporary one)")
    ap.add_argument("--out", default=str(RESULTS / "memory.md"))
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        work = Path(tmp)
        base = Path(args.store) if args.store else None
        steps = commands(work, base)
        if args.demo:
            steps.append(("demo (whole, 8 steps)", velheal("demo", "--out", work / "demo")))
        for name, argv_ in steps:
            r = measure(argv_)
            rows.append((name, r))
            print(f"{name}: {r['wall_s']:.1f} s, ru_maxrss {r['maxrss_mb']:.0f} MB, tree {r['tree_peak_mb']:.0f} MB "
                  f"(PSS {r['tree_pss_mb']:.0f}), "
                  f"exit {r['exit']}{(' ' + r['error'][-300:]) if r.get('error') else ''}", flush=True)
        shutil.rmtree(work, ignore_errors=True)
    lines = [f"# benchmarks/memory.py, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} (2 cores shared)", "",
             "Peak memory of each command on the shipped data: `ru_maxrss` of the command's process and the sampled "
             "peaks of its whole process tree (workers and their fork server included): the RSS sum counts shared "
             "pages in every process, so it errs high (the workers share the simulator's pages with the fork server "
             "they are forked from); the PSS sum counts each page once. Limit: "
             f"{LIMIT_MB} MB, judged on the largest of the three.", "",
             "| command | wall s | ru_maxrss MB | tree peak MB (RSS sum) | tree peak MB (PSS sum) | under 2 GB | exit |",
             "|---|---:|---:|---:|---:|---|---:|"]
    for name, r in rows:
        peak = max(r["maxrss_mb"], r["tree_peak_mb"], r["tree_pss_mb"])
        lines.append(f"| {name} | {r['wall_s']:.1f} | {r['maxrss_mb']:.0f} | {r['tree_peak_mb']:.0f} | "
                     f"{r['tree_pss_mb']:.0f} | "
                     f"{'yes' if peak < LIMIT_MB else '**no**'} | {r['exit']} |")
    from velheal.atomic import write_text

    write_text(Path(args.out), "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
