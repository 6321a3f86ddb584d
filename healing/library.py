"""The base ("original") maneuver library: the counterpart of the thesis's 500+ test database (section 5).

Six vehicles (Table 6.1) x longitudinal maneuvers, single and double lane changes, acceleration in turn,
slalom, sinusoidal steering and step steers, on dry (mu 0.9), wet (0.6) and slippery (0.3) roads, at moderate
levels: steering is sized from the linear bicycle model for a target steady lateral acceleration of 20-55 %
of mu g, so the library stays mostly in stable regions and leaves the edge of stability sparse, as the
thesis's did. The harsh-maneuver grid (flicks, acceleration in turn to the limit) is not part of it, and its
speeds and levels avoid the shipped test logs' maneuvers (85 kph DLC, 70 kph step steer, 80 kph flick, the
low-speed harsh steering tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from velheal.models.logio import load_vehicle, preset_names
from velheal.models.sensors import SensorNoise
from velheal.models.vehicle import G, Vehicle
from velheal.sim import maneuvers as M
from velheal.sim.runs import Road, Run, StopConditions

FRICTIONS = (0.9, 0.6, 0.3)  # dry, wet, slippery


@dataclass(frozen=True)
class LibrarySpec:
    """What the base library holds (the defaults give about 450 runs, 4000 vehicle-seconds)."""

    vehicles: tuple[str, ...] = tuple(preset_names())
    frictions: tuple[float, ...] = FRICTIONS
    lateral_levels: tuple[float, ...] = (0.2, 0.35, 0.55)  # steady ay / (mu g)
    seed: int = 0
    sensor_noise: SensorNoise | None = None  # corrupts the store rows' measured channels (see rows_of_frame)


def swa_for_ay_deg(vehicle: Vehicle, speed_kph: float, ay_mps2: float) -> float:
    """Steering-wheel angle (deg) that gives a steady ``ay`` in the linear bicycle model: delta = (L + K u^2) ay / u^2."""
    u = speed_kph / 3.6
    delta = (vehicle.wheelbase_m + vehicle.understeer_gradient_rad_per_mps2 * u * u) * ay_mps2 / (u * u)
    return math.degrees(delta * vehicle.steering_ratio)


def _clip_swa(swa_deg: float) -> float:
    return float(min(swa_deg, 540.0))


def library_runs(spec: LibrarySpec = LibrarySpec()) -> list[Run]:
    """Every run of the base library, in a fixed order with stable names."""
    rng = np.random.default_rng(spec.seed)
    runs: list[Run] = []
    for key in spec.vehicles:
        v = load_vehicle(key)
        for mu in spec.frictions:
            road = Road.uniform(mu)
            runs += [Run(v, man, road, StopConditions(), name=f"{key}_mu{mu:g}_{name}")
                     for name, man in _maneuvers(v, mu, spec.lateral_levels, rng)]
    return runs


def _maneuvers(v: Vehicle, mu: float, levels: tuple[float, ...], rng: np.random.Generator
               ) -> list[tuple[str, M.Maneuver]]:
    """The library's maneuvers of one vehicle on one road, in a fixed order (``rng`` picks sine frequencies)."""

    def swa(kph: float, ay: float) -> float:
        return _clip_swa(swa_for_ay_deg(v, kph, ay))

    out: list[tuple[str, M.Maneuver]] = []
    # longitudinal: acceleration and braking, gentle to firm (within the friction available)
    acc, brk = min(2.5, 0.4 * mu * G), min(6.0, 0.6 * mu * G)
    for i, (lo, hi) in enumerate(((10, 60), (30, 110), (20, 140))):
        out.append((f"accbrake{i}", M.accel_brake(lo, hi, acc, brk)))
    for level in levels:
        ay = level * mu * G
        tag = f"l{int(round(level * 100)):02d}"
        for kph in (50, 90):
            out.append((f"dlc{kph}_{tag}", M.lane_change(kph, swa(kph, ay), True, period_s=2.5)))
        out.append((f"slc65_{tag}", M.lane_change(65, swa(65, ay), False, 2.5)))
        for kph in (40, 100):
            out.append((f"step{kph}_{tag}", M.step_steer(kph, swa(kph, ay), 7.0)))
        freq = float(rng.choice([0.3, 0.5, 0.7]))
        out.append((f"sine60_{tag}", M.sine_steer(60, swa(60, ay), freq, 3)))
        out.append((f"slalom45_{tag}", M.slalom(45, swa(45, ay), 0.5, 3)))
    # moderate acceleration in turn: a gentle radius, stopped by the thesis's conditions
    out.append(("ait_gentle", M.acceleration_in_turn(swa(50, 0.3 * mu * G), 1.0, 10.0, 70.0)))
    return out


__all__ = ["FRICTIONS", "LibrarySpec", "library_runs", "swa_for_ay_deg"]
