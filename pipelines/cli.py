"""The ``velheal`` command line (CONTRACT.md section 2).

Exit codes: 0 success, 2 bad input (message on stderr naming file, column or field and row; nothing
written), 1 any other failure.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path
from typing import Callable, Sequence

os.environ.setdefault("MUJOCO_GL", "disable")


class UsageError(ValueError):
    """Bad input found by a command before it writes anything (exit 2)."""


def _bad_input_types() -> tuple[type[BaseException], ...]:
    from models.logio import LogError
    from models.vehicle import VehicleError

    types: list[type[BaseException]] = [UsageError, LogError, VehicleError]
    try:
        from estimator.store import StoreError

        types.append(StoreError)
    except ImportError:
        pass
    return tuple(types)


def _positive_mu(text: str) -> float:
    try:
        mu = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--mu: '{text}' is not a number") from None
    if not 0.05 <= mu <= 2.0:
        raise argparse.ArgumentTypeError(f"--mu: {mu} is not a road friction coefficient (0.05-2.0)")
    return mu


def _ensure_output_dir(path: Path, flag: str = "--out") -> None:
    if path.exists() and not path.is_dir():
        raise UsageError(f"{path}: {flag} must be a directory, a file is in the way")


# --- commands ------------------------------------------------------------------------------

def cmd_regen(args: argparse.Namespace) -> int:
    from pipelines.regen import regenerate

    out = Path(args.out)
    _ensure_output_dir(out)
    paths = regenerate(Path(args.log), mus=args.mu or [0.3, 0.5, 0.7, 0.9], out_dir=out,
                       stops=not args.no_stop, progress=not args.quiet)
    for p in paths:
        print(p)
    return 0


def cmd_vehicles(args: argparse.Namespace) -> int:
    from models.logio import load_vehicle, preset_names

    for key in preset_names():
        v = load_vehicle(key)
        print(f"{key:20s} {v.name}")
        if args.assumptions:
            for k, val in v.assumptions().items():
                print(f"    {k:34s} {val}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from pipelines.demo import run_demo

    run_demo(Path(args.out), quick=args.quick)
    return 0


COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "regen": cmd_regen,
    "vehicles": cmd_vehicles,
    "demo": cmd_demo,
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="velheal", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("regen", help="regenerate a logged test in the simulator at several road frictions")
    r.add_argument("log", help="logged test (.parquet or .csv with its .vehicle.toml sidecar)")
    r.add_argument("--mu", type=_positive_mu, action="append",
                   help="road friction (repeat; default 0.3 0.5 0.7 0.9)")
    r.add_argument("--out", required=True, help="output directory (one logged test per mu)")
    r.add_argument("--no-stop", action="store_true", help="disable the stop conditions (vx, vy, r, wheel lift)")
    r.add_argument("--quiet", action="store_true", help="no progress output")

    v = sub.add_parser("vehicles", help="list the vehicle presets")
    v.add_argument("--assumptions", action="store_true", help="also print every derived parameter")

    d = sub.add_parser("demo", help="the main job end to end on the shipped data")
    d.add_argument("--out", default="out/demo", help="output directory (default out/demo)")
    d.add_argument("--quick", action="store_true", help="a shorter demonstration")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.simplefilter("default")
    bad = _bad_input_types()
    try:
        return COMMANDS[args.command](args)
    except bad as exc:
        print(f"velheal {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"velheal {args.command}: interrupted", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
