"""The compiled per-step loop: tire forces, drivers, stop conditions and 40 Hz recording, around MuJoCo.

The whole time loop runs inside one numba function that calls ``mj_step1`` and ``mj_step2`` of the MuJoCo
library through ctypes. Between the two calls the state is current (positions and velocities of this step),
so tire forces use fresh kinematics (FIELD-NOTES: forces written between two plain ``mj_step`` calls lag a
step). The wheel-spin mode is stiff: it is integrated implicitly here (backward Euler linearised with the tire's
d(torque)/d(omega) and the brake and rolling-resistance slopes near standstill), by scaling the wheel's net
torque; MuJoCo's own implicit damping (a second factorisation per step) is switched off, which halves the cost.

Array layouts (n_veh vehicles, 4 corners FL, FR, RL, RR):
  idx  (n_veh, NI) int64   body/dof indices, see I_* below
  vp   (n_veh, NP) float64 vehicle and driver parameters, see P_*
  vs   (n_veh, NS) float64 controller and run state, see S_*
  inp  (n_veh, n_in, NIN)  inputs at the input rate: swa, vx target, its derivative, mu per corner
  out  (n_veh, n_out, NCH) 40 Hz samples, see C_* (and ``CHANNELS``)
"""

from __future__ import annotations

import math

import llvmlite.binding as llvm
import mujoco
import numba

from velheal.models.tire import V_REG_MPS
from velheal.models.vehicle import PKY2

from .mujoco_library import mujoco_library

# mj_step1 / mj_step2 are called from compiled code as external symbols of the MuJoCo library the Python
# bindings loaded; declared (not ctypes objects) so that numba can cache the compiled loop on disk.
llvm.load_library_permanently(mujoco_library())
_STEP_SIG = numba.types.void(numba.types.uintp, numba.types.uintp)
_mj_step1 = numba.types.ExternalFunction("mj_step1", _STEP_SIG)
_mj_step2 = numba.types.ExternalFunction("mj_step2", _STEP_SIG)

# --- index columns -------------------------------------------------------------------------
I_CHASSIS, I_ROOT, I_FREE_QPOS, I_FREE_DOF = 0, 1, 2, 3
I_CARRIER, I_WHEEL, I_SUSP_DOF, I_SUSP_QPOS, I_SPIN_DOF, I_STEER_ACT, I_STEER_QPOS = 4, 8, 12, 16, 20, 24, 28
I_QPOS0, I_QPOS1, I_DOF0, I_DOF1 = 32, 33, 34, 35
NI = 36

# --- parameter columns ---------------------------------------------------------------------
(P_MASS, P_RE, P_SR, P_KT, P_CT, P_R0F, P_R0R, P_CAF, P_CAR, P_FZF, P_FZR, P_FZ0, P_CK, P_ARBF, P_ARBR,
 P_TDRIVE, P_POWER, P_TBRAKE, P_DSPLIT, P_BSPLIT, P_FRR, P_CDA, P_STEER_RATE, P_KP, P_KI, P_KD, P_TC, P_ABS,
 P_STOP_VX, P_STOP_VY, P_STOP_R, P_STOP_FZ, P_END_T, P_IW, P_SLIP_ON, P_SLIP_BAND) = range(36)
NP = 36

# --- state columns -------------------------------------------------------------------------
S_INT, S_DELTA, S_STOPPED, S_STOP_T, S_STOP_CODE, S_NOUT, S_SAT, S_PREV_E, S_DERIV = range(9)
NS = 9
D_FILTER_S = 0.05  # time constant of the PID's derivative filter

# --- input columns -------------------------------------------------------------------------
IN_SWA, IN_VX, IN_DVX, IN_MU = 0, 1, 2, 3
NIN = 7

