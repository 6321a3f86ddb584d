"""Physics-step convergence: harsh runs at 1.25, 2.5 and 5 ms compared with 1.25 ms (why 2.5 ms is the default)."""
import os, sys
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
os.environ.setdefault("MUJOCO_GL", "disable")
import numpy as np
from models.logio import load_vehicle, read_log
from sim.simulator import simulate, Run, Road, StopConditions
from sim import maneuvers as M
from sim.regen import regen_runs
v=load_vehicle('chevrolet_equinox')
t4=read_log(os.path.join(os.path.dirname(__file__), '..', 'data', 'logs', 'lat4_harsh_steer_ice_lt20kph.parquet'))
cases={'flick80_mu06':Run(v, M.flick(80,120,1.5), Road.uniform(0.6)),
 'flick100_mu04':Run(v, M.flick(100,90,1.5), Road.uniform(0.4)),
 'ait_mu04':Run(v, M.acceleration_in_turn(120, 2.0), Road.uniform(0.4)),
 'launch_ice':Run(v, M.Maneuver("launch", M.StepSteer(200.0, 2.0, 0.5), M.SpeedPoints((0, 1, 5, 8, 12), (0, 0, 30, 0, 0)),12.0), Road.uniform(0.15)),
 'cr_ice': regen_runs(t4,[0.2])[0]}
for k,run in cases.items():
    res={dt: simulate(run, dt=dt).frame for dt in [0.00125,0.0025,0.005]}
    ref=res[0.00125]
    for dt in [0.0025,0.005]:
        f=res[dt]; n=min(len(f),len(ref))
        print(k, dt, 'len', len(f), len(ref), 'vy rms diff', np.sqrt(np.mean((f.vy.values[:n]-ref.vy.values[:n])**2)).round(4), 'r diff', np.sqrt(np.mean((f.yaw_rate.values[:n]-ref.yaw_rate.values[:n])**2)).round(4), 'max|vy|', ref.vy.abs().max().round(2), 'omega diff', np.abs(f.omega_fl.values[:n]-ref.omega_fl.values[:n]).max().round(3))
