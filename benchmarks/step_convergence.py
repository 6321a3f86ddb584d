"""Physics-step convergence: harsh runs at 2.5 and 5 ms against 1.25 ms (why 2.5 ms is the default step).

Run: ``.venv/bin/python -m benchmarks.step_convergence``. Prints the RMS differences of vy and yaw rate and the
largest wheel-speed difference from the 1.25 ms result.
"""

import os

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np

from velheal.models.logio import data_root, load_vehicle, read_log
from velheal.sim import maneuvers as M
from velheal.sim.regen import regen_runs
from velheal.sim.simulator import Road, Run, simulate


def rms(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


def main() -> None:
    v = load_vehicle("chevrolet_equinox")
    ice = read_log(data_root() / "logs" / "lat4_harsh_steer_ice_lt20kph.parquet")
    launch = M.Maneuver("launch", M.StepSteer(200.0, 2.0, 0.5), M.SpeedPoints((0, 1, 5, 8, 12), (0, 0, 30, 0, 0)),
                        12.0)
    cases = {
        "flick 80 kph mu 0.6": Run(v, M.flick(80, 120, 1.5), Road.uniform(0.6)),
        "flick 100 kph mu 0.4": Run(v, M.flick(100, 90, 1.5), Road.uniform(0.4)),
        "acceleration in turn mu 0.4": Run(v, M.acceleration_in_turn(120, 2.0), Road.uniform(0.4)),
        "standstill launch on ice": Run(v, launch, Road.uniform(0.15)),
        "CommonRoad ice test replay": regen_runs(ice, [0.2])[0],
    }
    print(f"{'case':30s} {'step ms':>7s} {'vy RMS diff':>12s} {'r RMS diff':>11s} {'max omega diff':>15s}")
    for name, run in cases.items():
        res = {dt: simulate(run, dt=dt).frame for dt in (0.00125, 0.0025, 0.005)}
        ref = res[0.00125]
        for dt in (0.0025, 0.005):
            f = res[dt]
            n = min(len(f), len(ref))
            a, b = f.iloc[:n], ref.iloc[:n]
            print(f"{name:30s} {dt * 1e3:7.2f} {rms(a.vy.values, b.vy.values):12.4f} "
                  f"{rms(a.yaw_rate.values, b.yaw_rate.values):11.4f} "
                  f"{np.abs(a.omega_fl.values - b.omega_fl.values).max():15.3f}")


if __name__ == "__main__":
    main()
