"""The controllers' per-sample arithmetic: the package's one implementation (kernels,
:mod:`scara_drake.base.jit`).

* :func:`guard` and :func:`midpoint`: what every controller's update does around its law
  (:class:`scara_drake.control.held_torque.HeldTorqueController`): the torque taken off by
  the estimated disturbance, absent actuators silenced, a non-finite torque replaced by the
  held one, the clamp, the counters; the law evaluated at the middle of the hold interval.
* :func:`acceleration_law_step`: computed torque and the flatness controller of section 6
  (eq. 114-115, corrected), both u = M(q) a + C + G + d~ for an acceleration a of the errors.
* :func:`hinf_step` / :func:`hinf_output`: the nonlinear H-infinity controller of sections
  3-4: relinearize at (x_hat, u_op) (eq. 16-17), solve eq. (82)/(90) warm
  (:mod:`scara_drake.kernels.newton_kleinman`), u = u_ref - K e (eq. 81 with the feedforward, E20).

A controller's memory (its discrete state ``memory``) is [a_ref of the last update (4),
counters (updates, nonfinite_outputs, saturated_updates, then the law's own), the law's
state]; the laws update it in place. The entry points of an update (``*_step``,
:func:`hinf_output`) take x_hat and x_ref as the ports carry them, in Drake's [q; v]; inside,
the laws work in the paper's order x = [q1, v1, q2, v2, ...] (eq. 11), where the equations
are written.
"""

from __future__ import annotations

import numpy as np

from scara_drake.base.jit import njit
from scara_drake.kernels.dynamics import (
    accelerations_into,
    all_finite,
    inverse_dynamics,
    inverse_dynamics_into,
    jacobians,
    mass_matrix,
    mm,
)
from scara_drake.kernels.newton_kleinman import ACCEPTED, FALLBACK, riccati_warm

#: hinf_solve's verdict beside newton_kleinman's ACCEPTED, VALIDATE, FALLBACK
NONFINITE_STATE = 3
#: the memory's counters (HeldTorqueController.COUNTERS), from index 4
UPDATES, NONFINITE, SATURATED, RICCATI_FAILURES, RHO_BACKOFFS = 4, 5, 6, 7, 8
#: acceleration_law_step's laws
COMPUTED_TORQUE, FLATNESS = 0.0, 1.0


# ----------------------------------------------------------------------- around every law
@njit
def paper_order(x_qv):
    """The paper's x (eq. 11) of a state in Drake's [q; v]."""
    x = np.empty(8)
    for i in range(4):
        x[2 * i] = x_qv[i]
        x[2 * i + 1] = x_qv[4 + i]
    return x


@njit
def guard(un, Vn, u_lim, actuated, a_ref, u, V, mem):
    """The end of every update, in place: the law's torque ``un`` (4, d_hat already taken
    off; overwritten) with the absent actuators at 0; a non-finite torque becomes the held
    one ``u`` (or 0) and is counted; the clamp to +-u_lim is counted; a non-finite V keeps the
    last. Writes u, V and mem[0:4] = a_ref (the next update's a_prev). By element: no
    temporaries (it runs in every update of every controller)."""
    finite = True
    for i in range(4):
        if actuated[i] == 0.0:
            un[i] = 0.0
        finite = finite and np.isfinite(un[i])
    if not finite:
        mem[NONFINITE] += 1.0
        held = np.isfinite(u[0]) and np.isfinite(u[1]) and np.isfinite(u[2]) and np.isfinite(u[3])
        for i in range(4):
            un[i] = u[i] if held else 0.0
    saturated = False
    for i in range(4):
        clipped = min(max(un[i], -u_lim[i]), u_lim[i])
        saturated = saturated or clipped != un[i]
        u[i] = clipped
    if saturated:
        mem[SATURATED] += 1.0
    if np.isfinite(Vn):
        V[0] = Vn
    elif not np.isfinite(V[0]):
        V[0] = 0.0
    for i in range(4):
        mem[i] = a_ref[i]


@njit
def reference_ahead_into(q_ref, v_ref, a_ref, a_prev, h, out):
    """out (12) = (q_d, v_d, a_d) h ahead: the reference by its Taylor expansion, its
    acceleration extrapolated linearly from the last sample, a_ref + (a_ref - a_prev) h / Ts
    (h = Ts / 2)."""
    for i in range(4):
        out[i] = q_ref[i] + h * v_ref[i] + 0.5 * h * h * a_ref[i]
        out[4 + i] = v_ref[i] + h * a_ref[i]
        out[8 + i] = a_ref[i] + 0.5 * (a_ref[i] - a_prev[i])


@njit
def reference_ahead(x_ref, a_ref, a_prev, h):
    """(q_d, v_d, a_d) h ahead of x_ref (the paper's order): :func:`reference_ahead_into`."""
    w = np.empty(12)
    reference_ahead_into(x_ref[0::2], x_ref[1::2], a_ref, a_prev, h, w)
    return w[0:4], w[4:8], w[8:12]


