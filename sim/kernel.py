"""The compiled per-step loop around MuJoCo, one function per part of the physics or the control.

The whole time loop runs inside one numba function (``run``) that calls ``mj_step1`` and ``mj_step2`` of the
MuJoCo library through ctypes. Between the two calls the state is current (positions and velocities of this
step), so tire forces use fresh kinematics (FIELD-NOTES: forces written between two plain ``mj_step`` calls
lag a step). Per vehicle and step, in this order:

  ``_steering``         road-wheel angle imposed on the steer hinges (before ``mj_step1``): the rate-limited
                        command through a first-order lag of settable time constant
  ``_chassis_motion``   heading, velocity and yaw rate at the reference point (``P_REF``)
  ``_stop_code``        the stop conditions on that state (thesis 6.4.1; non-finite always)
  ``_speed_driver``     feed-forward + PID speed controller with anti-windup -> drive / brake torque
  ``_corner``           one tire: normal load, slips, brush forces, drive / brake / TC / ABS, implicit spin
  ``_push``             a force on a corner's chain or the chassis as generalised forces of its joints (J^T F)
  ``_anti_roll_bars``   bar forces on the suspension travel difference
  ``_drag``             aerodynamic drag at the CG
  ``_gravity_tilt``     road bank and grade: gravity tilted in the heading frame (tilted roads only)
  ``_record_state`` / ``_record_accelerometer``   the 40 Hz samples

The stiff wheel-spin mode is integrated implicitly here (backward Euler linearised with the tire's
d(torque)/d(omega) and the brake and rolling-resistance slopes near standstill), by scaling the wheel's net
torque; MuJoCo's own implicit damping (a second factorisation per
step) is switched off, which halves the cost.

The helpers are inlined into ``run`` (numba ``inline="always"``): split for reading, one loop when compiled
(calls with the two named tuples below cost a third of the speed otherwise). Floating-point errors follow numpy
(``error_model="numpy"``: a division by zero gives inf or nan, which the non-finite stop records as a failed
run, instead of an exception that would end the whole batch; it also drops a zero test per division). The loop
allocates nothing and is compiled without numba's reference counting (``_nrt=False``): every array it touches is
borrowed from the caller, and the atomic increments and decrements numba emits for each array taken out of a
named tuple or sliced took 8-10 % of a sweep's CPU time (perf; the same bits either way).

Arguments are grouped in two named tuples: ``MjArrays`` (views of MuJoCo's ``mjData``) and ``Batch`` (the
vehicles' indices, parameters, state, inputs and output), with these layouts (n_veh vehicles, 4 corners FL, FR,
RL, RR):
  idx  (n_veh, NI) int64   body/dof indices, see I_* below
  vp   (n_veh, NP) float64 vehicle and driver parameters, see P_*
  vs   (n_veh, NS) float64 controller and run state, see S_*
  inp  (n_veh, n_in, NIN)  inputs at the input rate: swa, vx target, its derivative, mu per corner, road bank
                           and grade (rad)
  out  (n_veh, n_out, NCH) 40 Hz samples, see C_* (and ``CHANNELS``)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import llvmlite.binding as llvm
import mujoco
import numba
import numpy as np
from velheal.jitcache import load_without_refresh
from velheal.models.tire import FIALA_SHAPE, V_REG_MPS

from .mujoco_library import mujoco_library
from .runs import CHANNELS

# mj_step1 / mj_step2 are called from compiled code as external symbols of the MuJoCo library the Python
# bindings loaded; declared (not ctypes objects) so that numba can cache the compiled loop on disk.
llvm.load_library_permanently(mujoco_library())
_STEP_SIG = numba.types.void(numba.types.uintp, numba.types.uintp)
_mj_step1 = numba.types.ExternalFunction("mj_step1", _STEP_SIG)
_mj_step2 = numba.types.ExternalFunction("mj_step2", _STEP_SIG)

# --- index columns -------------------------------------------------------------------------
I_CHASSIS, I_ROOT, I_FREE_QPOS, I_FREE_DOF = 0, 1, 2, 3
I_CARRIER, I_WHEEL, I_SUSP_DOF, I_SUSP_QPOS, I_SPIN_DOF, I_STEER_DOF, I_STEER_QPOS = 4, 8, 12, 16, 20, 24, 28
I_QPOS0, I_QPOS1, I_DOF0, I_DOF1 = 32, 33, 34, 35
I_SUSP_JNT, I_STEER_JNT = 36, 40  # joint ids (MuJoCo's xaxis, xanchor rows) of the slides and steer hinges
NI = 44

# --- parameter columns ---------------------------------------------------------------------
(P_MASS, P_RE, P_SR, P_KT, P_CT, P_R0F, P_R0R, P_CAF, P_CAR, P_FZF, P_FZR, P_FZ0, P_CK, P_ARBF, P_ARBR,
 P_TDRIVE, P_POWER, P_TBRAKE, P_DSPLIT, P_BSPLIT, P_FRR, P_CDA, P_STEER_RATE, P_KP, P_KI, P_KD, P_TC, P_ABS,
 P_STOP_VX, P_STOP_VY, P_STOP_R, P_STOP_FZ, P_END_T, P_IW, P_SLIP_ON, P_SLIP_BAND, P_PKY2, P_MU_LOAD,
 P_SHAPE, P_REF, P_STEER_LAG, P_TILT, P_M_CHASSIS, P_M_CARRIER, P_M_WHEEL, P_ROLL_STEER_F,
 P_ROLL_STEER_R, P_COUPLING) = range(48)
NP = 48  # P_TILT: 1.0 when the road has a bank or grade; P_M_*: body masses (the tilt's force per body)
REF_CG, REF_SPRUNG_CG = 0.0, 1.0  # values of P_REF

# --- state columns -------------------------------------------------------------------------
(S_INT, S_DELTA, S_STOPPED, S_STOP_T, S_STOP_CODE, S_NOUT, S_SAT, S_PREV_E, S_DERIV, S_STEER, S_W0, S_W1,
 S_W2, S_RECORDED) = range(14)
NS = 14  # S_W*: the chassis's local angular velocity at a sample, kept across mj_step2 for the accelerometer;
# S_RECORDED: 1.0 when the vehicle recorded a sample in this step (its accelerometer is read after mj_step2)
D_FILTER_S = 0.05  # time constant of the PID's derivative filter

# --- input columns -------------------------------------------------------------------------
IN_SWA, IN_VX, IN_DVX, IN_MU, IN_BANK, IN_GRADE = 0, 1, 2, 3, 7, 8
NIN = 9

STOP_NONE, STOP_VX, STOP_VY, STOP_R, STOP_FZ, STOP_DIVERGED, STOP_END, STOP_SPIN = 0, 1, 2, 3, 4, 5, 6, 7
STOP_REASONS = {STOP_NONE: "", STOP_VX: "vx_max", STOP_VY: "vy_max", STOP_R: "yaw_rate_max",
                STOP_FZ: "wheel_lift", STOP_DIVERGED: "non_finite", STOP_END: "end", STOP_SPIN: "wheel_spin"}
# Always on, like the non-finite check: a wheel spun up beyond what a logged test may hold (CONTRACT: 100 m/s)
WHEEL_SPEED_LIMIT_MPS = 95.0

NCH = len(CHANNELS)
C = {name: i for i, name in enumerate(CHANNELS)}
C_ALPHA, C_KAPPA, C_FZ, C_FX, C_FY, C_MU = C["alpha_fl"], C["kappa_fl"], C["fz_fl"], C["fx_fl"], C["fy_fl"], C["mu_fl"]
C_T, C_SWA, C_OMEGA, C_AX, C_AY, C_R, C_VX, C_VY = (C["t"], C["swa"], C["omega_fl"], C["ax"], C["ay"],
                                                    C["yaw_rate"], C["vx"], C["vy"])
C_BETA, C_DELTA, C_X, C_Y, C_PSI, C_ROLL, C_PITCH = (C["beta"], C["delta"], C["x"], C["y"], C["psi"], C["roll"],
                                                     C["pitch"])
C_VXT, C_TD, C_TB = C["vx_target"], C["drive_torque"], C["brake_torque"]

OMEGA_EPS = 0.5  # rad/s: brake and rolling-resistance torques are linear below this spin rate
RHO_AIR = 1.2  # kg/m^3
TC_CAPACITY = 0.95  # TC/ABS cap the wheel torque at this share of the longitudinal force the tire has left
MU_LOAD_FLOOR = 0.1  # a load-sensitive tire keeps at least this share of the road friction
G = 9.81


class MjArrays(NamedTuple):
    """Views of ``mjData`` the loop reads and writes (world frame unless said)."""

    xpos: np.ndarray  # (nbody, 3) body frame origins
    xmat: np.ndarray  # (nbody, 9) body orientations, row-major
    xipos: np.ndarray  # (nbody, 3) body centres of mass
    cvel: np.ndarray  # (nbody, 6) [omega, v] at the subtree CoM of the body's root
    subtree_com: np.ndarray  # (nbody, 3)
    qpos: np.ndarray  # (nq,)
    qvel: np.ndarray  # (nv,)
    qacc: np.ndarray  # (nv,) accelerations of the step just taken (after mj_step2)
    xaxis: np.ndarray  # (njnt, 3) joint axes
    xanchor: np.ndarray  # (njnt, 3) joint anchors
    qfrc: np.ndarray  # (nv,) applied generalised forces (the only force input: xfrc_applied stays zero)


class Batch(NamedTuple):
    """The vehicles of one compiled model: see the module text for the layouts."""

    body_range: np.ndarray  # (n_veh, 2) [first, last) body of each vehicle
    idx: np.ndarray
    vp: np.ndarray
    vs: np.ndarray
    inp: np.ndarray
    out: np.ndarray
    freeze_qpos: np.ndarray  # (nq,) where a stopped vehicle is held
    start: np.ndarray  # (n_veh,) int64 global step at which each slot's run started (its local step 0)
    n_steps: np.ndarray  # (n_veh,) int64 steps of each slot's run (its loop ends there, as a run alone)


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _interp(inp, v, col, t, dt_in):
    n = inp.shape[1]
    x = t / dt_in
    i = int(math.floor(x))
    if i >= n - 1:
        return inp[v, n - 1, col]
    if i < 0:
        return inp[v, 0, col]
    f = x - i
    return inp[v, i, col] * (1.0 - f) + inp[v, i + 1, col] * f


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _load_curve(fz, fz0, pky2):
    """C_alpha(F_z) up to its scale: sin(2 atan(x)), x = F_z / (PKY2 Fz0) (Pacejka's MF load curve), written as
    the identity 2 x / (1 + x^2): two of the step's transcendental calls per tire fewer."""
    x = max(fz, 0.0) / (pky2 * fz0)
    return 2.0 * x / (1.0 + x * x)


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _tire_mu(mu, fz, fz_static, k):
    """Load-sensitive friction of a tire (models.tire.load_sensitive_mu)."""
    if k == 0.0:
        return mu
    m = mu * (1.0 - k * (fz / fz_static - 1.0))
    return min(max(m, MU_LOAD_FLOOR * mu), (1.0 + k) * mu)


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _brush(s, shape):
    """The brush curve at normalised slip s > 0: magnitude over mu F_z, 1 - (1 - s)^n, and its slope factor
    (1 - s)^(n - 1), s clipped at 1."""
    sc = min(s, 1.0)
    if shape == FIALA_SHAPE:
        return 3.0 * sc - 3.0 * sc * sc + sc * sc * sc, (1.0 - sc) * (1.0 - sc)
    return 1.0 - (1.0 - sc) ** shape, (1.0 - sc) ** (shape - 1.0)


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _fiala(kappa, tan_alpha, fz, mu, c_kappa, c_alpha, shape=FIALA_SHAPE, coupling=1.0):
    """Combined-slip brush forces (models.tire.fiala_combined) and the slope factor (1 - s)^(n - 1).

    The slope factor is d|F| / d(C slip) at the normalised slip s: the wheel-spin mode's implicit step uses it.
    ``coupling`` c < 1: each direction's curve at its own slip combined with c times the other's, the sum held
    to the friction circle (the slope then at the longitudinal one).
    """
    cap = mu * fz
    if cap <= 0.0:
        return 0.0, 0.0, 0.0
    inv = 1.0 / (shape * cap)
    sx = c_kappa * kappa * inv
    sy = c_alpha * tan_alpha * inv
    if coupling != 1.0:
        s_lon = math.sqrt(sx * sx + (coupling * sy) ** 2)
        s_lat = math.sqrt((coupling * sx) ** 2 + sy * sy)
        fx, fy, slope = 0.0, 0.0, 1.0
        if s_lon > 0.0:
            m, slope = _brush(s_lon, shape)
            fx = cap * m / s_lon * sx
        if s_lat > 0.0:
            fy = -cap * _brush(s_lat, shape)[0] / s_lat * sy
        f = math.sqrt(fx * fx + fy * fy)
        if f > cap:
            k = cap / f
            return fx * k, fy * k, slope * k
        return fx, fy, slope
    s = math.sqrt(sx * sx + sy * sy)
    if s <= 0.0:
        return 0.0, 0.0, 1.0
    sc = min(s, 1.0)
    if shape == FIALA_SHAPE:
        mag = cap * (3.0 * sc - 3.0 * sc * sc + sc * sc * sc)
        slope = (1.0 - sc) * (1.0 - sc)
    else:
        mag = cap * (1.0 - (1.0 - sc) ** shape)
        slope = (1.0 - sc) ** (shape - 1.0)
    scale = mag / s
    return scale * sx, -scale * sy, slope


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _freeze(mj, b, v):
    """Hold a stopped vehicle where it stopped: positions back to ``freeze_qpos``, no motion, no forces."""
    idx = b.idx
    for q in range(idx[v, I_QPOS0], idx[v, I_QPOS1]):
        mj.qpos[q] = b.freeze_qpos[q]
    for d in range(idx[v, I_DOF0], idx[v, I_DOF1]):
        mj.qvel[d] = 0.0
        mj.qfrc[d] = 0.0


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _hinge_torque(mj, j, px, py, pz, fx, fy, fz):
    """Generalised force of hinge joint ``j`` from a force (fx, fy, fz) at the world point p: its axis dotted
    with the force's moment about its anchor, a . ((p - x_j) x F)."""
    rx = px - mj.xanchor[j, 0]
    ry = py - mj.xanchor[j, 1]
    rz = pz - mj.xanchor[j, 2]
    return (mj.xaxis[j, 0] * (ry * fz - rz * fy) + mj.xaxis[j, 1] * (rz * fx - rx * fz)
            + mj.xaxis[j, 2] * (rx * fy - ry * fx))


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _push(mj, b, v, c, px, py, pz, fx, fy, fz):
    """J^T F: a world force (fx, fy, fz) at the world point p, acting on corner ``c``'s carrier (or on its wheel,
    less the spin hinge, which the caller handles; ``c`` < 0: on the chassis), added to the generalised forces of
    the joints between that body and the world: the corner's steer hinge (front) and slide, a . F, and the
    chassis's free joint, F (world frame) and R^T ((p - x_chassis) x F) (its rotational dofs are body-local).

    The same forces as MuJoCo's ``xfrc_applied`` (``mj_xfrcAccumulate``), which computes each body's Jacobian
    in general form: 27 % of MuJoCo's time per step in a sweep (perf), here a few dozen flops."""
    idx = b.idx
    if c >= 0:
        if c < 2:
            j = idx[v, I_STEER_JNT + c]
            mj.qfrc[idx[v, I_STEER_DOF + c]] += _hinge_torque(mj, j, px, py, pz, fx, fy, fz)
        j = idx[v, I_SUSP_JNT + c]
        mj.qfrc[idx[v, I_SUSP_DOF + c]] += mj.xaxis[j, 0] * fx + mj.xaxis[j, 1] * fy + mj.xaxis[j, 2] * fz
    cb = idx[v, I_CHASSIS]
    fd = idx[v, I_FREE_DOF]
    rx = px - mj.xpos[cb, 0]
    ry = py - mj.xpos[cb, 1]
    rz = pz - mj.xpos[cb, 2]
    t0, t1, t2 = ry * fz - rz * fy, rz * fx - rx * fz, rx * fy - ry * fx
    xm = mj.xmat
    mj.qfrc[fd] += fx
    mj.qfrc[fd + 1] += fy
    mj.qfrc[fd + 2] += fz
    mj.qfrc[fd + 3] += xm[cb, 0] * t0 + xm[cb, 3] * t1 + xm[cb, 6] * t2
    mj.qfrc[fd + 4] += xm[cb, 1] * t0 + xm[cb, 4] * t1 + xm[cb, 7] * t2
    mj.qfrc[fd + 5] += xm[cb, 2] * t0 + xm[cb, 5] * t1 + xm[cb, 8] * t2


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _chassis_motion(mj, b, v):
    """Heading psi and, in the heading (yaw-only) frame, vx, vy of the reference point and the yaw rate r.

    Also the world velocity (vwx, vwy) of the point: drag and the speed controller use it. ``P_REF`` picks the
    point: the chassis frame origin (the whole car's CG at rest) or the sprung mass's CoM, moved there as a
    point of the rigid chassis, v_P = v_O + omega x (x_P - x_O).
    """
    cb = b.idx[v, I_CHASSIS]
    fd = b.idx[v, I_FREE_DOF]
    xm = mj.xmat
    psi = math.atan2(xm[cb, 3], xm[cb, 0])
    cps, sps = math.cos(psi), math.sin(psi)
    wl0, wl1, wl2 = mj.qvel[fd + 3], mj.qvel[fd + 4], mj.qvel[fd + 5]
    r = xm[cb, 6] * wl0 + xm[cb, 7] * wl1 + xm[cb, 8] * wl2
    vwx, vwy = mj.qvel[fd], mj.qvel[fd + 1]
    if b.vp[v, P_REF] == REF_SPRUNG_CG:
        ww0 = xm[cb, 0] * wl0 + xm[cb, 1] * wl1 + xm[cb, 2] * wl2
        ww1 = xm[cb, 3] * wl0 + xm[cb, 4] * wl1 + xm[cb, 5] * wl2
        dx = mj.xipos[cb, 0] - mj.xpos[cb, 0]
        dy = mj.xipos[cb, 1] - mj.xpos[cb, 1]
        dz = mj.xipos[cb, 2] - mj.xpos[cb, 2]
        vwx += ww1 * dz - r * dy
        vwy += r * dx - ww0 * dz
    vx = cps * vwx + sps * vwy
    vy = -sps * vwx + cps * vwy
    return psi, vx, vy, r, vwx, vwy


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _stop_code(mj, b, v, t, vx, vy, r, full_scan):
    """Which stop condition the current state meets (STOP_NONE if none).

    The full state scan runs at the 40 Hz ticks (a NaN between ticks also trips MuJoCo's own check, which the
    caller sees as a reset and answers by re-running the batch one by one).
    """
    idx, vp = b.idx, b.vp
    cb = idx[v, I_CHASSIS]
    finite = math.isfinite(vx) and math.isfinite(vy) and math.isfinite(r)
    if full_scan:
        for q in range(idx[v, I_QPOS0], idx[v, I_QPOS1]):
            if not math.isfinite(mj.qpos[q]):
                finite = False
        for d in range(idx[v, I_DOF0], idx[v, I_DOF1]):
            if not math.isfinite(mj.qvel[d]) or abs(mj.qvel[d]) > 1e4:
                finite = False
    z = mj.xpos[cb, 2]
    if not finite or z < 0.0 or z > 5.0 or mj.xmat[cb, 8] < 0.3:
        return STOP_DIVERGED
    if vx > vp[v, P_STOP_VX]:
        return STOP_VX
    if abs(vy) > vp[v, P_STOP_VY]:
        return STOP_VY
    if abs(r) > vp[v, P_STOP_R]:
        return STOP_R
    if t >= vp[v, P_END_T]:
        return STOP_END
    for c in range(4):
        if abs(mj.qvel[idx[v, I_SPIN_DOF + c]]) * vp[v, P_RE] > WHEEL_SPEED_LIMIT_MPS:
            return STOP_SPIN
    return STOP_NONE


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _stop(mj, b, v, t, code):
    """End vehicle ``v``'s run at ``t`` with ``code`` and freeze it (where it is, unless it diverged)."""
    b.vs[v, S_STOPPED] = 1.0
    b.vs[v, S_STOP_T] = t
    b.vs[v, S_STOP_CODE] = code
    if code != STOP_DIVERGED:
        for q in range(b.idx[v, I_QPOS0], b.idx[v, I_QPOS1]):
            b.freeze_qpos[q] = mj.qpos[q]
    _freeze(mj, b, v)


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _steering(mj, b, v, t, dt, dt_in):
    """Impose the road-wheel angle of time ``t`` on the steer hinges (before ``mj_step1``, kinematically).

    Command delta_c = swa / steering ratio, optionally rate limited (state S_DELTA); the wheels follow it
    through a first-order lag of time constant tau = ``P_STEER_LAG`` (state S_STEER), tau delta' = delta_c -
    delta, stepped exactly for a command linear over the step (first-order hold), so that on a ramp the wheels
    trail the command by exactly tau at any step; tau = 0 imposes the command itself. The hinges get that
    angle and its rate; their own dynamics never act (the steering actuator is taken as stiff).
    """
    vp, vs, idx = b.vp, b.vs, b.idx
    cmd_prev = vs[v, S_DELTA]
    cmd = _interp(b.inp, v, IN_SWA, t, dt_in) / vp[v, P_SR]
    rate = vp[v, P_STEER_RATE]
    if rate > 0.0:
        step_max = rate * dt
        cmd = cmd_prev + min(max(cmd - cmd_prev, -step_max), step_max)
    vs[v, S_DELTA] = cmd
    tau = vp[v, P_STEER_LAG]
    if tau > 0.0:
        a = math.exp(-dt / tau)
        delta = a * vs[v, S_STEER] + (1.0 - a) * cmd_prev + (cmd - cmd_prev) * (1.0 - tau * (1.0 - a) / dt)
        delta_rate = (cmd - delta) / tau
    else:
        delta = cmd
        delta_rate = (cmd - cmd_prev) / dt
    vs[v, S_STEER] = delta
    for c in range(2):
        mj.qpos[idx[v, I_STEER_QPOS + c]] = delta
        mj.qvel[idx[v, I_STEER_DOF + c]] = delta_rate


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _speed_driver(b, v, t, dt, dt_in, first, vx, speed):
    """Feed-forward + PID on the speed error -> total drive and brake torque (N m) within their limits.

    Returns (t_drive, t_brake, f_drag, vx_target). Anti-windup: the integral is held while the torque limit, or
    in the previous step traction control / ABS (state S_SAT), kept the demanded torque from the wheels.
    """
    vp, vs = b.vp, b.vs
    m = vp[v, P_MASS]
    r_e = vp[v, P_RE]
    vx_t = _interp(b.inp, v, IN_VX, t, dt_in)
    dvx_t = _interp(b.inp, v, IN_DVX, t, dt_in)
    f_drag = 0.5 * RHO_AIR * vp[v, P_CDA] * speed * speed
    a_ff = dvx_t + (f_drag + vp[v, P_FRR] * m * G * math.tanh(vx / 0.5)) / m
    e = vx_t - vx
    if not first:
        vs[v, S_DERIV] += (dt / (D_FILTER_S + dt)) * ((e - vs[v, S_PREV_E]) / dt - vs[v, S_DERIV])
    vs[v, S_PREV_E] = e
    a_cmd = a_ff + vp[v, P_KP] * e + vp[v, P_KI] * vs[v, S_INT] + vp[v, P_KD] * vs[v, S_DERIV]
    t_total = (m * r_e + 4.0 * vp[v, P_IW] / r_e) * a_cmd
    t_drive = 0.0
    t_brake = 0.0
    saturated = 0.0
    if t_total >= 0.0:
        lim = min(vp[v, P_TDRIVE], vp[v, P_POWER] * r_e / max(vx, 1.0))
        t_drive = t_total
        if t_drive > lim:
            t_drive = lim
            saturated = 1.0
    else:
        t_brake = -t_total
        if t_brake > vp[v, P_TBRAKE]:
            t_brake = vp[v, P_TBRAKE]
            saturated = -1.0
    if saturated == 0.0:
        saturated = vs[v, S_SAT]
    if not (saturated > 0.0 and e > 0.0) and not (saturated < 0.0 and e < 0.0):
        vs[v, S_INT] += e * dt
    return t_drive, t_brake, f_drag, vx_t


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _corner(mj, b, v, c, t, dt, dt_in, t_drive, t_brake, record, row):
    """One tire: normal load, slips, brush forces applied at the contact patch, and the wheel's spin torque.

    Returns the tire force in world x, y (N), the normal load (N) and the drive and brake torque the wheel got
    (N m) after traction control / ABS.
    """
    idx, vp = b.idx, b.vp
    front = c < 2
    r_e = vp[v, P_RE]
    wb = idx[v, I_WHEEL + c]
    crb = idx[v, I_CARRIER + c]
    sc_i = idx[v, I_ROOT]
    px, py, pz = mj.xpos[wb, 0], mj.xpos[wb, 1], mj.xpos[wb, 2]
    ax_, ay_, az_ = mj.xmat[wb, 1], mj.xmat[wb, 4], mj.xmat[wb, 7]  # spin axis (wheel y) in world
    nrm = math.sqrt(ax_ * ax_ + ay_ * ay_)
    fwx, fwy = ay_ / nrm, -ax_ / nrm  # heading of the wheel in the ground plane
    eps = vp[v, P_ROLL_STEER_F] if front else vp[v, P_ROLL_STEER_R]
    if eps != 0.0:  # roll steer: the heading turns by -eps phi (yaw sense), toward the roll for eps > 0
        phi = math.asin(max(-1.0, min(1.0, mj.xmat[idx[v, I_CHASSIS], 7])))
        cr_, sr_ = math.cos(eps * phi), math.sin(eps * phi)
        fwx, fwy = cr_ * fwx + sr_ * fwy, -sr_ * fwx + cr_ * fwy
    ltx, lty = -fwy, fwx
    # velocity of the carrier at the contact patch (cvel: [omega, v] at the tree's CoM)
    w0, w1, w2 = mj.cvel[crb, 0], mj.cvel[crb, 1], mj.cvel[crb, 2]
    u0, u1, u2 = mj.cvel[crb, 3], mj.cvel[crb, 4], mj.cvel[crb, 5]
    rx = px - mj.subtree_com[sc_i, 0]
    ry = py - mj.subtree_com[sc_i, 1]
    rz = -mj.subtree_com[sc_i, 2]
    vcx = u0 + w1 * rz - w2 * ry
    vcy = u1 + w2 * rx - w0 * rz
    vzc = u2 + w0 * ry - w1 * rx  # vertical velocity of the wheel centre
    vxc = vcx * fwx + vcy * fwy
    vyc = vcx * ltx + vcy * lty
    # normal load: radial tire spring and damper against the ground plane
    pen = (vp[v, P_R0F] if front else vp[v, P_R0R]) - pz
    fz = 0.0
    if pen > 0.0:
        fz = max(vp[v, P_KT] * pen - vp[v, P_CT] * vzc, 0.0)
    sd = idx[v, I_SPIN_DOF + c]
    omega = mj.qvel[sd]
    den = max(abs(vxc), V_REG_MPS)
    kappa = (r_e * omega - vxc) / den
    tan_a = vyc / den
    fz0 = vp[v, P_FZ0]
    fz_s = vp[v, P_FZF] if front else vp[v, P_FZR]
    pky2 = vp[v, P_PKY2]
    c_a = (vp[v, P_CAF] if front else vp[v, P_CAR]) * _load_curve(fz, fz0, pky2) / _load_curve(fz_s, fz0, pky2)
    c_k = vp[v, P_CK] * fz / fz0
    mu_road = _interp(b.inp, v, IN_MU + c, t, dt_in)
    mu = _tire_mu(mu_road, fz, fz_s, vp[v, P_MU_LOAD])
    shape = vp[v, P_SHAPE]
    fx, fy, slope = _fiala(kappa, tan_a, fz, mu, c_k, c_a, shape, vp[v, P_COUPLING])
    fwx_w = fx * fwx + fy * ltx
    fwy_w = fx * fwy + fy * lty
    # the force at the contact patch (px, py, 0) on the joints above the wheel; the spin hinge's share below
    _push(mj, b, v, c, px, py, 0.0, fwx_w, fwy_w, fz)
    # wheel torques: drive with traction control, brake with ABS, rolling resistance
    share_d = (vp[v, P_DSPLIT] if front else 1.0 - vp[v, P_DSPLIT]) * 0.5
    share_b = (vp[v, P_BSPLIT] if front else 1.0 - vp[v, P_BSPLIT]) * 0.5
    td = t_drive * share_d
    # the engine's power reaches each driven wheel through its own spin: T <= P_share / omega
    if share_d > 0.0:
        td = min(td, share_d * vp[v, P_POWER] / max(abs(omega), 1.0 / r_e))
    # TC and ABS act on the slip ratio relative to the tire's peak slip n mu F_z / C_kappa
    kappa_sl = shape * mu * fz / c_k if c_k > 0.0 else 1.0
    on, band = vp[v, P_SLIP_ON] * kappa_sl, vp[v, P_SLIP_BAND] * kappa_sl
    # ... and never ask for more torque than the friction circle leaves for F_x
    fx_cap = TC_CAPACITY * math.sqrt(max((mu * fz) ** 2 - fy * fy, 0.0)) * r_e
    if vp[v, P_TC] > 0.0:
        if kappa > on:
            td *= max(0.0, 1.0 - (kappa - on) / band)
        td = min(td, fx_cap)
    tb = t_brake * share_b
    if vp[v, P_ABS] > 0.0:
        if kappa < -on:
            tb *= max(0.0, 1.0 - (-kappa - on) / band)
        tb = min(tb, fx_cap)
    lin = tb + vp[v, P_FRR] * fz * r_e
    damp = r_e * r_e * c_k * slope / den
    if abs(omega) >= OMEGA_EPS:
        tau = td - lin * (1.0 if omega > 0.0 else -1.0)
    else:
        tau = td - lin / OMEGA_EPS * omega
        damp += lin / OMEGA_EPS
    # the stiff spin mode, implicitly: backward Euler of I omega' = tau(omega) linearised with
    # damp = -d tau / d omega gives omega+ = omega + h tau / (I + h damp), i.e. the wheel's net
    # torque (drive/brake here plus the tire's moment about the spin axis) scaled by I/(I + h damp)
    qx, qy, qz = px - mj.xipos[wb, 0], py - mj.xipos[wb, 1], -mj.xipos[wb, 2]  # patch from the wheel's centre
    tau_tire = ((qy * fz - qz * fwy_w) * ax_ + (qz * fwx_w - qx * fz) * ay_
                + (qx * fwy_w - qy * fwx_w) * az_)
    k_imp = vp[v, P_IW] / (vp[v, P_IW] + dt * damp)
    mj.qfrc[sd] = k_imp * (tau + tau_tire)
    if record:
        o = b.out[v, row]
        o[C_OMEGA + c] = omega
        o[C_ALPHA + c] = math.atan(tan_a)
        o[C_KAPPA + c] = kappa
        o[C_FZ + c] = fz
        o[C_FX + c] = fx
        o[C_FY + c] = fy
        o[C_MU + c] = mu_road
    return fwx_w, fwy_w, fz, td, tb


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _anti_roll_bars(mj, b, v):
    """Bar force -k_bar (q_left - q_right) on each axle's two slides (rates already along the slides)."""
    idx = b.idx
    for axle in range(2):
        ql = mj.qpos[idx[v, I_SUSP_QPOS + 2 * axle]]
        qr = mj.qpos[idx[v, I_SUSP_QPOS + 2 * axle + 1]]
        k_bar = b.vp[v, P_ARBF] if axle == 0 else b.vp[v, P_ARBR]
        f_bar = -k_bar * (ql - qr)
        mj.qfrc[idx[v, I_SUSP_DOF + 2 * axle]] += f_bar
        mj.qfrc[idx[v, I_SUSP_DOF + 2 * axle + 1]] -= f_bar


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _drag(mj, b, v, f_drag, vwx, vwy, speed):
    """Aerodynamic drag at the CG (the chassis frame origin, the free joint's anchor: no moment about it)."""
    if speed <= 1e-9:
        return
    fd = b.idx[v, I_FREE_DOF]
    mj.qfrc[fd] += -f_drag * vwx / speed
    mj.qfrc[fd + 1] += -f_drag * vwy / speed


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _gravity_tilt(mj, b, v, t, dt_in, psi):
    """Road bank phi and grade theta as gravity tilted in the heading frame; returns the vehicle's in-plane tilt
    force (world x, y; N).

    The road is MuJoCo's plane z = 0 and keeps its bank and grade relative to the car's heading (the car follows
    the road). Gravity in the heading frame (x forward along the road, y left, z the road's normal; Euler angles:
    grade about y, nose up > 0, then bank about x, left side up > 0):
    g_h = -g (sin theta, sin phi cos theta, cos phi cos theta). MuJoCo applies (0, 0, -g), so every body gets
    m_i (g_h - (0, 0, -g)) at its CoM: a uniform field, exact like gravity itself (no moment about any CoM; none
    about a wheel's spin axis, which passes through its CoM).
    """
    idx, vp = b.idx, b.vp
    phi = _interp(b.inp, v, IN_BANK, t, dt_in)
    theta = _interp(b.inp, v, IN_GRADE, t, dt_in)
    gxh = -G * math.sin(theta)
    gyh = -G * math.sin(phi) * math.cos(theta)
    dgz = G * (1.0 - math.cos(phi) * math.cos(theta))
    cps, sps = math.cos(psi), math.sin(psi)
    dgx = cps * gxh - sps * gyh
    dgy = sps * gxh + cps * gyh
    cb = idx[v, I_CHASSIS]
    m = vp[v, P_M_CHASSIS]
    xi = mj.xipos
    _push(mj, b, v, -1, xi[cb, 0], xi[cb, 1], xi[cb, 2], m * dgx, m * dgy, m * dgz)
    for c in range(4):
        crb, wb = idx[v, I_CARRIER + c], idx[v, I_WHEEL + c]
        mc, mw = vp[v, P_M_CARRIER], vp[v, P_M_WHEEL]
        _push(mj, b, v, c, xi[crb, 0], xi[crb, 1], xi[crb, 2], mc * dgx, mc * dgy, mc * dgz)
        _push(mj, b, v, c, xi[wb, 0], xi[wb, 1], xi[wb, 2], mw * dgx, mw * dgy, mw * dgz)
    m_total = m + 4.0 * (vp[v, P_M_CARRIER] + vp[v, P_M_WHEEL])
    return m_total * dgx, m_total * dgy


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _record_state(mj, b, v, row, t, swa, psi, vx, vy, r, vx_t, t_drive, t_brake, fx_sum, fy_sum):
    """The 40 Hz sample of vehicle ``v`` at ``t`` (the tires' columns are written by ``_corner``).

    ``ax``, ``ay`` here: the whole car's CoM acceleration, (sum of external forces) / m in the heading frame;
    with the sprung-mass reference point ``_record_accelerometer`` overwrites them after the step.
    """
    idx, vp = b.idx, b.vp
    cps, sps = math.cos(psi), math.sin(psi)
    cb = idx[v, I_CHASSIS]
    fq = idx[v, I_FREE_QPOS]
    m = vp[v, P_MASS]
    o = b.out[v, row]
    o[C_T] = t
    o[C_SWA] = swa
    o[C_AX] = (cps * fx_sum + sps * fy_sum) / m
    o[C_AY] = (-sps * fx_sum + cps * fy_sum) / m
    o[C_R] = r
    o[C_VX] = vx
    o[C_VY] = vy
    o[C_BETA] = math.atan2(vy, max(abs(vx), V_REG_MPS))
    o[C_DELTA] = 0.5 * (mj.qpos[idx[v, I_STEER_QPOS]] + mj.qpos[idx[v, I_STEER_QPOS + 1]])
    o[C_X] = mj.qpos[fq]
    o[C_Y] = mj.qpos[fq + 1]
    o[C_PSI] = psi
    o[C_ROLL] = math.asin(max(-1.0, min(1.0, mj.xmat[cb, 7])))
    o[C_PITCH] = -math.asin(max(-1.0, min(1.0, mj.xmat[cb, 6])))
    o[C_VXT] = vx_t
    o[C_TD] = t_drive
    o[C_TB] = t_brake
    b.vs[v, S_NOUT] = row + 1
    fd = idx[v, I_FREE_DOF]
    b.vs[v, S_W0] = mj.qvel[fd + 3]
    b.vs[v, S_W1] = mj.qvel[fd + 4]
    b.vs[v, S_W2] = mj.qvel[fd + 5]


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _record_accelerometer(mj, b, v, row):
    """ax, ay of an accelerometer fixed at the sprung mass's CoM, after ``mj_step2`` (qacc of the sample).

    a_P = a_O + alpha x d + omega x (omega x d), d = x_P - x_O, in the heading frame: ax = u' - v psi',
    ay = v' + u psi' of the point's heading-frame velocity (u, v), as the contract defines them (gravity
    compensated, not tilted with the body; on a tilted road the simulator adds the gravity an accelerometer reads,
    ``simulator.road_specific_force``). Positions and orientations are still those of the sample: MuJoCo's
    Euler step changes qpos and qvel only; the angular velocity of the sample was kept in S_W*.
    """
    idx = b.idx
    cb = idx[v, I_CHASSIS]
    fd = idx[v, I_FREE_DOF]
    xm = mj.xmat
    wl0, wl1, wl2 = b.vs[v, S_W0], b.vs[v, S_W1], b.vs[v, S_W2]
    al0, al1, al2 = mj.qacc[fd + 3], mj.qacc[fd + 4], mj.qacc[fd + 5]
    w0 = xm[cb, 0] * wl0 + xm[cb, 1] * wl1 + xm[cb, 2] * wl2
    w1 = xm[cb, 3] * wl0 + xm[cb, 4] * wl1 + xm[cb, 5] * wl2
    w2 = xm[cb, 6] * wl0 + xm[cb, 7] * wl1 + xm[cb, 8] * wl2
    a0 = xm[cb, 0] * al0 + xm[cb, 1] * al1 + xm[cb, 2] * al2
    a1 = xm[cb, 3] * al0 + xm[cb, 4] * al1 + xm[cb, 5] * al2
    a2 = xm[cb, 6] * al0 + xm[cb, 7] * al1 + xm[cb, 8] * al2
    d0 = mj.xipos[cb, 0] - mj.xpos[cb, 0]
    d1 = mj.xipos[cb, 1] - mj.xpos[cb, 1]
    d2 = mj.xipos[cb, 2] - mj.xpos[cb, 2]
    wd0, wd1, wd2 = w1 * d2 - w2 * d1, w2 * d0 - w0 * d2, w0 * d1 - w1 * d0
    apx = mj.qacc[fd] + (a1 * d2 - a2 * d1) + (w1 * wd2 - w2 * wd1)
    apy = mj.qacc[fd + 1] + (a2 * d0 - a0 * d2) + (w2 * wd0 - w0 * wd2)
    psi = math.atan2(xm[cb, 3], xm[cb, 0])
    cps, sps = math.cos(psi), math.sin(psi)
    b.out[v, row, C_AX] = cps * apx + sps * apy
    b.out[v, row, C_AY] = -sps * apx + cps * apy


@numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _vehicle_step(mj, b, v, step, t, dt, dt_in, record, row):
    """Forces, torques and controls of vehicle ``v`` for one step; returns whether it recorded ``row``."""
    vp, vs = b.vp, b.vs
    if vs[v, S_STOPPED] > 0.0:
        _freeze(mj, b, v)
        return False
    psi, vx, vy, r, vwx, vwy = _chassis_motion(mj, b, v)
    code = _stop_code(mj, b, v, t, vx, vy, r, record)
    if code != STOP_NONE:
        _stop(mj, b, v, t, code)
        return False
    for d in range(b.idx[v, I_DOF0], b.idx[v, I_DOF1]):  # this step's forces are summed from zero
        mj.qfrc[d] = 0.0
    swa = _interp(b.inp, v, IN_SWA, t, dt_in)
    speed = math.sqrt(vwx * vwx + vwy * vwy)
    t_drive, t_brake, f_drag, vx_t = _speed_driver(b, v, t, dt, dt_in, step == 0, vx, speed)
    record = record and row < b.out.shape[1]
    fx_sum = -f_drag * (vwx / speed if speed > 1e-9 else 0.0)
    fy_sum = -f_drag * (vwy / speed if speed > 1e-9 else 0.0)
    min_fz = 1e30
    applied_d = 0.0
    applied_b = 0.0
    for c in range(4):
        fxw, fyw, fz, td, tb = _corner(mj, b, v, c, t, dt, dt_in, t_drive, t_brake, record, row)
        fx_sum += fxw
        fy_sum += fyw
        min_fz = min(min_fz, fz)
        applied_d += td
        applied_b += tb
    vs[v, S_SAT] = 0.0
    if t_drive > 0.0 and applied_d < 0.95 * t_drive:
        vs[v, S_SAT] = 1.0
    elif t_brake > 0.0 and applied_b < 0.95 * t_brake:
        vs[v, S_SAT] = -1.0
    _anti_roll_bars(mj, b, v)
    _drag(mj, b, v, f_drag, vwx, vwy, speed)
    if vp[v, P_TILT] > 0.0:
        gx, gy = _gravity_tilt(mj, b, v, t, dt_in, psi)
        fx_sum += gx
        fy_sum += gy
    if vp[v, P_STOP_FZ] > 0.0 and min_fz <= 0.0 and t > 0.0:
        vs[v, S_STOPPED] = 1.0
        vs[v, S_STOP_T] = t
        vs[v, S_STOP_CODE] = STOP_FZ
    if record:
        _record_state(mj, b, v, row, t, swa, psi, vx, vy, r, vx_t, t_drive, t_brake, fx_sum, fy_sum)
    return record


@numba.njit(cache=True, fastmath=False, error_model="numpy", _nrt=False, nogil=True)
def run(mp, dp, step0, n_steps, k_sample, dt, dt_in, mj, b, refill):
    """Advance every vehicle from global step ``step0`` up to ``n_steps``; returns the step reached.

    Each slot runs on its own clock: local step = step - ``b.start``, time = local step * ``dt``, a sample
    every ``k_sample`` local steps, and its run ends after ``b.n_steps`` local steps (as alone). Returns at
    the top of a step where a slot's run is over if ``refill`` (the caller puts the next run there and calls
    again from that step), or when every run is over. ``mp``, ``dp``: addresses of ``mjModel`` and
    ``mjData``; ``mj``: ``MjArrays``; ``b``: ``Batch``; ``dt_in``: the input table's step (s). It releases the
    GIL (it touches no Python object): the queues of other models advance in other threads meanwhile.
    """
    n_veh = b.idx.shape[0]
    for step in range(step0, n_steps):
        alive = False
        free = False
        for v in range(n_veh):
            if b.vs[v, S_STOPPED] == 0.0 and step - b.start[v] >= b.n_steps[v]:
                b.vs[v, S_STOPPED] = 1.0  # ran all its steps (stop code stays STOP_NONE)
            if b.vs[v, S_STOPPED] == 0.0:
                alive = True
            else:
                free = True
        if not alive or (free and refill):
            return step
        for v in range(n_veh):
            if b.vs[v, S_STOPPED] == 0.0:
                _steering(mj, b, v, (step - b.start[v]) * dt, dt, dt_in)
        _mj_step1(mp, dp)
        for v in range(n_veh):
            local = step - b.start[v]
            rec = _vehicle_step(mj, b, v, local, local * dt, dt, dt_in, local % k_sample == 0, local // k_sample)
            b.vs[v, S_RECORDED] = 1.0 if rec else 0.0
        _mj_step2(mp, dp)
        for v in range(n_veh):
            if b.vs[v, S_RECORDED] > 0.0 and b.vp[v, P_REF] == REF_SPRUNG_CG:
                _record_accelerometer(mj, b, v, (step - b.start[v]) // k_sample)
    return n_steps


load_without_refresh(*list(globals().values()))  # the cached build loads without numba's registries (0.33 s)
