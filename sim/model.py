"""The MuJoCo vehicle, composed with dm_control's ``mjcf`` from parts and compiled once.

One vehicle is a chassis (sprung mass at the CG frame; attached to the arena by a free joint, so it rolls,
pitches and transfers load), four wheel carriers on slide joints (springs and dampers of the suspension; the
anti-roll bars act in the tire kernel), front carriers steered by a hinge whose angle the kernel imposes
(the logged road-wheel angle through a settable lag), and spinning wheels with inertia.

Roll centres: each slide leans inward by theta, tan theta = 2 h_rc / T_w (``Vehicle.suspension_axis_angle_rad``),
so that a rising wheel moves outward; the body then rolls about the axis through the front and rear roll
centres, and the lateral tire forces reach it there (h_rc = 0: vertical slides, the body rolls about the
ground). Spring, damper and bar rates along a slide are the wheel rates times cos^2 theta, so that the vertical
wheel rates do not depend on the roll-centre heights.

There is no MuJoCo contact: the tire kernel computes the normal load from a radial tire spring against the
ground plane z = 0 and the Fiala forces, and applies them at the contact patch. Many vehicles can share one
model (they do not interact); ``VehicleLayout`` holds the indices the kernel needs.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from velheal.models.vehicle import Vehicle

CORNERS = ("fl", "fr", "rl", "rr")
STEER_INERTIA_KGM2 = 0.6  # knuckle + wheel about the kingpin (armature of the steer hinge)
CARRIER_INERTIA_KGM2 = 0.5  # wheel carrier, each axis


def _mjcf():
    import os

    os.environ.setdefault("MUJOCO_GL", "disable")
    from dm_control import mjcf

    return mjcf


def unloaded_radius_m(vehicle: Vehicle) -> tuple[float, float]:
    """Free tire radius front/rear so that the static loaded radius equals R_e."""
    k = vehicle.tire_vertical_stiffness_n_per_m
    fz_f, fz_r = vehicle.static_wheel_load_n
    return vehicle.wheel_radius_m + fz_f / k, vehicle.wheel_radius_m + fz_r / k


@dataclass(frozen=True)
class PartParameters:
    """Every number of a vehicle that its MJCF part holds (:func:`vehicle_part` reads nothing else), in SI units
    as ``Vehicle`` gives them. The composed and compiled model is keyed on these, so that cars that differ only
    in what the step loop reads (tires, friction, steering, drive and brake limits: most of what a calibration
    varies) share one model instead of each being composed again (about 90 ms for a batch of eight)."""

    unsprung_mass_kg: float
    sprung_mass_kg: float
    cg_height_m: float
    wheel_radius_m: float
    corner_positions_m: tuple[tuple[float, float], ...]
    roll_inertia_kgm2: float
    pitch_inertia_kgm2: float
    chassis_yaw_inertia_kgm2: float
    wheelbase_m: float
    track_m: float
    cg_to_front_m: float
    cg_to_rear_m: float
    suspension_stiffness_n_per_m: tuple[float, float]
    suspension_damping_ns_per_m: tuple[float, float]
    static_wheel_load_n: tuple[float, float]
    suspension_axis_angle_rad: tuple[float, float]
    wheel_inertia_kgm2: float


def _frozen(value):
    return tuple(_frozen(x) for x in value) if isinstance(value, (tuple, list)) else value


def part_parameters(vehicle: Vehicle | PartParameters) -> PartParameters:
    """The numbers of ``vehicle`` that its MJCF part holds."""
    if isinstance(vehicle, PartParameters):
        return vehicle
    return PartParameters(**{f.name: _frozen(getattr(vehicle, f.name)) for f in dataclasses.fields(PartParameters)})


def vehicle_part(vehicle: Vehicle | PartParameters, model_name: str = "vehicle"):
    """The MJCF part of one vehicle (root body ``chassis``; attach it with a free joint)."""
    mjcf = _mjcf()
    root = mjcf.RootElement(model=model_name)
    v = part_parameters(vehicle)
    m_u = v.unsprung_mass_kg
    m_carrier, m_wheel = 0.6 * m_u, 0.4 * m_u
    h = v.cg_height_m
    r_e = v.wheel_radius_m
    # sprung-mass CoM placed so that the whole vehicle's CG is the chassis frame origin
    corners = v.corner_positions_m
    m_s = v.sprung_mass_kg
    com_x = -sum(m_u * x for x, _ in corners) / m_s
    com_z = -(4 * m_u * (r_e - h)) / m_s
    chassis = root.worldbody.add("body", name="chassis")
    chassis.add("inertial", pos=[com_x, 0, com_z], mass=m_s,
                diaginertia=[v.roll_inertia_kgm2, v.pitch_inertia_kgm2, v.chassis_yaw_inertia_kgm2])
    L = v.wheelbase_m
    chassis.add("geom", type="box", size=[0.5 * L + 0.4, 0.5 * v.track_m - 0.1, 0.25],
                pos=[0.5 * (v.cg_to_front_m - v.cg_to_rear_m), 0, 0.1], rgba=[0.2, 0.4, 0.8, 0.6])
    k_f, k_r = v.suspension_stiffness_n_per_m
    c_f, c_r = v.suspension_damping_ns_per_m
    fz_f, fz_r = v.static_wheel_load_n
    theta_f, theta_r = v.suspension_axis_angle_rad
    i_w = v.wheel_inertia_kgm2
    for name, (x, y) in zip(CORNERS, corners):
        front = name[0] == "f"
        k, c = (k_f, c_f) if front else (k_r, c_r)
        theta = theta_f if front else theta_r
        side = 1.0 if y > 0 else -1.0
        cos2 = math.cos(theta) ** 2
        # what the spring carries at rest, along the slide (the joint takes the component across it)
        spring_force = ((fz_f if front else fz_r) - m_u * 9.81) * math.cos(theta)
        carrier = chassis.add("body", name=f"carrier_{name}", pos=[x, y, r_e - h])
        carrier.add("inertial", pos=[0, 0, 0], mass=m_carrier, diaginertia=[CARRIER_INERTIA_KGM2] * 3)
        # q > 0: the carrier moves up (and out) relative to the chassis (compression); springref: the preload
        carrier.add("joint", name=f"susp_{name}", type="slide",
                    axis=[0, side * math.sin(theta), math.cos(theta)], stiffness=k * cos2,
                    springref=-spring_force / (k * cos2), damping=c * cos2)
        if front:
            carrier.add("joint", name=f"steer_{name}", type="hinge", axis=[0, 0, 1],
                        armature=STEER_INERTIA_KGM2)
        wheel = carrier.add("body", name=f"wheel_{name}")
        wheel.add("inertial", pos=[0, 0, 0], mass=m_wheel, diaginertia=[0.5 * i_w, i_w, 0.5 * i_w])
        wheel.add("joint", name=f"spin_{name}", type="hinge", axis=[0, 1, 0])
        wheel.add("geom", type="cylinder", size=[r_e, 0.1], euler=[90, 0, 0], rgba=[0.1, 0.1, 0.1, 1])
    return root


def arena(timestep_s: float, n_vehicles: int) -> object:
    mjcf = _mjcf()
    root = mjcf.RootElement(model="velheal_arena")
    root.option.timestep = timestep_s
    root.option.integrator = "Euler"
    root.option.flag.eulerdamp = "disable"  # the stiff wheel spin is made implicit in the kernel instead
    root.option.flag.contact = "disable"
    root.option.flag.constraint = "disable"
    root.compiler.inertiafromgeom = "false"
    root.worldbody.add("geom", type="plane", size=[0, 0, 1], rgba=[0.5, 0.5, 0.5, 1])
    return root


@dataclass(frozen=True)
class VehicleLayout:
    """Indices of each vehicle's bodies and dofs in the compiled model (arrays over vehicles x corners)."""

    chassis_body: np.ndarray  # (n_veh,)
    carrier_body: np.ndarray  # (n_veh, 4)
    wheel_body: np.ndarray  # (n_veh, 4)
    free_qpos: np.ndarray  # (n_veh,) address of the chassis free joint in qpos
    free_dof: np.ndarray  # (n_veh,)
    susp_dof: np.ndarray  # (n_veh, 4)
    susp_qpos: np.ndarray  # (n_veh, 4)
    steer_qpos: np.ndarray  # (n_veh, 4), -1 for rear corners
    spin_dof: np.ndarray  # (n_veh, 4)
    steer_dof: np.ndarray  # (n_veh, 4), -1 for rear corners
    qpos_range: np.ndarray  # (n_veh, 2) [start, end) in qpos
    dof_range: np.ndarray  # (n_veh, 2) [start, end) in qvel


