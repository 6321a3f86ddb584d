"""Vehicle parameters: the eight numbers of the sidecar file, and everything the simulator derives from them.

A vehicle is known to users by the sidecar's eight numbers (mass, yaw inertia, effective wheel radius, a, b,
track, steering ratio, name). Every other parameter of the simulator is derived from those or defaulted here,
with the assumption written beside it, and can be overridden by a key of the same name in the sidecar's
``[simulator]`` table. ``Vehicle.assumptions()`` lists what was derived. Every ``[simulator]`` key has
physical bounds (``SIMULATOR_KEYS``); a value outside them, or a key the simulator does not know, is refused
with the key named (``VehicleError``), which every command reports as bad input (exit 2).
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
REFERENCE_POINTS = ("cg", "sprung_cg")


@dataclass(frozen=True)
class SimulatorKey:
    """A ``[simulator]`` key: unit, closed physical bounds (or the allowed words), and what it means."""

    unit: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] = ()
    optional: bool = False  # None allowed (the feature is off)
    meaning: str = ""


SIMULATOR_KEYS: dict[str, SimulatorKey] = {
    "cg_height_m": SimulatorKey("m", 0.15, 2.0, meaning="CG height of the whole car above the ground"),
    "unsprung_mass_kg": SimulatorKey("kg", 1.0, 400.0, meaning="unsprung mass per corner"),
    "roll_inertia_kgm2": SimulatorKey("kg m^2", 10.0, 2e5, meaning="sprung-mass roll inertia about its CG"),
    "pitch_inertia_kgm2": SimulatorKey("kg m^2", 50.0, 2e6, meaning="sprung-mass pitch inertia about its CG"),
    "wheel_inertia_kgm2": SimulatorKey("kg m^2", 0.05, 100.0, meaning="spin inertia of one wheel"),
    "c_alpha_front_n_per_rad": SimulatorKey("N/rad", 5e3, 1e6, meaning="cornering stiffness of one front tire "
                                                                      "at static load"),
    "c_alpha_rear_n_per_rad": SimulatorKey("N/rad", 5e3, 1e6, meaning="cornering stiffness of one rear tire "
                                                                     "at static load"),
    "c_kappa_n": SimulatorKey("N", 5e3, 2e6, meaning="longitudinal slip stiffness of one tire at Fz0"),
    "tire_nominal_load_n": SimulatorKey("N", 500.0, 1e5, meaning="Fz0, the tire's nominal load"),
    "c_alpha_peak_load_ratio": SimulatorKey("-", 0.5, 6.0, meaning="load at which a tire's cornering "
                                            "stiffness peaks, in units of Fz0 (Pacejka PKY2): the load "
                                            "sensitivity of C_alpha"),
    "friction_load_sensitivity": SimulatorKey("-", 0.0, 0.6, meaning="drop of a tire's friction per unit "
                                              "relative load above its static load: mu_tire = mu (1 - k "
                                              "(Fz / Fz_static - 1)) (Pacejka -PDY2/PDY1)"),
    "fiala_shape": SimulatorKey("-", 1.2, 6.0, meaning="exponent n of the brush curve F = mu Fz (1 - (1 - s)^n), "
                                "s = C |slip| / (n mu Fz); 3 is Fiala's, smaller rises more steeply to the "
                                "peak (closer to a Magic-Formula tire at 1-3 deg)"),
    "combined_slip_coupling": SimulatorKey("-", 0.0, 1.5, meaning="how much one direction's slip takes from "
                                           "the other's force below the limit: each curve at its own slip "
                                           "combined with c times the other's, the sum held to the friction "
                                           "circle; 1 is the brush model's isotropic combination, 0 two "
                                           "independent curves (a Magic-Formula tire's weak coupling at "
                                           "moderate slip), above 1 a stronger coupling"),
    "tire_vertical_stiffness_n_per_m": SimulatorKey("N/m", 2e4, 5e6, meaning="radial tire stiffness"),
    "tire_vertical_damping_ns_per_m": SimulatorKey("N s/m", 0.0, 2e4, meaning="radial tire damping"),
    "ride_frequency_front_hz": SimulatorKey("Hz", 0.5, 5.0, meaning="ride frequency of a front corner"),
    "ride_frequency_rear_hz": SimulatorKey("Hz", 0.5, 5.0, meaning="ride frequency of a rear corner"),
    "suspension_damping_ratio": SimulatorKey("-", 0.02, 2.0, meaning="damping ratio of the corner springs"),
    "roll_gradient_deg_per_g": SimulatorKey("deg/g", 0.5, 20.0, meaning="suspension roll per g of lateral "
                                            "acceleration (anti-roll bars make up what the springs lack)"),
    "roll_stiffness_front_share": SimulatorKey("-", 0.0, 1.0, meaning="front axle's share of roll stiffness"),
    "roll_centre_height_front_m": SimulatorKey("m", -0.3, 1.0, meaning="front roll-centre height above the "
                                               "ground; the sprung mass rolls about the axis through the two "
                                               "roll centres, where the lateral tire forces reach it"),
    "roll_centre_height_rear_m": SimulatorKey("m", -0.3, 1.0, meaning="rear roll-centre height above the ground"),
    "roll_steer_front": SimulatorKey("rad/rad", -0.3, 0.3, meaning="front wheels' steer per rad of body roll, "
                                     "positive toward the roll (the outside of the turn: roll understeer); "
                                     "also carries roll camber's thrust as an equivalent slip (C_gamma / "
                                     "C_alpha x camber per roll)"),
    "roll_steer_rear": SimulatorKey("rad/rad", -0.3, 0.3, meaning="rear wheels' steer per rad of body roll, "
                                    "positive toward the roll (roll oversteer at the rear)"),
    "reference_point": SimulatorKey("", choices=REFERENCE_POINTS, meaning="where vx, vy, ax, ay, yaw_rate are "
                                    "taken: 'cg' the whole car's CG, 'sprung_cg' the sprung mass's CG"),
    "steer_lag_s": SimulatorKey("s", 0.0, 0.2, meaning="time constant of the first-order lag by which the "
                                "road-wheel angle follows swa / steering_ratio (its delay on a ramp); 0: none"),
    "steer_rate_limit_rad_s": SimulatorKey("rad/s", 0.05, 50.0, optional=True, meaning="road-wheel angle rate "
                                           "limit of the steering actuator (absent: none)"),
    "drivetrain": SimulatorKey("", choices=DRIVETRAINS, meaning="driven axles"),
    "drive_split_front": SimulatorKey("-", 0.0, 1.0, meaning="share of drive torque on the front axle"),
    "max_drive_accel_g": SimulatorKey("g", 0.02, 3.0, meaning="wheel-torque limit as launch acceleration"),
    "power_to_mass_w_per_kg": SimulatorKey("W/kg", 2.0, 2000.0, meaning="power limit per kg"),
    "max_brake_decel_g": SimulatorKey("g", 0.05, 4.0, meaning="brake-torque limit as deceleration"),
    "brake_split_front": SimulatorKey("-", 0.0, 1.0, meaning="share of brake torque on the front axle"),
    "rolling_resistance": SimulatorKey("-", 0.0, 0.1, meaning="rolling-resistance coefficient"),
    "drag_area_m2": SimulatorKey("m^2", 0.0, 10.0, meaning="C_d A"),
    "mu": SimulatorKey("-", 0.05, 2.0, optional=True, meaning="road friction the car was calibrated on "
                       "(`velheal calibrate`; absent: not known)"),
}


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
    c_alpha_peak_load_ratio: float = PKY2  # C_alpha(F_z) peaks at this multiple of Fz0 (Pacejka's tire)
    friction_load_sensitivity: float = 0.0  # friction independent of load unless given
    fiala_shape: float = 3.0  # Fiala's brush curve
    combined_slip_coupling: float = 1.0  # the brush model's isotropic combination of slips
    tire_vertical_stiffness_n_per_m: float = 220e3  # radial passenger-car tire
    tire_vertical_damping_ns_per_m: float = 400.0
    ride_frequency_front_hz: float = 1.3  # typical passenger-car ride frequencies
    ride_frequency_rear_hz: float = 1.5
    suspension_damping_ratio: float = 0.35
    roll_gradient_deg_per_g: float = 5.0  # anti-roll bars make up what the springs do not give
    roll_stiffness_front_share: float = 0.6  # front-heavy roll stiffness: mild understeer
    roll_centre_height_front_m: float = 0.0  # ground level: the wheels slide vertically in the body
    roll_centre_height_rear_m: float = 0.0
    roll_steer_front: float = 0.0  # rad of steer per rad of roll (K&C roll steer); 0: the wheels keep heading
    roll_steer_rear: float = 0.0
    reference_point: str = "cg"  # the contract's reference point: the whole car's CG
    drivetrain: str = "rwd"
    drive_split_front: float | None = None  # share of drive torque on the front axle (awd)
    max_drive_accel_g: float = 0.6  # wheel-torque limit expressed as the launch acceleration it gives
    power_to_mass_w_per_kg: float = 80.0
    max_brake_decel_g: float = 1.2
    brake_split_front: float = 0.65
    rolling_resistance: float = 0.012
    drag_area_m2: float = 0.7  # C_d * A
    steer_rate_limit_rad_s: float | None = None  # road-wheel angle rate limit of the steering actuator
    steer_lag_s: float = 0.002  # the road wheels follow the logged swa within 2 ms
    mu: float | None = None  # road friction the car was calibrated on (``[simulator] mu``); None: not known

    def __post_init__(self) -> None:
        for k, key in SIMULATOR_KEYS.items():  # types first: derivations below do arithmetic on them
            v = getattr(self, k)
            if key.choices:
                _check_simulator_value(k, v)
            elif v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise VehicleError(f"[simulator] key '{k}' must be a number ({key.unit}), got {v!r}", k)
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
        given = {k for k in SIMULATOR_KEYS if getattr(self, k) is not None}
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
            set_("c_alpha_front_n_per_rad", cornering_stiffness(fz_f, self.tire_nominal_load_n,
                                                                self.c_alpha_peak_load_ratio))
        if self.c_alpha_rear_n_per_rad is None:
            set_("c_alpha_rear_n_per_rad", cornering_stiffness(fz_r, self.tire_nominal_load_n,
                                                               self.c_alpha_peak_load_ratio))
        if self.c_kappa_n is None:
            set_("c_kappa_n", PKX1 * self.tire_nominal_load_n)
        if self.drive_split_front is None:
            set_("drive_split_front", {"fwd": 1.0, "rwd": 0.0, "awd": 0.4}[self.drivetrain])
        for k in sorted(SIMULATOR_KEYS, key=lambda k: k not in given):  # a given value before what it derives
            _check_simulator_value(k, getattr(self, k))
        for k in ("roll_centre_height_front_m", "roll_centre_height_rear_m"):
            if getattr(self, k) >= self.cg_height_m - 0.05:
                raise VehicleError(f"vehicle field '{k}' = {getattr(self, k)} m: a roll centre must lie at "
                                   f"least 5 cm below the CG (cg_height_m = {self.cg_height_m:.3f} m)", k)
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

        Total roll stiffness m_s g (h - h_ra) / (roll gradient), h_ra the roll axis under the CG; springs give
        k T^2 / 2 per axle (wheel rates, about the roll centre); the bars the rest,
        shared so that the front axle carries ``roll_stiffness_front_share`` of the total.
        """
        k_f, k_r = self.suspension_stiffness_n_per_m
        t2 = self.track_m ** 2
        arm = self.cg_height_m - self.roll_axis_height_m  # roll moment arm of the sprung mass
        total = self.sprung_mass_kg * G * arm / math.radians(self.roll_gradient_deg_per_g)
        need_f = self.roll_stiffness_front_share * total - k_f * t2 / 2
        need_r = (1 - self.roll_stiffness_front_share) * total - k_r * t2 / 2
        # a bar of rate k_bar (N per m of travel difference) gives roll stiffness k_bar * T^2
        return max(need_f, 0.0) / t2, max(need_r, 0.0) / t2

    @property
    def roll_axis_height_m(self) -> float:
        """Height of the roll axis (through the front and rear roll centres) under the CG (m)."""
        a, b = self.cg_to_front_m, self.cg_to_rear_m
        return (b * self.roll_centre_height_front_m + a * self.roll_centre_height_rear_m) / (a + b)

    @property
    def suspension_axis_angle_rad(self) -> tuple[float, float]:
        """Inward lean theta of each corner's suspension slide, front and rear: tan theta = 2 h_rc / T_w.

        A wheel carrier that slides along (0, +-sin theta, cos theta) in the body (outward as it rises) has its
        instant centre at infinity across the slide, so the force it passes to the body acts along the line
        from the contact patch perpendicular to the slide: both lines of an axle meet at height h_rc on the
        centre line (Kennedy's theorem: the body rolls about that point).
        """
        half = 0.5 * self.track_m
        return (math.atan(self.roll_centre_height_front_m / half),
                math.atan(self.roll_centre_height_rear_m / half))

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
        for k in data:
            if k not in known:
                raise VehicleError(f"unknown [simulator] key '{k}'; known keys: {', '.join(SIMULATOR_KEYS)}", k)
        extra = {k: v for k, v in data.items() if k not in kwargs}
        kwargs.update(extra)
        vehicle = cls(**kwargs)
        object.__setattr__(vehicle, "_explicit", {k: v for k, v in extra.items()})
        return vehicle

    @classmethod
    def from_sidecar(cls, data: Mapping[str, Any]) -> Vehicle:
        """Build from a parsed sidecar: its top-level eight numbers and its ``[simulator]`` table.

        The one place where a sidecar becomes a vehicle: a ``[simulator]`` key that is unknown, misplaced (one
        of the eight numbers) or out of its bounds is refused with the key named (``VehicleError.field``).
        """
        sim = data.get("simulator", {})
        if not isinstance(sim, Mapping):
            raise VehicleError("[simulator] must be a table", "simulator")
        for k in sim:
            if k == "name" or k in SIDECAR_FIELDS:
                raise VehicleError(f"'{k}' is one of the sidecar's top-level fields, not a [simulator] key", k)
        top = {k: data[k] for k in ("name", *SIDECAR_FIELDS) if k in data}
        return cls.from_mapping({**top, **sim})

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


