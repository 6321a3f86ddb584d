"""Vehicle parameters: the eight numbers of the sidecar file, and everything the simulator derives from them.

A vehicle is known to users by the sidecar's eight numbers (mass, yaw inertia, effective wheel radius, a, b,
track, steering ratio, name). Every other parameter of the simulator is derived from those or defaulted here,
with the assumption written beside it, and can be overridden by a key of the same name in the sidecar's
``[simulator]`` table. ``Vehicle.assumptions()`` lists what was derived.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

G = 9.81  # m/s^2

# Pacejka, "Tire and Vehicle Dynamics" (3rd ed., 2012), Appendix 3: Magic Formula parameters of a
# 205/60R15 passenger-car tire. Cornering stiffness K_ya = PKY1 * Fz0 * sin(2 atan(Fz / (PKY2 * Fz0)))
# (load-dependent, peaks at Fz = PKY2 * Fz0); longitudinal slip stiffness K_xk = PKX1 * Fz at nominal load.
PKY1 = 21.92
PKY2 = 2.0127
PKX1 = 21.687
PACEJKA_FZ0_N = 4000.0  # that tire's nominal load; heavier cars get a larger tire (Fz0 = mean static load)

SIDECAR_FIELDS = (
    "mass_kg",
    "yaw_inertia_kgm2",
    "wheel_radius_m",
    "cg_to_front_m",
    "cg_to_rear_m",
    "track_m",
    "steering_ratio",
)

DRIVETRAINS = ("fwd", "rwd", "awd")


class VehicleError(ValueError):
    """A vehicle parameter is missing or impossible; ``field`` names it."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class Vehicle:
    """Rigid-body, suspension, tire and powertrain parameters of one vehicle (SI units).

    The first eight fields are the sidecar's; the rest default to ``None`` and are derived in
    ``__post_init__`` from the first eight (see the comment beside each rule).
    """

    name: str
    mass_kg: float
    yaw_inertia_kgm2: float
    wheel_radius_m: float  # R_e, effective rolling radius; also taken as the loaded radius
    cg_to_front_m: float  # a
    cg_to_rear_m: float  # b
    track_m: float  # T_w, same front and rear
    steering_ratio: float

    # --- derived or defaulted -------------------------------------------------------------
    cg_height_m: float | None = None  # static stability factor T_w / (2 h) = 1.35 (NHTSA cars 1.3-1.5)
    unsprung_mass_kg: float | None = None  # per corner: 2.5 % of the vehicle mass
    roll_inertia_kgm2: float | None = None  # sprung mass, radius of gyration 0.34 T_w
    pitch_inertia_kgm2: float | None = None  # sprung mass, 0.9 I_z
    wheel_inertia_kgm2: float | None = None  # spin inertia: 40 % of the unsprung mass at 0.8 R_e
    c_alpha_front_n_per_rad: float | None = None  # per tire at static load, Pacejka MF load curve
    c_alpha_rear_n_per_rad: float | None = None
    c_kappa_n: float | None = None  # longitudinal slip stiffness per tire, PKX1 * mean static load
    tire_nominal_load_n: float | None = None  # Fz0: max(4000 N, mean static wheel load), see PACEJKA_FZ0_N
    tire_vertical_stiffness_n_per_m: float = 220e3  # radial passenger-car tire
    tire_vertical_damping_ns_per_m: float = 400.0
    ride_frequency_front_hz: float = 1.3  # typical passenger-car ride frequencies
    ride_frequency_rear_hz: float = 1.5
    suspension_damping_ratio: float = 0.35
    roll_gradient_deg_per_g: float = 5.0  # anti-roll bars make up what the springs do not give
    roll_stiffness_front_share: float = 0.6  # front-heavy roll stiffness: mild understeer
    drivetrain: str = "rwd"
    drive_split_front: float | None = None  # share of drive torque on the front axle (awd)
    max_drive_accel_g: float = 0.6  # wheel-torque limit expressed as the launch acceleration it gives
    power_to_mass_w_per_kg: float = 80.0
    max_brake_decel_g: float = 1.2
    brake_split_front: float = 0.65
    rolling_resistance: float = 0.012
    drag_area_m2: float = 0.7  # C_d * A
    steer_rate_limit_rad_s: float | None = None  # road-wheel angle rate limit of the steering actuator
    mu: float | None = None  # road friction the car was calibrated on (``[simulator] mu``); None: not known

    def __post_init__(self) -> None:
        for f in SIDECAR_FIELDS:
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise VehicleError(f"vehicle field '{f}' must be a finite number, got {v!r}", f)
            if v <= 0:
                raise VehicleError(f"vehicle field '{f}' must be positive, got {v}", f)
        if self.steering_ratio <= 1.0:
            raise VehicleError(f"vehicle field 'steering_ratio' must be > 1, got {self.steering_ratio}",
                               "steering_ratio")
        if self.wheel_radius_m > 1.0:
            raise VehicleError(f"vehicle field 'wheel_radius_m' = {self.wheel_radius_m} m is not a car wheel",
                               "wheel_radius_m")
        if self.drivetrain not in DRIVETRAINS:
            raise VehicleError(f"vehicle field 'drivetrain' must be one of {DRIVETRAINS}, got "
                               f"{self.drivetrain!r}", "drivetrain")
        set_ = lambda k, v: object.__setattr__(self, k, float(v))
        m, L = self.mass_kg, self.wheelbase_m
        if self.cg_height_m is None:
            set_("cg_height_m", self.track_m / (2 * 1.35))
        if self.unsprung_mass_kg is None:
            set_("unsprung_mass_kg", 0.025 * m)
        m_s = self.sprung_mass_kg
        if self.roll_inertia_kgm2 is None:
            set_("roll_inertia_kgm2", m_s * (0.34 * self.track_m) ** 2)
        if self.pitch_inertia_kgm2 is None:
            set_("pitch_inertia_kgm2", 0.9 * self.yaw_inertia_kgm2)
        if self.wheel_inertia_kgm2 is None:
            set_("wheel_inertia_kgm2", 0.4 * self.unsprung_mass_kg * (0.8 * self.wheel_radius_m) ** 2)
        fz_f, fz_r = self.static_wheel_load_n
        if self.tire_nominal_load_n is None:
            set_("tire_nominal_load_n", max(PACEJKA_FZ0_N, 0.5 * (fz_f + fz_r)))
        if self.c_alpha_front_n_per_rad is None:
            set_("c_alpha_front_n_per_rad", cornering_stiffness(fz_f, self.tire_nominal_load_n))
        if self.c_alpha_rear_n_per_rad is None:
            set_("c_alpha_rear_n_per_rad", cornering_stiffness(fz_r, self.tire_nominal_load_n))
        if self.c_kappa_n is None:
            set_("c_kappa_n", PKX1 * self.tire_nominal_load_n)
        if self.drive_split_front is None:
            set_("drive_split_front", {"fwd": 1.0, "rwd": 0.0, "awd": 0.4}[self.drivetrain])
        checks = {
            "cg_height_m": self.cg_height_m, "unsprung_mass_kg": self.unsprung_mass_kg,
            "roll_inertia_kgm2": self.roll_inertia_kgm2, "pitch_inertia_kgm2": self.pitch_inertia_kgm2,
            "wheel_inertia_kgm2": self.wheel_inertia_kgm2,
            "c_alpha_front_n_per_rad": self.c_alpha_front_n_per_rad,
            "c_alpha_rear_n_per_rad": self.c_alpha_rear_n_per_rad, "c_kappa_n": self.c_kappa_n,
            "tire_vertical_stiffness_n_per_m": self.tire_vertical_stiffness_n_per_m,
            "ride_frequency_front_hz": self.ride_frequency_front_hz,
            "ride_frequency_rear_hz": self.ride_frequency_rear_hz,
            "max_drive_accel_g": self.max_drive_accel_g, "max_brake_decel_g": self.max_brake_decel_g,
            "power_to_mass_w_per_kg": self.power_to_mass_w_per_kg,
        }
        for k, v in checks.items():
            if not (math.isfinite(v) and v > 0):
                raise VehicleError(f"vehicle field '{k}' must be positive, got {v}", k)
        if self.mu is not None and not (math.isfinite(self.mu) and 0.0 < self.mu <= 2.0):
            raise VehicleError(f"vehicle field 'mu' (road friction) must lie in (0, 2], got {self.mu}", "mu")
        for k in ("drive_split_front", "brake_split_front", "roll_stiffness_front_share"):
            v = getattr(self, k)
            if not 0.0 <= v <= 1.0:
                raise VehicleError(f"vehicle field '{k}' must lie in [0, 1], got {v}", k)
        if m_s <= 0.5 * m:
            raise VehicleError("vehicle field 'unsprung_mass_kg' leaves less than half the mass sprung",
                               "unsprung_mass_kg")
        if self.chassis_yaw_inertia_kgm2 <= 0:
            raise VehicleError("vehicle field 'yaw_inertia_kgm2' is smaller than the unsprung masses' share",
                               "yaw_inertia_kgm2")
        if not 0.3 * L < self.cg_to_front_m < 0.8 * L:
            raise VehicleError(f"vehicle fields a={self.cg_to_front_m}, b={self.cg_to_rear_m}: CG outside "
                               "30-80 % of the wheelbase", "cg_to_front_m")

    # --- geometry and loads ---------------------------------------------------------------
    @property
    def wheelbase_m(self) -> float:
        return self.cg_to_front_m + self.cg_to_rear_m

    @property
    def sprung_mass_kg(self) -> float:
        return self.mass_kg - 4.0 * self.unsprung_mass_kg

    @property
    def static_wheel_load_n(self) -> tuple[float, float]:
        """Static normal load of one front and one rear tire (N)."""
        L = self.wheelbase_m
        return (0.5 * self.mass_kg * G * self.cg_to_rear_m / L, 0.5 * self.mass_kg * G * self.cg_to_front_m / L)

    @property
    def corner_positions_m(self) -> tuple[tuple[float, float], ...]:
        """(x, y) of the wheel centres relative to the CG, order FL, FR, RL, RR."""
        a, b, h = self.cg_to_front_m, self.cg_to_rear_m, 0.5 * self.track_m
        return ((a, h), (a, -h), (-b, h), (-b, -h))

    @property
    def chassis_yaw_inertia_kgm2(self) -> float:
        """Sprung-body I_z so that the whole vehicle (with unsprung point masses) has ``yaw_inertia_kgm2``."""
        return self.yaw_inertia_kgm2 - sum(self.unsprung_mass_kg * (x * x + y * y)
                                           for x, y in self.corner_positions_m)

    @property
    def axle_cornering_stiffness(self) -> tuple[float, float]:
        """C_alpha of the front and rear axle (two tires each) at static load (N/rad)."""
        return 2.0 * self.c_alpha_front_n_per_rad, 2.0 * self.c_alpha_rear_n_per_rad

    @property
    def understeer_gradient_rad_per_mps2(self) -> float:
        """K_us = m/L (b/C_f - a/C_r) of the linear bicycle model (rad per m/s^2)."""
        c_f, c_r = self.axle_cornering_stiffness
        return self.mass_kg / self.wheelbase_m * (self.cg_to_rear_m / c_f - self.cg_to_front_m / c_r)

    @property
    def suspension_stiffness_n_per_m(self) -> tuple[float, float]:
        """Corner spring rate front and rear from the ride frequency of the corner's sprung mass."""
        fz_f, fz_r = self.static_wheel_load_n
        ms_f = fz_f / G - self.unsprung_mass_kg
        ms_r = fz_r / G - self.unsprung_mass_kg
        return (ms_f * (2 * math.pi * self.ride_frequency_front_hz) ** 2,
                ms_r * (2 * math.pi * self.ride_frequency_rear_hz) ** 2)

    @property
    def suspension_damping_ns_per_m(self) -> tuple[float, float]:
        fz_f, fz_r = self.static_wheel_load_n
        k_f, k_r = self.suspension_stiffness_n_per_m
        z = self.suspension_damping_ratio
        return (2 * z * math.sqrt(k_f * (fz_f / G - self.unsprung_mass_kg)),
                2 * z * math.sqrt(k_r * (fz_r / G - self.unsprung_mass_kg)))

    @property
    def anti_roll_stiffness_n_per_m(self) -> tuple[float, float]:
        """Anti-roll bar rate per axle, as a force per metre of left-right travel difference.

        Total roll stiffness m_s g h / (roll gradient); springs give k T^2 / 2 per axle; the bars the rest,
        shared so that the front axle carries ``roll_stiffness_front_share`` of the total.
        """
        k_f, k_r = self.suspension_stiffness_n_per_m
        t2 = self.track_m ** 2
        total = self.sprung_mass_kg * G * self.cg_height_m / math.radians(self.roll_gradient_deg_per_g)
        need_f = self.roll_stiffness_front_share * total - k_f * t2 / 2
        need_r = (1 - self.roll_stiffness_front_share) * total - k_r * t2 / 2
        # a bar of rate k_bar (N per m of travel difference) gives roll stiffness k_bar * T^2
        return max(need_f, 0.0) / t2, max(need_r, 0.0) / t2

    @property
    def max_drive_torque_nm(self) -> float:
        """Total wheel torque limit of the powertrain (N m)."""
        return self.max_drive_accel_g * self.mass_kg * G * self.wheel_radius_m

    @property
    def max_power_w(self) -> float:
        return self.power_to_mass_w_per_kg * self.mass_kg

    @property
    def max_brake_torque_nm(self) -> float:
        return self.max_brake_decel_g * self.mass_kg * G * self.wheel_radius_m

    # --- construction ---------------------------------------------------------------------
    def replace(self, **changes: Any) -> Vehicle:
        """A copy with ``changes``; derived fields not named in ``changes`` are derived anew."""
        base = {f: getattr(self, f) for f in ("name",) + SIDECAR_FIELDS}
        return Vehicle.from_mapping({**base, **self._overrides, **changes})

    @property
    def _overrides(self) -> dict[str, Any]:
        return dict(self.__dict__.get("_explicit", {}))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> Vehicle:
        """Build from a sidecar-like mapping: the eight numbers plus optional simulator overrides."""
        for f in SIDECAR_FIELDS:
            if f not in data:
                raise VehicleError(f"vehicle field '{f}' is missing", f)
        known = {f.name for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {"name": str(data.get("name", "unnamed vehicle"))}
        for f in SIDECAR_FIELDS:
            v = data[f]
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise VehicleError(f"vehicle field '{f}' must be a number, got {v!r}", f)
            kwargs[f] = float(v)
        extra = {k: v for k, v in data.items() if k in known and k not in kwargs}
        kwargs.update(extra)
        vehicle = cls(**kwargs)
        object.__setattr__(vehicle, "_explicit", {k: v for k, v in extra.items()})
        return vehicle

    def sidecar(self) -> dict[str, Any]:
        """The sidecar's eight entries."""
        return {"name": self.name, **{f: getattr(self, f) for f in SIDECAR_FIELDS}}

    def assumptions(self) -> dict[str, float | str]:
        """Every derived or defaulted parameter with its value (what the simulator assumed)."""
        out: dict[str, float | str] = {}
        explicit = self._overrides
        for f in dataclasses.fields(self):
            if f.name in SIDECAR_FIELDS or f.name == "name" or f.name in explicit:
                continue
            if f.name == "mu" and self.mu is None:  # road friction: known from a calibration, never assumed
                continue
            out[f.name] = getattr(self, f.name)
        return out


def cornering_stiffness(fz, fz0):
    """Tire cornering stiffness C_alpha(F_z) in N/rad: Pacejka MF load curve, PKY1 Fz0 sin(2 atan(Fz/(PKY2 Fz0))).

    ``fz`` may be an array (N); vectorised with numpy when it is.
    """
    import numpy as np

    fz = np.maximum(fz, 0.0)
    out = PKY1 * fz0 * np.sin(2.0 * np.arctan(fz / (PKY2 * fz0)))
    return float(out) if np.ndim(out) == 0 else out


__all__ = ["DRIVETRAINS", "SIDECAR_FIELDS", "G", "Vehicle", "VehicleError", "cornering_stiffness"]