def build(vehicles: list[Vehicle], timestep_s: float, spacing_m: float = 0.0):
    """One MuJoCo model holding ``vehicles``; returns (MjModel, fresh MjData, VehicleLayout).

    Vehicles do not interact (no contacts), so they all start at the origin by default: a vehicle's numbers
    are then the same to the last bit whatever its slot in a batch (``spacing_m`` > 0 lines them up for viewing).

    The model is composed with ``mjcf`` (one part per vehicle, attached under a free joint; its text kept on disk,
    ``_model``) and compiled once per set of vehicles and step (cached per process); the simulator steps it
    with the raw ``mujoco`` API, which never changes the model's fields, so the cached model is shared as it is.
    """
    import mujoco

    model, layout = _compiled(vehicles, timestep_s, spacing_m)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data, layout


def _free_joint(i: int) -> str:
    return f"v{i}/free/"  # the free joint of vehicle i's attachment frame, as mjcf names it


def compose(vehicles: tuple[Vehicle | PartParameters, ...], timestep_s: float, spacing_m: float):
    """The ``mjcf`` model holding ``vehicles`` (what ``build`` compiles, through its text)."""
    world = arena(timestep_s, len(vehicles))
    for i, v in enumerate(map(part_parameters, vehicles)):
        frame = world.attach(vehicle_part(v, model_name=f"v{i}"))
        frame.pos = [0.0, i * spacing_m, v.cg_height_m]
        name = frame.add("freejoint", name="free").full_identifier
        if name != _free_joint(i):
            raise RuntimeError(f"mjcf named vehicle {i}'s free joint {name!r}, not {_free_joint(i)!r}")
    if world.get_assets():
        raise RuntimeError("the vehicle model has assets: its MJCF text alone does not compile it")
    return world


