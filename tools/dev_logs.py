"""Development logs for choosing healing settings, never shipped and never scored in the README's tables: other
vehicles, maneuvers and frictions than ``data/logs`` (``python -m tools.dev_logs OUT_DIR`` from the repository
root, with ``pip install '.[logs]'``)."""

from __future__ import annotations

import sys
from pathlib import Path

from tools.commonroad_logs import Maneuver, _const, _dlc, bump, smooth_step, tapered_sine, write_maneuver
from velheal.models.sensors import SensorNoise


def maneuvers() -> list[Maneuver]:
    """Two normal maneuvers of the BMW and the Escort, a Vanagon sine, a low-speed harsh test and a BMW flick."""
    return [
        Maneuver("dev_dlc_60kph_mu06_escort", 1, 0.6, 12.0, "double lane change", "development, normal",
                 "Ford Escort, DLC at 60 kph on mu 0.6", swa_deg=_dlc(40.0, 2.5, 1.3, 1.2), speed_kph=_const(60.0)),
        Maneuver("dev_step_50kph_bmw_mu08", 2, 0.8, 14.0, "step steer", "development, normal",
                 "BMW 320i, 50 deg step at 50 kph on mu 0.8",
                 swa_deg=lambda t: 50.0 * (smooth_step(t, 2.0, 0.4) - smooth_step(t, 9.0, 0.5)),
                 speed_kph=_const(50.0)),
        Maneuver("dev_sine_70kph_vanagon", 3, 1.0, 12.0, "sine steer", "development, normal",
                 "VW Vanagon, 40 deg 0.5 Hz sine at 70 kph, dry", swa_deg=lambda t: 40.0 * tapered_sine(t, 2.0, 8.0, 0.5),
                 speed_kph=_const(70.0)),
        Maneuver("dev_lowspeed_harsh_escort_mu03", 1, 0.3, 16.0, "low-speed harsh steering", "development, harsh",
                 "Ford Escort at 16-20 kph on mu 0.3: 180-300 deg pulses and a hold",
                 swa_deg=lambda t: (250.0 * bump(t, 2.0, 1.3) - 300.0 * bump(t, 4.0, 1.4) + 220.0 * bump(t, 7.0, 1.2)
                                    + 180.0 * (smooth_step(t, 9.5, 0.6) - smooth_step(t, 13.0, 0.6))),
                 speed_kph=lambda t: 20.0 - 4.0 * smooth_step(t, 5.0, 3.0)),
        Maneuver("dev_flick_70kph_bmw_mu06", 2, 0.6, 12.0, "flick", "development, flick",
                 "BMW 320i flick at 70 kph on mu 0.6",
                 swa_deg=lambda t: 60.0 * bump(t, 7.0, 0.8) - 140.0 * bump(t, 7.72, 0.9), speed_kph=_const(70.0),
                 stop_abs_beta_deg=20.0),
    ]


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m tools.dev_logs OUT_DIR", file=sys.stderr)
        return 2
    out = Path(args[0])
    out.mkdir(parents=True, exist_ok=True)
    for m in maneuvers():
        print(write_maneuver(m, out, SensorNoise())[1], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