STOP_NONE, STOP_VX, STOP_VY, STOP_R, STOP_FZ, STOP_DIVERGED, STOP_END, STOP_SPIN = 0, 1, 2, 3, 4, 5, 6, 7
STOP_REASONS = {STOP_NONE: "", STOP_VX: "vx_max", STOP_VY: "vy_max", STOP_R: "yaw_rate_max",
                STOP_FZ: "wheel_lift", STOP_DIVERGED: "non_finite", STOP_END: "end", STOP_SPIN: "wheel_spin"}
# Always on, like the non-finite check: a wheel spun up beyond what a logged test may hold (CONTRACT: 100 m/s)
WHEEL_SPEED_LIMIT_MPS = 95.0

CHANNELS = (
    "t", "swa", "omega_fl", "omega_fr", "omega_rl", "omega_rr", "ax", "ay", "yaw_rate", "vx", "vy",
    "beta", "delta", "x", "y", "psi", "roll", "pitch", "vx_target", "drive_torque", "brake_torque",
    "alpha_fl", "alpha_fr", "alpha_rl", "alpha_rr", "kappa_fl", "kappa_fr", "kappa_rl", "kappa_rr",
    "fz_fl", "fz_fr", "fz_rl", "fz_rr", "fx_fl", "fx_fr", "fx_rl", "fx_rr",
    "fy_fl", "fy_fr", "fy_rl", "fy_rr", "mu_fl", "mu_fr", "mu_rl", "mu_rr",
)
NCH = len(CHANNELS)
C = {name: i for i, name in enumerate(CHANNELS)}
C_ALPHA, C_KAPPA, C_FZ, C_FX, C_FY, C_MU = C["alpha_fl"], C["kappa_fl"], C["fz_fl"], C["fx_fl"], C["fy_fl"], C["mu_fl"]
C_T, C_SWA, C_OMEGA, C_AX, C_AY, C_R, C_VX, C_VY = C["t"], C["swa"], C["omega_fl"], C["ax"], C["ay"], C["yaw_rate"], C["vx"], C["vy"]
C_BETA, C_DELTA, C_X, C_Y, C_PSI, C_ROLL, C_PITCH = C["beta"], C["delta"], C["x"], C["y"], C["psi"], C["roll"], C["pitch"]
C_VXT, C_TD, C_TB = C["vx_target"], C["drive_torque"], C["brake_torque"]

OMEGA_EPS = 0.5  # rad/s: brake and rolling-resistance torques are linear below this spin rate
RHO_AIR = 1.2  # kg/m^3
TC_CAPACITY = 0.95  # TC/ABS cap the wheel torque at this share of the longitudinal force the tire has left
G = 9.81


@numba.njit(cache=True, fastmath=False)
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


@numba.njit(cache=True, fastmath=False)
def _load_curve(fz, fz0):
    return math.sin(2.0 * math.atan(max(fz, 0.0) / (PKY2 * fz0)))


@numba.njit(cache=True, fastmath=False)
def _fiala(kappa, tan_alpha, fz, mu, c_kappa, c_alpha):
    """Combined-slip Fiala forces (see models.tire.fiala_combined) and the slope factor (1 - s)^2."""
    cap = mu * fz
    if cap <= 0.0:
        return 0.0, 0.0, 0.0
    inv = 1.0 / (3.0 * cap)
    sx = c_kappa * kappa * inv
    sy = c_alpha * tan_alpha * inv
    s = math.sqrt(sx * sx + sy * sy)
    if s <= 0.0:
        return 0.0, 0.0, 1.0
    sc = min(s, 1.0)
    mag = cap * (3.0 * sc - 3.0 * sc * sc + sc * sc * sc)
    scale = mag / s
    return scale * sx, -scale * sy, (1.0 - sc) * (1.0 - sc)