@njit
def midpoint_scratch(q, v, q_ref, v_ref, a_ref, a_prev, force, th, g, Ts, w):
    """w[0:20] = (q, v, q_d, v_d, a) at t_k + Ts / 2, the middle of the interval the torque is
    held on: (q, v) + Ts / 2 x'(q, v, force) on the model, the reference by
    :func:`reference_ahead_into`; w[20:24] is its scratch (the layout of
    :func:`acceleration_law_step`). (Evaluated at t_k the sampled loop lags by half a sample:
    measured on setpoint3 without noise, computed torque, 2nd-half RMSE of theta1 5.2e-5 rad
    at t_k, 8.3e-7 at the midpoint.)"""
    h = 0.5 * Ts
    acc = w[20:24]
    accelerations_into(q[1], v, force, th, g, acc)
    for i in range(4):
        w[i] = q[i] + h * v[i]
        w[4 + i] = v[i] + h * acc[i]
    reference_ahead_into(q_ref, v_ref, a_ref, a_prev, h, w[8:20])


@njit
def midpoint(x_hat, x_ref, a_ref, a_prev, force, th, g, Ts):
    """(x, x_ref, a_ref) at t_k + Ts / 2 in the paper's order: :func:`midpoint_scratch`."""
    w = np.empty(24)
    midpoint_scratch(x_hat[0::2], x_hat[1::2], x_ref[0::2], x_ref[1::2], a_ref, a_prev, force, th, g, Ts, w)
    x_mid, x_ref_mid = np.empty(8), np.empty(8)
    for i in range(4):
        x_mid[2 * i], x_mid[2 * i + 1] = w[i], w[4 + i]
        x_ref_mid[2 * i], x_ref_mid[2 * i + 1] = w[8 + i], w[12 + i]
    return x_mid, x_ref_mid, w[16:20].copy()


@njit
def midpoint_into(x_hat, x_ref, a_ref, a_prev, force, th, settings, out):
    """:func:`midpoint` into out (20: x, x_ref, a_ref); settings = [g, Ts] (the entry point of
    the Python controllers' update)."""
    x_mid, x_ref_mid, a = midpoint(x_hat, x_ref, a_ref, a_prev, force, th, settings[0], settings[1])
    out[0:8] = x_mid
    out[8:16] = x_ref_mid
    out[16:20] = a


@njit
def guard_into(un, Vn, settings, a_ref, u, V, mem):
    """:func:`guard` with settings = [u_limit (4), actuated (4)] (the Python controllers' entry
    point; Vn is a 1-vector)."""
    guard(un, Vn[0], settings[0:4], settings[4:8], a_ref, u, V, mem)


@njit
def feedforward(x_ref, a_ref, a_prev, th, g, Ts, at_midpoint):
    """u_ref = M(q_d) q_d'' + C(q_d, q_d') + G + d~(q_d') along the reference, at the middle of
    the hold interval when ``at_midpoint`` (a_prev: the last update's a_ref)."""
    if at_midpoint:
        q, v, a = reference_ahead(x_ref, a_ref, a_prev, 0.5 * Ts)
        return inverse_dynamics(q, v, a, th, g)
    return inverse_dynamics(x_ref[0::2].copy(), x_ref[1::2].copy(), a_ref, th, g)


# ----------------------------------------------------------------------- computed torque, flatness
@njit
def _acceleration_law_into(cfg, w, theta):
    """The law on the scratch ``w`` (24: q, v, q_d, v_d, a, then the torque out): writes
    u = M(q) a_cmd + C + G + d~ at ``theta`` into w[20:24] and returns V (see
    :func:`acceleration_law`). By element: no temporaries."""
    g1, g2 = cfg[4:8], cfg[8:12]
    q, v, qd, vd, a, cmd = w[0:4], w[4:8], w[8:12], w[12:16], w[16:20], w[20:24]
    sq, sdq = 0.0, 0.0  # the two sums of V, each in the order of the joints
    for i in range(4):
        e, de = q[i] - qd[i], v[i] - vd[i]
        if cfg[0] == COMPUTED_TORQUE:
            cmd[i] = a[i] - g2[i] * de - g1[i] * e
            sq, sdq = sq + de * de, sdq + e * (g1[i] * e)
        else:
            e58 = v[i] - (vd[i] - g1[i] * e)
            cmd[i] = (a[i] - g1[i] * de) - g2[i] * e58
            sq, sdq = sq + e * e, sdq + e58 * e58
    inverse_dynamics_into(q, v, cmd, theta, cfg[2], cmd)
    return 0.5 * (sq + sdq)


