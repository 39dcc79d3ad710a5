"""One sample of the H-infinity Kalman filter of section 5.2 (eq. 103-104), augmented.

The package's one implementation of the filter's arithmetic (kernels, :mod:`scara_drake.base.jit`);
:class:`scara_drake.estimation.hinf_kalman_filter.HinfKalmanFilter` is its Drake system (ports,
state, configuration) and packs the constants with :func:`config`. tests/test_kalman_filter.py
checks :func:`step` against a textbook filter written in the test.

State z = [x (8), d (4) if forces, theta (9) if parameters]: x in the paper's order (eq. 11),
d generalized disturbance forces and theta = (p1..p5, b1..b4) random walks; the model is
x' = f(x; theta) + g(x; theta)(u + d) (:mod:`scara_drake.kernels.dynamics`), linear in theta, so
dx'/dtheta = [0; -M^-1 Y(q, v, q'')] and dx'/dd = g(x). The sensor measures C z = (q1..q4).

Once per period (symbols as the paper's; ``#`` comments name the equation):

    z^- = z propagated by RK4 at theta, d held (the nonlinear model, ERRATA E22)
    P^- = Phi P Phi^T + Qn,  Phi = I + F Ts + (F Ts)^2 / 2,  F = dz'/dz      (eq. 104)
    S = C P^- C^T + R,  K0 = P^- C^T S^-1                                      (Kalman gain)
    P0 = (I - K0 C) P^- (I - K0 C)^T + K0 R K0^T                               (Joseph form)
    P = (P0^-1 - theta_h W)^-1 = G P0,  K = G K0,  G = (I - theta_h P0 W)^-1   (eq. 103)
    z = z^- + K (y - C z^-)

on the channels that pass the screen (finite, not frozen, inside the innovation gate).
"""

from __future__ import annotations

import math

import numpy as np

from scara_drake.base.jit import njit
from scara_drake.kernels.dynamics import (
    N_THETA,
    accelerations_theta_jacobian,
    all_finite,
    cholesky_into,
    jacobians_into,
    lu_solve_into,
    mm,
    plausible,
    rk4_step,
    symmetrize_into,
)

N_DIST = 4
#: counters kept in the filter's memory (reported as kf_<name>)
COUNTERS = ("updates", "rejected_measurements", "theta_violations", "gated_measurements", "dropouts",
            "gate_resyncs", "resets", "parameter_holds", "parameter_projections", "frozen_measurements")
#: the configuration's scalar head (then theta_nominal, lower, upper (9 each), the force
#: intensities (4), Qn, R (16), W, P0)
HEAD = ("n", "forces", "parameters", "g", "Ts", "theta", "gate", "resync_after", "hold_nis", "partial",
        "significance", "freeze_after", "rest_speed", "irw", "adapt", "adapt_alpha", "adapt_z0", "adapt_attack",
        "adapt_release", "adapt_max", "adapt_window", "gate_rate", "adapt_R", "R_rate", "R_clip", "R_floor",
        "kappa_R", "kappa_gate", "adapt_after", "adapt_alpha_slow")
#: the adaptive parts' defaults (HinfKalmanFilter's keywords of the same names)
ADAPTIVE_DEFAULTS = {"adapt_alpha": 0.05, "adapt_z0": 3.0, "adapt_attack": 0.5, "adapt_release": 2.0,
                     "adapt_max": 1e12, "adapt_window": 0.02, "gate_rate": 0.3, "R_rate": 2e-3, "R_clip": 3.0,
                     "R_floor": 1e-14, "adapt_after": 200.0, "adapt_alpha_slow": 0.005}


def winsorized_moment(c: float) -> float:
    """E[min(x^2, c^2)] for x ~ N(0, 1): the bias of a second moment winsorized at c sigma."""
    phi = math.exp(-0.5 * c * c) / math.sqrt(2 * math.pi)
    p_in = math.erf(c / math.sqrt(2))
    return p_in - 2 * c * phi + c * c * (1 - p_in)
#: the parameters only motion reveals (all but p4, the quill's gravity, index 3)
P4 = 3