def _check_simulator_value(k: str, v: Any) -> None:
    key = SIMULATOR_KEYS[k]
    if v is None:
        if not key.optional:
            raise VehicleError(f"[simulator] key '{k}' is missing a value", k)
        return
    if key.choices:
        if v not in key.choices:
            raise VehicleError(f"[simulator] key '{k}' must be one of {key.choices}, got {v!r}", k)
        return
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise VehicleError(f"[simulator] key '{k}' must be a finite number ({key.unit}), got {v!r}", k)
    if not key.lo <= v <= key.hi:
        raise VehicleError(f"[simulator] key '{k}' = {v} {key.unit} is outside its physical bounds "
                           f"[{key.lo:g}, {key.hi:g}]", k)


def cornering_stiffness(fz, fz0, peak_load_ratio=PKY2):
    """Tire cornering stiffness C_alpha(F_z) in N/rad: Pacejka MF load curve, PKY1 Fz0 sin(2 atan(Fz/(PKY2 Fz0))).

    ``fz`` may be an array (N); vectorised with numpy when it is.
    """
    import numpy as np

    fz = np.maximum(fz, 0.0)
    out = PKY1 * fz0 * np.sin(2.0 * np.arctan(fz / (peak_load_ratio * fz0)))
    return float(out) if np.ndim(out) == 0 else out


__all__ = ["DRIVETRAINS", "REFERENCE_POINTS", "SIDECAR_FIELDS", "SIMULATOR_KEYS", "G", "SimulatorKey", "Vehicle",
           "VehicleError", "cornering_stiffness"]