def _model(parts: tuple[PartParameters, ...], timestep_s: float, spacing_m: float):
    """The compiled model, from the text of ``compose`` kept on disk (``models.diskcache``, beside numba's cache
    of the step loop): a new process compiles it in 3 ms instead of importing dm_control and composing it
    (0.1-0.2 s CPU for 1-8 vehicles, measured). Keyed by the sources of this module and of ``models.vehicle``
    (whose derived quantities the parts are built from), ``parts`` (the vehicles' :class:`PartParameters`, their
    repr), the step, the spacing and the mujoco version (dm-control's is left out: asking for it costs 30 ms, and
    another mjcf writes the same composition in other words at most)."""
    import mujoco

    from velheal.models import vehicle as vehicle_module
    from velheal.models.diskcache import cached, source

    key = [source(__file__), source(vehicle_module.__file__), repr(parts), repr(timestep_s), repr(spacing_m),
           mujoco.__version__]
    return cached("mjcf", key, lambda: compose(parts, timestep_s, spacing_m).to_xml_string(),
                  mujoco.MjModel.from_xml_string)


def _compiled(vehicles, timestep_s: float, spacing_m: float):
    """The compiled model and layout of ``vehicles`` (cars or their :class:`PartParameters`), per process."""
    return _compiled_parts(tuple(map(part_parameters, vehicles)), float(timestep_s), float(spacing_m))


@functools.lru_cache(maxsize=16)
def _compiled_parts(parts: tuple[PartParameters, ...], timestep_s: float, spacing_m: float):
    import os

    import mujoco

    os.environ.setdefault("MUJOCO_GL", "disable")
    model = _model(parts, timestep_s, spacing_m)
    free_names = [_free_joint(i) for i in range(len(parts))]
    n = len(parts)

    def body(i, name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"v{i}/{name}")

    def joint(i, name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"v{i}/{name}")

    free_j = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name) for name in free_names]
    if min(free_j) < 0:
        raise RuntimeError("free joint of an attached vehicle not found")
    layout = VehicleLayout(
        chassis_body=np.array([body(i, "chassis") for i in range(n)], dtype=np.int64),
        carrier_body=np.array([[body(i, f"carrier_{c}") for c in CORNERS] for i in range(n)], dtype=np.int64),
        wheel_body=np.array([[body(i, f"wheel_{c}") for c in CORNERS] for i in range(n)], dtype=np.int64),
        free_qpos=np.array([model.jnt_qposadr[j] for j in free_j], dtype=np.int64),
        free_dof=np.array([model.jnt_dofadr[j] for j in free_j], dtype=np.int64),
        susp_dof=np.array([[model.jnt_dofadr[joint(i, f"susp_{c}")] for c in CORNERS] for i in range(n)],
                          dtype=np.int64),
        susp_qpos=np.array([[model.jnt_qposadr[joint(i, f"susp_{c}")] for c in CORNERS] for i in range(n)],
                           dtype=np.int64),
        steer_qpos=np.array([[model.jnt_qposadr[joint(i, f"steer_{c}")] if c[0] == "f" else -1
                              for c in CORNERS] for i in range(n)], dtype=np.int64),
        spin_dof=np.array([[model.jnt_dofadr[joint(i, f"spin_{c}")] for c in CORNERS] for i in range(n)],
                          dtype=np.int64),
        steer_dof=np.array([[model.jnt_dofadr[joint(i, f"steer_{c}")] if c[0] == "f" else -1
                             for c in CORNERS] for i in range(n)], dtype=np.int64),
        qpos_range=np.zeros((n, 2), dtype=np.int64),
        dof_range=np.zeros((n, 2), dtype=np.int64),
    )
    # each vehicle's joints are contiguous (depth-first body order): free joint first
    for i in range(n):
        q0, d0 = layout.free_qpos[i], layout.free_dof[i]
        q1 = layout.free_qpos[i + 1] if i + 1 < n else model.nq
        d1 = layout.free_dof[i + 1] if i + 1 < n else model.nv
        layout.qpos_range[i] = (q0, q1)
        layout.dof_range[i] = (d0, d1)
    return model, layout


__all__ = ["CORNERS", "PartParameters", "VehicleLayout", "build", "compose", "part_parameters",
           "unloaded_radius_m", "vehicle_part"]