@njit
def acceleration_law(cfg, x, x_d, a, theta):
    """(u, V) of computed torque (a_cmd = a - Kd e' - Kp e; V = 1/2 (e'^T e' + e^T Kp e)) or
    the flatness controller (eq. 114-115 corrected: a_cmd = z58_d' - K2 (v - z58_d),
    z58_d = v_d - K1 e, z58_d' = a - K1 e'; V = eq. 120): u = M(q) a_cmd + C + G + d~ at
    ``theta``. cfg = [law, Ts, g, midpoint, gain1 (4), gain2 (4), u_limit (4), actuated (4)]."""
    w = np.empty(24)
    for i in range(4):
        w[i], w[4 + i], w[8 + i], w[12 + i], w[16 + i] = x[2 * i], x[2 * i + 1], x_d[2 * i], x_d[2 * i + 1], a[i]
    V = _acceleration_law_into(cfg, w, theta)
    return w[20:24].copy(), V


@njit
def acceleration_law_into(cfg, x, x_d, a, theta, out):
    """:func:`acceleration_law` into out (5: u, V), for inspection (``control()``)."""
    u, V = acceleration_law(cfg, x, x_d, a, theta)
    out[0:4] = u
    out[4] = V


@njit
def acceleration_law_step(cfg, x_hat_qv, x_ref_qv, a_ref, theta, d_hat, u, V, mem):
    """One update of :func:`acceleration_law` (x_hat, x_ref in [q; v]): from the second update
    on at the midpoint of the hold interval (:func:`midpoint_scratch`: the model at ``theta``),
    then u - d_hat and :func:`guard`, by element in one scratch vector: every update of
    computed torque and flatness runs it (the array form allocated ~30 temporaries, half its
    time)."""
    mem[UPDATES] += 1.0
    w = np.empty(28)  # q, v, q_d, v_d, a, the torque, then the force u + d_hat
    if cfg[3] != 0.0 and mem[UPDATES] != 1.0:
        force = w[24:28]
        for i in range(4):
            force[i] = u[i] + d_hat[i]
        midpoint_scratch(x_hat_qv[0:4], x_hat_qv[4:8], x_ref_qv[0:4], x_ref_qv[4:8], a_ref, mem[0:4], force, theta,
                         cfg[2], cfg[1], w)
    else:
        for i in range(4):
            w[i], w[4 + i], w[8 + i], w[12 + i], w[16 + i] = (x_hat_qv[i], x_hat_qv[4 + i], x_ref_qv[i],
                                                              x_ref_qv[4 + i], a_ref[i])
    Vn = _acceleration_law_into(cfg, w, theta)
    un = w[20:24]
    for i in range(4):
        un[i] -= d_hat[i]
    guard(un, Vn, cfg[12:16], cfg[16:20], a_ref, u, V, mem)


# ----------------------------------------------------------------------- the H-infinity controller
@njit
def _hinf_parts(cfg):
    """The H-infinity configuration: (n, m, tracked, actuated, Rinv, LLt, Q); cfg = [scheduled,
    operating point at u_ref, feedforward law, feedforward at the midpoint, input factor,
    Newton tolerance, |Q|_F, max Newton steps, warm start, g, Ts, n, m, tracked (8, padded),
    actuated (4, padded), actuated mask (4), u_limit (4), Rinv (m m), L L^T / rho^2 (n n), Q (n n)]."""
    n, m = int(cfg[11]), int(cfg[12])
    tracked = cfg[13:13 + n].astype(np.int64)
    actuated = cfg[21:21 + m].astype(np.int64)
    o = 33
    Rinv = cfg[o:o + m * m].reshape((m, m))
    LLt = cfg[o + m * m:o + m * m + n * n].reshape((n, n))
    Q = cfg[o + m * m + n * n:o + m * m + 2 * n * n].reshape((n, n))
    return n, m, tracked, actuated, Rinv, LLt, Q