def memory_layout(n: int) -> dict:
    """The filter's memory (its discrete state): name -> size, in order. ``lam``: the force
    channel's intensity factor per joint; ``adapt_m``: the EWMA of the innovations it follows;
    ``s2``: the innovation power beyond S (the adaptive gate); ``R``, ``R_count``: the noise
    variance estimated online and its sample count; ``y_hist``: y(k-1), y(k-2), y(k-3);
    ``adapt_ms``: the slow EWMA of the innovations."""
    return {"z": n, "P": n * n, "counters": len(COUNTERS), "gated_run": 4, "blind": 1, "frozen_run": 4, "y_last": 4,
            "lam": 4, "adapt_m": 4, "s2": 4, "R": 4, "R_count": 4, "y_hist": 12, "adapt_ms": 4}


def memory_size(n: int) -> int:
    return sum(memory_layout(n).values())


def out_size(n: int) -> int:
    """:func:`step`'s output: the new memory, then theta_hat (9), d_hat (4) and x_hat (8, in
    Drake's [q; v]: what the filter's ``x_hat`` port carries)."""
    return memory_size(n) + N_THETA + N_DIST + 8


def config(n, forces, parameters, g, Ts, theta, gate, resync_after, hold_nis, partial, significance, freeze_after,
           rest_speed, theta_nominal, lower, upper, Qn, R, W, P0, *, irw=False, adapt=False, gate_adaptive=False,
           adapt_R=False, force_intensity=(0.0, 0.0, 0.0, 0.0), **adaptive) -> np.ndarray:
    """The filter's constants in one float64 vector (the layout :func:`step` reads);
    ``adaptive`` overrides :data:`ADAPTIVE_DEFAULTS`."""
    a = {**ADAPTIVE_DEFAULTS, **adaptive}
    head = [n, float(forces), float(parameters), g, Ts, theta, gate, resync_after, hold_nis, partial, significance,
            freeze_after, rest_speed, float(irw), float(adapt), a["adapt_alpha"], a["adapt_z0"], a["adapt_attack"],
            a["adapt_release"], a["adapt_max"], a["adapt_window"], a["gate_rate"] if gate_adaptive else 0.0,
            float(adapt_R), a["R_rate"], a["R_clip"], a["R_floor"], winsorized_moment(a["R_clip"]),
            winsorized_moment(3.0), a["adapt_after"], a["adapt_alpha_slow"]]
    parts = [np.array(head, float), theta_nominal, lower, upper, np.asarray(force_intensity, float), Qn, R, W, P0]
    return np.ascontiguousarray(np.concatenate([np.asarray(p, float).ravel() for p in parts]))


@njit
def garrote(theta, P, t0, th_nom, k):
    """theta_c = nominal + delta max(0, 1 - (k sd / delta)^2) per parameter, delta = theta -
    nominal, sd from P's diagonal at rows t0.. (0 while |delta| is within k sd)."""
    out = th_nom.copy()
    for i in range(N_THETA):
        ksd = k * math.sqrt(max(P[t0 + i, t0 + i], 0.0))
        delta = theta[i] - th_nom[i]
        if abs(delta) > ksd:
            out[i] += delta * (1.0 - (ksd / delta) ** 2)
    return out


@njit
def _jacobian(z, force, th, g, n, nd, irw, npar, t0):
    """F = dz'/dz (n, n) at z: the physical block (eq. 16), the d columns g(x), d' = dd with
    ``irw``, the theta columns -M^-1 Y(q, v, q'')."""
    x = z[:8]
    F = np.zeros((n, n))
    if nd:  # A and B straight into their blocks of F
        jacobians_into(x, force, th, g, F[:8, :8], F[:8, 8:12])
        if irw:
            for j in range(4):
                F[8 + j, 12 + j] = 1.0
    else:
        jacobians_into(x, force, th, g, F[:8, :8], np.zeros((8, 4)))
    if npar:
        J = accelerations_theta_jacobian(x, force, th, g)
        for i in range(4):
            F[2 * i + 1, t0:t0 + N_THETA] = J[i]
    return F