@numba.njit(cache=True, fastmath=False)
def _freeze(v, idx, qpos, qvel, qfrc, xfrc, freeze_qpos, dof_damping, nbody_veh_lo, nbody_veh_hi):
    for q in range(idx[v, I_QPOS0], idx[v, I_QPOS1]):
        qpos[q] = freeze_qpos[q]
    for d in range(idx[v, I_DOF0], idx[v, I_DOF1]):
        qvel[d] = 0.0
        qfrc[d] = 0.0
    for b in range(nbody_veh_lo, nbody_veh_hi):
        for k in range(6):
            xfrc[b, k] = 0.0


@numba.njit(cache=True, fastmath=False)
def run(mp, dp, n_steps, k_sample, dt, dt_in, xpos, xmat, xipos, cvel, subtree_com, qpos, qvel, xfrc, qfrc,
        dof_damping, ctrl, body_range, idx, vp, vs, inp, out, freeze_qpos):
    """Advance every vehicle ``n_steps`` physics steps of ``dt`` s; record every ``k_sample`` steps."""
    n_veh = idx.shape[0]
    n_out = out.shape[1]
    for step in range(n_steps):
        _mj_step1(mp, dp)
        t = step * dt
        record = step % k_sample == 0
        row = step // k_sample
        for v in range(n_veh):
            if vs[v, S_STOPPED] > 0.0:
                _freeze(v, idx, qpos, qvel, qfrc, xfrc, freeze_qpos, dof_damping, body_range[v, 0],
                        body_range[v, 1])
                continue
            cb = idx[v, I_CHASSIS]
            fd = idx[v, I_FREE_DOF]
            fq = idx[v, I_FREE_QPOS]
            # chassis attitude and velocity in the heading (yaw-only) frame
            R00, R10 = xmat[cb, 0], xmat[cb, 3]
            R20, R21, R22 = xmat[cb, 6], xmat[cb, 7], xmat[cb, 8]
            psi = math.atan2(R10, R00)
            cps, sps = math.cos(psi), math.sin(psi)
            vwx, vwy = qvel[fd], qvel[fd + 1]
            wl0, wl1, wl2 = qvel[fd + 3], qvel[fd + 4], qvel[fd + 5]
            r = R20 * wl0 + R21 * wl1 + R22 * wl2
            vx = cps * vwx + sps * vwy
            vy = -sps * vwx + cps * vwy
            # stop conditions on the current state
            code = STOP_NONE
            # the full state scan runs at the 40 Hz ticks (a NaN between ticks also trips MuJoCo's own
            # check, which the caller sees as a reset and answers by re-running the batch one by one)
            finite = math.isfinite(vx) and math.isfinite(vy) and math.isfinite(r)
            if record:
                for q in range(idx[v, I_QPOS0], idx[v, I_QPOS1]):
                    if not math.isfinite(qpos[q]):
                        finite = False
                for d in range(idx[v, I_DOF0], idx[v, I_DOF1]):
                    if not math.isfinite(qvel[d]) or abs(qvel[d]) > 1e4:
                        finite = False
            z = xpos[cb, 2]
            if not finite or z < 0.0 or z > 5.0 or R22 < 0.3:
                code = STOP_DIVERGED
            elif vx > vp[v, P_STOP_VX]:
                code = STOP_VX
            elif abs(vy) > vp[v, P_STOP_VY]:
                code = STOP_VY
            elif abs(r) > vp[v, P_STOP_R]:
                code = STOP_R
            elif t >= vp[v, P_END_T]:
                code = STOP_END
            if code == STOP_NONE:
                for c in range(4):
                    if abs(qvel[idx[v, I_SPIN_DOF + c]]) * vp[v, P_RE] > WHEEL_SPEED_LIMIT_MPS:
                        code = STOP_SPIN
            if code != STOP_NONE:
                vs[v, S_STOPPED] = 1.0
                vs[v, S_STOP_T] = t
                vs[v, S_STOP_CODE] = code
                if code != STOP_DIVERGED:
                    for q in range(idx[v, I_QPOS0], idx[v, I_QPOS1]):
                        freeze_qpos[q] = qpos[q]
                _freeze(v, idx, qpos, qvel, qfrc, xfrc, freeze_qpos, dof_damping, body_range[v, 0],
                        body_range[v, 1])
                continue
            # --- drivers: steering (optionally rate limited) and the speed PID -------------------
            swa = _interp(inp, v, IN_SWA, t, dt_in)
            delta_des = swa / vp[v, P_SR]
            rate = vp[v, P_STEER_RATE]
            if rate > 0.0:
                step_max = rate * dt
                dd = delta_des - vs[v, S_DELTA]
                if dd > step_max:
                    dd = step_max
                elif dd < -step_max:
                    dd = -step_max
                vs[v, S_DELTA] += dd
            else:
                vs[v, S_DELTA] = delta_des
            for c in range(2):
                ctrl[idx[v, I_STEER_ACT + c]] = vs[v, S_DELTA]
            m = vp[v, P_MASS]
            r_e = vp[v, P_RE]
            vx_t = _interp(inp, v, IN_VX, t, dt_in)
            dvx_t = _interp(inp, v, IN_DVX, t, dt_in)
            speed = math.sqrt(vwx * vwx + vwy * vwy)
            f_drag = 0.5 * RHO_AIR * vp[v, P_CDA] * speed * speed
            a_ff = dvx_t + (f_drag + vp[v, P_FRR] * m * G * math.tanh(vx / 0.5)) / m
            e = vx_t - vx
            if step > 0:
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
            # conditional integration (anti-windup): hold the integral while the torque limit, or in the
            # previous step traction control / ABS, kept the demanded torque from the wheels
            if saturated == 0.0:
                saturated = vs[v, S_SAT]
            if not (saturated > 0.0 and e > 0.0) and not (saturated < 0.0 and e < 0.0):
                vs[v, S_INT] += e * dt
            applied_d = 0.0
            applied_b = 0.0
            # --- tires -------------------------------------------------------------------------
            sc_i = idx[v, I_ROOT]
            scx, scy, scz = subtree_com[sc_i, 0], subtree_com[sc_i, 1], subtree_com[sc_i, 2]
            fx_sum = -f_drag * (vwx / speed if speed > 1e-9 else 0.0)
            fy_sum = -f_drag * (vwy / speed if speed > 1e-9 else 0.0)
            min_fz = 1e30
            for c in range(4):
                front = c < 2
                wb = idx[v, I_WHEEL + c]
                crb = idx[v, I_CARRIER + c]
                px, py, pz = xpos[wb, 0], xpos[wb, 1], xpos[wb, 2]
                ax_, ay_, az_ = xmat[wb, 1], xmat[wb, 4], xmat[wb, 7]  # spin axis (wheel y) in world
                nrm = math.sqrt(ax_ * ax_ + ay_ * ay_)
                fwx, fwy = ay_ / nrm, -ax_ / nrm  # heading of the wheel in the ground plane
                ltx, lty = -fwy, fwx
                # velocity of the carrier at the contact patch (cvel: [omega, v] at the tree's CoM)
                w0, w1, w2 = cvel[crb, 0], cvel[crb, 1], cvel[crb, 2]
                u0, u1, u2 = cvel[crb, 3], cvel[crb, 4], cvel[crb, 5]
                rx, ry, rz = px - scx, py - scy, -scz
                vcx = u0 + w1 * rz - w2 * ry
                vcy = u1 + w2 * rx - w0 * rz
                vzc = u2 + w0 * ry - w1 * rx  # vertical velocity of the wheel centre
                vxc = vcx * fwx + vcy * fwy
                vyc = vcx * ltx + vcy * lty
                r0 = vp[v, P_R0F] if front else vp[v, P_R0R]
                pen = r0 - pz
                fz = 0.0
                if pen > 0.0:
                    fz = vp[v, P_KT] * pen - vp[v, P_CT] * vzc
                    fz = max(fz, 0.0)
                min_fz = min(min_fz, fz)
                sd = idx[v, I_SPIN_DOF + c]
                omega = qvel[sd]
                den = max(abs(vxc), V_REG_MPS)
                kappa = (r_e * omega - vxc) / den
                tan_a = vyc / den
                fz0 = vp[v, P_FZ0]
                fz_s = vp[v, P_FZF] if front else vp[v, P_FZR]
                c_a = (vp[v, P_CAF] if front else vp[v, P_CAR]) * _load_curve(fz, fz0) / _load_curve(fz_s, fz0)
                c_k = vp[v, P_CK] * fz / fz0
                mu = _interp(inp, v, IN_MU + c, t, dt_in)
                fx, fy, slope = _fiala(kappa, tan_a, fz, mu, c_k, c_a)
                cap_sq = (mu * fz) ** 2
                fwx_w = fx * fwx + fy * ltx
                fwy_w = fx * fwy + fy * lty
                # force at the contact patch -> force and moment at the wheel body's CoM
                qx, qy, qz = px - xipos[wb, 0], py - xipos[wb, 1], -xipos[wb, 2]
                xfrc[wb, 0] = fwx_w
                xfrc[wb, 1] = fwy_w
                xfrc[wb, 2] = fz
                xfrc[wb, 3] = qy * fz - qz * fwy_w
                xfrc[wb, 4] = qz * fwx_w - qx * fz
                xfrc[wb, 5] = qx * fwy_w - qy * fwx_w
                fx_sum += fwx_w
                fy_sum += fwy_w
                # wheel torques: drive with traction control, brake with ABS, rolling resistance
                share_d = (vp[v, P_DSPLIT] if front else 1.0 - vp[v, P_DSPLIT]) * 0.5
                share_b = (vp[v, P_BSPLIT] if front else 1.0 - vp[v, P_BSPLIT]) * 0.5
                td = t_drive * share_d
                # the engine's power reaches each driven wheel through its own spin: T <= P_share / omega
                if share_d > 0.0:
                    td = min(td, share_d * vp[v, P_POWER] / max(abs(omega), 1.0 / r_e))
                # TC and ABS act on the slip ratio relative to the tire's peak slip 3 mu F_z / C_kappa
                kappa_sl = 3.0 * mu * fz / c_k if c_k > 0.0 else 1.0
                on, band = vp[v, P_SLIP_ON] * kappa_sl, vp[v, P_SLIP_BAND] * kappa_sl
                # ... and never ask for more torque than the friction circle leaves for F_x
                fx_cap = TC_CAPACITY * math.sqrt(max(cap_sq - fy * fy, 0.0)) * r_e
                if vp[v, P_TC] > 0.0:
                    if kappa > on:
                        td *= max(0.0, 1.0 - (kappa - on) / band)
                    td = min(td, fx_cap)
                tb = t_brake * share_b
                if vp[v, P_ABS] > 0.0:
                    if kappa < -on:
                        tb *= max(0.0, 1.0 - (-kappa - on) / band)
                    tb = min(tb, fx_cap)
                applied_d += td
                applied_b += tb
                t_rr = vp[v, P_FRR] * fz * r_e
                d_tire = r_e * r_e * c_k * slope / den
                lin = tb + t_rr
                damp = d_tire
                if abs(omega) >= OMEGA_EPS:
                    tau = td - lin * (1.0 if omega > 0.0 else -1.0)
                else:
                    tau = td - lin / OMEGA_EPS * omega
                    damp += lin / OMEGA_EPS
                # the stiff spin mode, implicitly: backward Euler of I omega' = tau(omega) linearised with
                # damp = -d tau / d omega gives omega+ = omega + h tau / (I + h damp), i.e. the wheel's net
                # torque (drive/brake here plus the tire's moment about the spin axis) scaled by I/(I + h damp)
                tau_tire = xfrc[wb, 3] * ax_ + xfrc[wb, 4] * ay_ + xfrc[wb, 5] * az_
                k_imp = vp[v, P_IW] / (vp[v, P_IW] + dt * damp)
                qfrc[sd] = k_imp * tau - (1.0 - k_imp) * tau_tire
                if record and row < n_out:
                    out[v, row, C_OMEGA + c] = omega
                    out[v, row, C_ALPHA + c] = math.atan(tan_a)
                    out[v, row, C_KAPPA + c] = kappa
                    out[v, row, C_FZ + c] = fz
                    out[v, row, C_FX + c] = fx
                    out[v, row, C_FY + c] = fy
                    out[v, row, C_MU + c] = mu
            vs[v, S_SAT] = 0.0
            if t_drive > 0.0 and applied_d < 0.95 * t_drive:
                vs[v, S_SAT] = 1.0
            elif t_brake > 0.0 and applied_b < 0.95 * t_brake:
                vs[v, S_SAT] = -1.0
            # anti-roll bars on the suspension travel difference
            for ax_i in range(2):
                ql = qpos[idx[v, I_SUSP_QPOS + 2 * ax_i]]
                qr = qpos[idx[v, I_SUSP_QPOS + 2 * ax_i + 1]]
                k_bar = vp[v, P_ARBF] if ax_i == 0 else vp[v, P_ARBR]
                f_bar = -k_bar * (ql - qr)
                qfrc[idx[v, I_SUSP_DOF + 2 * ax_i]] = f_bar
                qfrc[idx[v, I_SUSP_DOF + 2 * ax_i + 1]] = -f_bar
            # aerodynamic drag at the CG (chassis frame origin), moved to the chassis CoM
            if speed > 1e-9:
                fdx, fdy = -f_drag * vwx / speed, -f_drag * vwy / speed
                ox, oy, oz = xpos[cb, 0] - xipos[cb, 0], xpos[cb, 1] - xipos[cb, 1], xpos[cb, 2] - xipos[cb, 2]
                xfrc[cb, 0] = fdx
                xfrc[cb, 1] = fdy
                xfrc[cb, 2] = 0.0
                xfrc[cb, 3] = -oz * fdy
                xfrc[cb, 4] = oz * fdx
                xfrc[cb, 5] = ox * fdy - oy * fdx
            if vp[v, P_STOP_FZ] > 0.0 and min_fz <= 0.0 and t > 0.0:
                vs[v, S_STOPPED] = 1.0
                vs[v, S_STOP_T] = t
                vs[v, S_STOP_CODE] = STOP_FZ
            if record and row < n_out:
                axh = (cps * fx_sum + sps * fy_sum) / m
                ayh = (-sps * fx_sum + cps * fy_sum) / m
                o = out[v, row]
                o[C_T] = t
                o[C_SWA] = swa
                o[C_AX] = axh
                o[C_AY] = ayh
                o[C_R] = r
                o[C_VX] = vx
                o[C_VY] = vy
                o[C_BETA] = math.atan2(vy, max(abs(vx), V_REG_MPS))
                o[C_DELTA] = 0.5 * (qpos[idx[v, I_STEER_QPOS]] + qpos[idx[v, I_STEER_QPOS + 1]])
                o[C_X] = qpos[fq]
                o[C_Y] = qpos[fq + 1]
                o[C_PSI] = psi
                o[C_ROLL] = math.asin(max(-1.0, min(1.0, R21)))
                o[C_PITCH] = -math.asin(max(-1.0, min(1.0, R20)))
                o[C_VXT] = vx_t
                o[C_TD] = t_drive
                o[C_TB] = t_brake
                vs[v, S_NOUT] = row + 1
        _mj_step2(mp, dp)
        alive = False
        for v in range(n_veh):
            if vs[v, S_STOPPED] == 0.0:
                alive = True
                break
        if not alive:
            break