@njit
def _hinf_solve(cfg, x_hat, x_ref, a_ref, theta, d_hat, u, mem, scratch):
    """The first half of an H-infinity update: count it, linearize at (x_hat, u_op) on the model
    at ``theta`` (u_op = u_ref, the reference's inverse dynamics, ERRATA E27; or the paper's
    u(t - Ts) + d_hat), restrict to the tracked states and the existing actuators (B = E, the
    velocity rows, for the scheduled design R = M^-T M^-1), and solve eq. (82)/(90) warm from
    the stored P. Returns ACCEPTED (K, P stored: call :func:`hinf_output`), VALIDATE or
    FALLBACK (A, B and Newton's P are in ``scratch`` = [A (n n), B (n m), P (n n),
    iterations]: the Python side decides), or NONFINITE_STATE (x_hat not finite: the last
    gain is kept, a Riccati failure counted). States in the paper's order."""
    n, m, tracked, actuated, Rinv, LLt, Q = _hinf_parts(cfg)
    g = cfg[9]
    K = mem[9:9 + m * n].reshape((m, n))
    P = mem[9 + m * n:9 + m * n + n * n].reshape((n, n))
    mem[UPDATES] += 1.0
    scratch[2 * n * n + n * m] = 0.0
    if not np.all(np.isfinite(x_hat)):
        mem[RICCATI_FAILURES] += 1.0
        return NONFINITE_STATE
    if cfg[1] != 0.0:
        u_op = inverse_dynamics(x_ref[0::2].copy(), x_ref[1::2].copy(), a_ref, theta, g)
    else:
        u_op = u + d_hat
    A8, B8 = jacobians(x_hat, u_op, theta, g)
    if cfg[0] != 0.0:  # B R^-1 B^T = E E^T: the gain acts on the accelerations, the torque is M K
        B8[:, :] = 0.0
        for i in range(4):
            B8[2 * i + 1, i] = 1.0
    A = scratch[0:n * n].reshape((n, n))
    B = scratch[n * n:n * n + n * m].reshape((n, m))
    for a in range(n):
        for b in range(n):
            A[a, b] = A8[tracked[a], tracked[b]]
        for b in range(m):
            B[a, b] = B8[tracked[a], actuated[b]]
    if not (cfg[8] != 0.0 and np.any(P != 0.0) and all_finite(P)):
        return FALLBACK
    Pn = scratch[n * n + n * m:2 * n * n + n * m].reshape((n, n))
    Kn = np.empty((m, n))
    settings = np.array([cfg[6], cfg[5], cfg[7], cfg[4], 0.0])
    status = riccati_warm(A, B, Rinv, LLt, Q, P, settings, Pn, Kn)
    scratch[2 * n * n + n * m] = settings[4]
    if status == ACCEPTED:
        K[:, :] = Kn
        P[:, :] = Pn
    return status


@njit
def _hinf_output(cfg, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem):
    """The second half: u = u_ref - M(q_hat) K e on the tracked states (scheduled; -K e
    otherwise; without u_ref for the printed law u = -K e, eq. 81), u_ref at the midpoint of
    the hold interval; V = 1/2 e^T P e (eq. 85); then u - d_hat and :func:`guard`."""
    n, m, tracked, actuated, _, _, _ = _hinf_parts(cfg)
    g, Ts = cfg[9], cfg[10]
    K = mem[9:9 + m * n].reshape((m, n))
    P = mem[9 + m * n:9 + m * n + n * n].reshape((n, n))
    e = np.empty(n)
    for a in range(n):
        e[a] = x_hat[tracked[a]] - x_ref[tracked[a]]
    gain = mm(mass_matrix(x_hat[0::2].copy(), theta), K) if cfg[0] != 0.0 else K
    un = np.zeros(4)
    for b in range(m):  # -K e and e^T P e by element (numba's @ is a BLAS call with its dispatch)
        fb = 0.0
        for a in range(n):
            fb += gain[b, a] * e[a]
        un[actuated[b]] = -fb
    ePe = 0.0
    for a in range(n):
        Pe = 0.0
        for b in range(n):
            Pe += P[a, b] * e[b]
        ePe += e[a] * Pe
    if cfg[2] != 0.0:
        first = mem[UPDATES] == 1.0  # no previous sample: a constant acceleration
        a_prev = a_ref if first else mem[0:4].copy()
        ff = feedforward(x_ref, a_ref, a_prev, theta, g, Ts, cfg[3] != 0.0)
        for b in range(m):
            un[actuated[b]] += ff[actuated[b]]
    for i in range(4):
        un[i] -= d_hat[i]
    guard(un, 0.5 * ePe, cfg[29:33], cfg[25:29], a_ref, u, V, mem)


@njit
def hinf_step(cfg, x_hat_qv, x_ref_qv, a_ref, theta, d_hat, u, V, mem, scratch):
    """One H-infinity update (x_hat, x_ref in [q; v]): :func:`_hinf_solve`, then
    :func:`_hinf_output` unless the Python side must decide (VALIDATE, FALLBACK: u, V and
    a_prev untouched; it calls :func:`hinf_output` once it has)."""
    x_hat, x_ref = paper_order(x_hat_qv), paper_order(x_ref_qv)
    status = _hinf_solve(cfg, x_hat, x_ref, a_ref, theta, d_hat, u, mem, scratch)
    if status == ACCEPTED or status == NONFINITE_STATE:
        _hinf_output(cfg, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem)
    return status


@njit
def hinf_output(cfg, x_hat_qv, x_ref_qv, a_ref, theta, d_hat, u, V, mem):
    """:func:`_hinf_output` for x_hat, x_ref in [q; v] (after the Python side decided K, P)."""
    _hinf_output(cfg, paper_order(x_hat_qv), paper_order(x_ref_qv), a_ref, theta, d_hat, u, V, mem)