@njit
def _force_noise(P, Qn, lam, nf):
    """P + Qn with the force rows' noise scaled by lambda per joint (the d and dd rows of
    joint j by sqrt(lambda_j) each): the intensity the adaptation chose."""
    out = P + Qn
    if nf == 0:
        return out
    s = np.sqrt(lam)
    for a in range(nf):
        for b in range(nf):
            out[8 + a, 8 + b] += Qn[8 + a, 8 + b] * (s[a % 4] * s[b % 4] - 1.0)
    return out


@njit
def _window_noise(P, qj, dlam, T, irw):
    """P plus the force noise a rise dlam of the intensity would have added over T seconds
    (the filter opens at once, as if it had run at the new intensity for that long)."""
    for j in range(4):
        w = qj[j] * dlam[j]
        if irw:
            P[8 + j, 8 + j] += w * T**3 / 3.0
            P[8 + j, 12 + j] += w * T**2 / 2.0
            P[12 + j, 8 + j] += w * T**2 / 2.0
            P[12 + j, 12 + j] += w * T
        else:
            P[8 + j, 8 + j] += w * T


@njit
def _hinf_correction(P0, K0, W8, theta_h):
    """(K, P, ok): eq. (103)'s P = (P0^-1 - theta_h W)^-1 = G P0, K = G K0, G = (I - theta_h
    P0 W)^-1, for W zero outside the 8 x 8 state block: I - theta_h P0 W is block lower
    triangular, so G = [[G8, 0], [theta_h P0_r8 W8 G8, I]], G8 = (I - theta_h P0_88 W8)^-1.
    P0^-1 - theta_h W > 0 (section 5.2) holds iff I - theta_h L^T W8 L > 0, P0_88 = L L^T
    (Schur complement); ok False where it does not (the caller keeps K0, P0)."""
    n, m = K0.shape
    P88, L, T = P0[:8, :8].copy(), np.zeros((8, 8)), np.empty((8, 8))
    if not cholesky_into(P88, L):
        return K0, P0, False
    LtWL = mm(L.T, mm(W8, L))
    for i in range(8):
        for j in range(8):
            T[i, j] = (1.0 if i == j else 0.0) - theta_h * LtWL[i, j]
    if not cholesky_into(T, LtWL):
        return K0, P0, False
    G8inv = -theta_h * mm(P88, W8)
    XK = np.empty((8, n + m))  # G8 [P0_8*, K0_8*], by one solve
    for i in range(8):
        G8inv[i, i] += 1.0
        XK[i, :n], XK[i, n:] = P0[i], K0[i]
    if not lu_solve_into(G8inv, XK):  # G8 singular
        return K0, P0, False
    lower = mm(theta_h * mm(P0[8:, :8], W8), XK)
    K, P = np.empty_like(K0), np.empty((n, n))
    K[:8], P[:8] = XK[:, n:], XK[:, :n]
    K[8:], P[8:] = K0[8:] + lower[:, n:], P0[8:] + lower[:, :n]
    return K, P, True


@njit
def step(cfg, mem, y, u, out):
    """One sample: the memory of the last update, y(t_k) and the torque u the actuators applied
    over the last period in; into ``out`` (:func:`out_size`): the memory after the update
    (:func:`memory_layout`), then theta_hat (9, theta_c: the garrote of the estimate at
    ``significance`` standard deviations, none at 0; the nominal parameters without
    ``parameters``), d_hat (4, at the period's midpoint; zeros without ``forces``) and x_hat
    (8) in Drake's [q; v] (inside, z is in the paper's order, eq. 11).

    Beside eq. (103)-(104): a NaN or Inf channel is rejected, a sample without a finite
    channel is a dropout (predict only), a channel bit-identical for ``freeze_after`` samples
    is frozen (rejected), a finite channel whose innovation exceeds ``gate`` standard
    deviations of S (plus, with the adaptive gate, the innovation power S does not explain)
    is gated, unless gated ``resync_after`` times in a row; theta does not move while the NIS
    exceeds ``hold_nis``, moves by ``partial`` of its correction otherwise, only p4 at rest
    (every joint slower than ``rest_speed``), and stays within its bounds with M positive
    definite (else the prior's); a step whose arithmetic breaks down restarts from the
    measured positions with P0 and the nominal parameters.

    The adaptive parts (each off unless configured):
    - ``irw``: d is an integrated random walk (d' = dd, dd' = w), so a ramp or a sine is
      followed without the lag of a random walk;
    - ``adapt``: the force noise's intensity lambda_j follows the innovations: with m_j the
      EWMA (weight alpha) of joint j's innovation (clipped at the gate) and
      z_j^2 = m_j^2 (2 - alpha) / (alpha S_jj) (~chi^2_1 for white innovations), log lambda_j
      rises by attack (z_j^2 - z0^2) / z0^2 while z_j > z0 and falls by Ts / release
      otherwise, within [0, log adapt_max]; z_j^2 is the larger of that of the fast EWMA and
      of a slow one (weight ``adapt_alpha_slow``, 0: none), which finds the small persistent
      bias of a mismatch just above what the fast one's noise hides (m2 +1 % to +3 %, seeds
      0-3 of setpoint3/5: at most 1.2e-5 against 2.9e-5 with the fast EWMA alone, which
      opened late); quiet (the nominal run's low torque noise) until
      the innovations show a force the model lacks, then fast; a rise also adds the force
      noise of ``adapt_window`` seconds at the new intensity to P; with ``adapt_R`` it rises
      only once the noise estimate has ``adapt_after`` samples;
    - ``adapt_R``: the noise variance per channel from the third difference of y,
      e = (y_k - 3 y_k-1 + 3 y_k-2 - y_k-3) / sqrt(20) (white noise: var e = sigma^2; the
      motion adds Ts^3 times the third derivative / sqrt(20)), winsorized at ``R_clip`` sigma
      (bias kappa_R), averaged (a running mean for the first 1/R_rate samples, then an EWMA);
      the stated R is its prior;
    - ``gate_rate`` > 0: the gate's scale is S + s2, s2 the EWMA of the innovation power
      beyond S (winsorized at 3 sigma of the scale): a disturbance that grows sample by
      sample widens the gate instead of being gated as a spike."""
    n = int(cfg[0])
    nd, npar = cfg[1] != 0.0, cfg[2] != 0.0
    g, Ts, theta_h, gate, resync_after, hold_nis = cfg[3], cfg[4], cfg[5], cfg[6], cfg[7], cfg[8]
    partial, k_sig, freeze_after, rest_speed = cfg[9], cfg[10], cfg[11], cfg[12]
    irw, adapt = nd and cfg[13] != 0.0, nd and cfg[14] != 0.0
    alpha, z0, attack, release, lmax, window = cfg[15], cfg[16], cfg[17], cfg[18], math.log(cfg[19]), cfg[20]
    gate_rate, adapt_R, R_rate, R_clip, R_floor, kappa_R, kappa_g = (cfg[21], cfg[22] != 0.0, cfg[23], cfg[24],
                                                                      cfg[25], cfg[26], cfg[27])
    adapt_after, alpha_s = cfg[28], cfg[29]
    o, nn = len(HEAD), n * n
    th_nom, lo, hi = cfg[o:o + 9], cfg[o + 9:o + 18], cfg[o + 18:o + 27]
    qj = cfg[o + 27:o + 31]
    o += 31
    Qn = cfg[o:o + nn].reshape((n, n))
    R = cfg[o + nn:o + nn + 16].reshape((4, 4)).copy()
    W8 = cfg[o + nn + 16:o + 2 * nn + 16].reshape((n, n))[:8, :8].copy()
    P0 = cfg[o + 2 * nn + 16:o + 3 * nn + 16].reshape((n, n))
    nf = (8 if irw else 4) if nd else 0  # the force rows: d (4), dd (4) with irw
    t0 = 8 + nf  # the first parameter row

    z_last = mem[0:n]
    P_last = mem[n:n + nn].reshape((n, n))
    c0 = n + nn
    counters, grun, blind = mem[c0:c0 + 10], mem[c0 + 10:c0 + 14], mem[c0 + 14]
    frun, y_last = mem[c0 + 15:c0 + 19], mem[c0 + 19:c0 + 23]
    a0 = c0 + 23
    # the adaptive parts' memory is updated where it will be stored (out: no copies)
    out[a0:a0 + 20] = mem[a0:a0 + 20]
    lam, adapt_m, s2, Rv, R_count = (out[a0:a0 + 4], out[a0 + 4:a0 + 8], out[a0 + 8:a0 + 12], out[a0 + 12:a0 + 16],
                                     out[a0 + 16:a0 + 20])
    y_hist = mem[a0 + 20:a0 + 32]
    out[a0 + 32:a0 + 36] = mem[a0 + 32:a0 + 36]
    adapt_ms = out[a0 + 32:a0 + 36]
    first = counters[0] == 0.0

    # the per-channel scratch in two allocations: runs, innovations, history, lambda before
    scratch = np.zeros(24)
    frun_new, nu, hist_new, lam_prev = scratch[0:4], scratch[4:8], scratch[8:20], scratch[20:24]
    flags = np.zeros((4, 4), np.bool_)
    frozen, fin, use, gated = flags[0], flags[1], flags[2], flags[3]
    for c in range(4):
        if np.isfinite(y[c]) and y[c] == y_last[c]:
            frun_new[c] = frun[c] + 1.0
        frozen[c] = freeze_after > 0 and frun_new[c] >= freeze_after

    # ---- time update (eq. 104, E22); its process noise is added below, once lambda is known
    if first:  # the first sample: no period to propagate over
        zp, Pp = z_last.copy(), P_last.copy()
    else:
        if npar:
            th = garrote(z_last[t0:t0 + 9], P_last, t0, th_nom, k_sig) if blind > 0 else z_last[t0:t0 + 9].copy()
        else:
            th = th_nom.copy()
        force = u.copy()
        if nd:
            force += z_last[8:12]
            if irw:
                force += 0.5 * Ts * z_last[12:16]  # d over the period: its midpoint
        FT = _jacobian(z_last, force, th, g, n, nd, irw, npar, t0)
        FT *= Ts
        # P^- = Phi P Phi^T (+ Qn), Phi = I + D: F is zero below row r (the random walks), so is
        # D, and Phi P Phi^T = P + D P + (D P)^T + D P D^T (P symmetric) needs r-row products only
        r = 12 if irw else 8
        D = mm(FT[:r, :r], FT[:r])  # the products by mm: F's zeros skipped, no BLAS dispatch
        for i in range(r):
            for j in range(n):
                D[i, j] = FT[i, j] + 0.5 * D[i, j]
        DP = mm(D, P_last)
        DPDt = mm(DP, D.T)
        Pp = P_last.copy()
        for i in range(r):
            for j in range(n):
                Pp[i, j] += DP[i, j]
        for i in range(n):
            for j in range(r):
                Pp[i, j] += DP[j, i]
        for i in range(r):
            for j in range(r):
                Pp[i, j] += DPDt[i, j]
        zp = z_last.copy()
        zp[:8] = rk4_step(z_last[:8].copy(), force, th, g, Ts)
        if irw:
            zp[8:12] = z_last[8:12] + Ts * z_last[12:16]

    # ---- the screen's first part: finite and not frozen
    for c in range(4):
        fin[c] = np.isfinite(y[c]) and not frozen[c]
        if fin[c]:
            nu[c] = y[c] - zp[2 * c]

    # ---- the noise variance, online (before the gate, which uses it)
    for c in range(4):
        if adapt_R and fin[c] and np.isfinite(y_hist[c]) and np.isfinite(y_hist[4 + c]) \
                and np.isfinite(y_hist[8 + c]):
            e2 = (y[c] - 3.0 * y_hist[c] + 3.0 * y_hist[4 + c] - y_hist[8 + c]) ** 2 / 20.0
            sample = min(e2, R_clip * R_clip * Rv[c]) / kappa_R
            w = max(1.0 / (R_count[c] + 1.0), R_rate)
            Rv[c] = max(Rv[c] + w * (sample - Rv[c]), R_floor)
            R_count[c] += 1.0
        hist_new[c] = y[c] if fin[c] else np.nan
        hist_new[4 + c] = y_hist[c]
        hist_new[8 + c] = y_hist[4 + c]
    if adapt_R:
        for c in range(4):
            R[c, c] = Rv[c]

    # ---- the force intensity (from this sample's innovation, before its noise is chosen)
    lam_prev[:] = lam
    if adapt:
        for c in range(4):
            z2 = 0.0
            if fin[c]:
                # S of this sample: lambda scales only the force rows, so a position's variance
                # is P^- + Qn there whatever lambda is (no copy of P with the noise added)
                S0 = Pp[2 * c, 2 * c] + (0.0 if first else Qn[2 * c, 2 * c]) + R[c, c]
                cap = gate * math.sqrt(S0)
                clipped = min(max(nu[c], -cap), cap)
                adapt_m[c] += alpha * (clipped - adapt_m[c])
                z2 = adapt_m[c] ** 2 * (2.0 - alpha) / (alpha * S0)
                if alpha_s > 0.0:  # the slow EWMA: a small persistent bias the fast one's noise hides
                    adapt_ms[c] += alpha_s * (clipped - adapt_ms[c])
                    z2 = max(z2, adapt_ms[c] ** 2 * (2.0 - alpha_s) / (alpha_s * S0))
            ell = math.log(lam[c])
            # z2 is calibrated by S, so by the noise estimate: the intensity waits for its first
            # adapt_after samples (their sd ~ sqrt(2 / N): 10 % at 200), else one low early
            # estimate (its first samples winsorized at a too small R) reads as a force: the
            # intensity went to its cap at the start and decayed for seconds (setpoint5, seed 7:
            # 5.1e-6 against 1.9e-6 second-half RMSE)
            if z2 > z0 * z0 and (not adapt_R or R_count[c] >= adapt_after):
                ell += attack * (z2 - z0 * z0) / (z0 * z0)
            else:
                ell -= Ts / release
            lam[c] = math.exp(min(max(ell, 0.0), lmax))
    if not first:
        Pp = _force_noise(Pp, Qn, lam, nf)                                   # P^- += Qn (lambda on d)
        if adapt and window > 0.0:
            rise = np.maximum(lam - lam_prev, 0.0)
            if np.any(rise > 0.0):
                _window_noise(Pp, qj, rise, window, irw)

    # ---- the gate (or resync)
    resync = False
    for c in range(4):
        if fin[c]:
            S_c = Pp[2 * c, 2 * c] + R[c, c]
            scale = S_c + s2[c]
            if abs(nu[c]) > gate * math.sqrt(scale):
                if grun[c] >= resync_after:
                    resync = True
                else:
                    gated[c] = True
            if gate_rate > 0.0:  # the innovation power S does not explain (winsorized)
                excess = max(min(nu[c] ** 2, 9.0 * scale) / kappa_g - S_c, 0.0)
                s2[c] += gate_rate * (excess - s2[c])
        use[c] = fin[c] and not gated[c]
    m = 0
    for c in range(4):
        m += 1 if use[c] else 0
    ch, rows = np.empty(m, np.int64), np.empty(m, np.int64)  # the channels used and their rows of z
    m = 0
    for c in range(4):
        if use[c]:
            ch[m], rows[m] = c, 2 * c
            m += 1
    S = np.empty((m, m))                                                     # S = C P^- C^T + R
    for a in range(m):
        for b in range(m):
            S[a, b] = Pp[rows[a], rows[b]] + R[ch[a], ch[b]]
    nu_u = nu[ch]

    # ---- measurement update (eq. 103)
    theta_ok, reset, projected, held = True, False, False, False
    if m == 0:
        z, P = zp, Pp
    else:
        CP = np.empty((m, n + 1))  # [C P^-, nu]
        for a in range(m):
            CP[a, :n], CP[a, n] = Pp[rows[a]], nu_u[a]
        if lu_solve_into(S, CP):  # S^-1 [C P^-, nu]
            Sinv_nu = CP[:, n].copy()
            K0 = np.ascontiguousarray(CP[:, :n].T)                            # K0 = P^- C^T S^-1
        else:  # a singular S: restart below
            reset = True
            Sinv_nu, K0 = nu_u, np.zeros((n, m))
        nis = 0.0  # by element: numba's @ is a BLAS call, and BLAS is scipy's (26 MiB of a process)
        for a in range(m):
            nis += nu_u[a] * Sinv_nu[a]
        rest = False
        if npar:
            held = nis > hold_nis
            K0[t0:t0 + 9] *= 0.0 if held else partial
            rest = rest_speed > 0.0
            for i in range(4):
                rest = rest and abs(zp[2 * i + 1]) < rest_speed
            if rest:
                for k in range(N_THETA):
                    if k != P4:
                        K0[t0 + k] = 0.0
        Rm = np.empty((m, m))
        for a in range(m):
            for b in range(m):
                Rm[a, b] = R[ch[a], ch[b]]
        # Joseph form (I - K0 C) P^- (I - K0 C)^T + K0 R K0^T = T - (T C^T - K0 R) K0^T,
        # T = (I - K0 C) P^- = P^- - K0 (C P^-), both rank-m updates in place
        P, K0T = Pp.copy(), np.ascontiguousarray(K0.T)
        for i in range(n):
            for a in range(m):
                c, r = K0[i, a], rows[a]
                for j in range(n):
                    P[i, j] -= c * Pp[r, j]
        G = P[:, rows] - mm(K0, Rm)
        for i in range(n):
            for a in range(m):
                c = G[i, a]
                for j in range(n):
                    P[i, j] -= c * K0T[a, j]
        K = K0
        if theta_h > 0.0 and not reset:
            K, P, theta_ok = _hinf_correction(P, K0, W8, theta_h)           # eq. (103)
            if rest:  # the correction mixes the state's rows into theta's: held again
                K = K.copy()
                for k in range(N_THETA):
                    if k != P4:
                        K[t0 + k] = 0.0
        z = zp.copy()
        for i in range(n):
            for a in range(m):
                z[i] += K[i, a] * nu_u[a]
        symmetrize_into(P, P)  # in place: P is this step's
        if npar and not reset:  # bounds and plausibility, else the prior's theta
            tc = np.minimum(np.maximum(z[t0:t0 + 9], lo), hi)
            if np.isnan(tc[0]) or np.isnan(tc[1]) or np.isnan(tc[2]) or np.isnan(tc[4]):
                reset = True
            else:
                if not plausible(tc):
                    tc = zp[t0:t0 + 9].copy()
                projected = np.any(tc != z[t0:t0 + 9])
                z[t0:t0 + 9] = tc
    if not reset:
        reset = not (np.all(np.isfinite(z)) and all_finite(P))
    if reset:  # restart from the measured positions with P0 and the nominal parameters
        z = z_last.copy() if np.all(np.isfinite(z_last)) else np.zeros(n)
        for c in range(4):
            if np.isfinite(y[c]):
                z[2 * c] = y[c]
        if nd:
            z[8:8 + nf] = 0.0
        if npar:
            z[t0:t0 + 9] = th_nom
        P = P0.copy()

    # ---- the new memory and the outputs
    out[0:n] = z
    out[n:n + nn] = P.ravel()
    any_frozen = np.any(frozen)
    all_rejected = not np.any(fin)
    events = np.array([True, np.any(~fin), not theta_ok, np.any(gated), all_rejected and not any_frozen, resync,
                       reset, held, projected, any_frozen])
    for i in range(10):
        out[c0 + i] = counters[i] + (1.0 if events[i] else 0.0)
    for c in range(4):
        out[c0 + 10 + c] = grun[c] + 1.0 if gated[c] else 0.0
        out[c0 + 15 + c] = frun_new[c]
        out[c0 + 19 + c] = y[c]
    out[c0 + 14] = blind + 1.0 if m == 0 else 0.0
    out[a0 + 20:a0 + 32] = hist_new  # lam, adapt_m, s2, Rv, R_count: updated in place above
    msize = a0 + 36
    if npar:
        out[msize:msize + 9] = garrote(z[t0:t0 + 9], P, t0, th_nom, k_sig)
    else:
        out[msize:msize + 9] = th_nom
    if nd:
        out[msize + 9:msize + 13] = z[8:12] + 0.5 * Ts * z[12:16] if irw else z[8:12]
    else:
        out[msize + 9:msize + 13] = 0.0
    out[msize + 13:msize + 17] = z[0:8:2]
    out[msize + 17:msize + 21] = z[1:8:2]
