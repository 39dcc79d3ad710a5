"""The H-infinity attenuation bound of eq. (99)-(100), checked on a simulated run.

Eq. (99) is V' <= -1/2 e'Qe + 1/2 rho^2 |d~|^2; integrated from t0 to t1 (eq. 100):

    2 V(t1) + int e'Qe dt <= 2 V(t0) + rho^2 int |d~|^2 dt.

The realized attenuation of a run is therefore

    gamma^2 = (2 V(t1) - 2 V(t0) + int e'Qe dt) / int |w|^2 dt,

and the bound holds when gamma^2 <= rho^2. Here e = x - x_ref is the true tracking error,
V = 1/2 e'Pe the controller's own Lyapunov function (logged every period), and w the actual
disturbance of the run, in the coordinates of the design (L = I on the state, eq. 84):

* the model mismatch d~ = x'_true(x, u) - x'_nominal(x, u) along the run: zero on the position
  rows, the difference of the accelerations on the velocity rows (the mismatch torque
  M_nominal d~ is reported beside it, in N m or N);
* the measurement noise n(k) the sensor added (4 channels, as the paper's filter models it,
  eq. 103-104), replayed from the sensor's seed.

Only the H-infinity controllers have a (Q, rho, P) for which the bound is a claim; the terms
are computed per run by :func:`attenuation` and written to metrics.json, without a verdict:
over a whole run 2 V(t0) dominates the ratio (negative on every Monte Carlo run), over the
second half it divides two noise floors and flips with the run's length, and w is measured
against the nominal model while the controller acts on the estimated one (issue #23). The
claim is checked where it can fail by :mod:`scara_drake.studies.hinf_norms` (``scara-drake
attenuation``).
"""

from __future__ import annotations

import numpy as np

from scara_drake.base.state import VELOCITY_INDICES


def mismatch(t_x, u, nominal, true):
    """(d~ (N, 4) [rad/s^2 or m/s^2], tau (N, 4) [N m or N]): the acceleration the true robot
    has beyond the nominal model's at the same (x, u), and the torque M_nominal d~ that would
    explain it."""
    x = np.asarray(t_x, dtype=float)
    u = np.asarray(u, dtype=float)
    a_true = true.xdot(x, u)[:, VELOCITY_INDICES]
    a_nominal = nominal.xdot(x, u)[:, VELOCITY_INDICES]
    d = a_true - a_nominal
    tau = np.einsum("nij,nj->ni", nominal.mass_matrix(x[:, 0::2]), d)
    return d, tau


#: samples per block of the per-sample terms: the model's temporaries stay ~10 MB whatever
#: the run's length (at once they were 1.6x the run's logged data: +47 MiB at 120 s)
BLOCK = 8192


def per_sample_terms(x, x_ref, u, Q, nominal, true, block: int = BLOCK):
    """(e'Qe (N,), |d~|^2 (N,), tau^2 (N, 4)) of the run, computed ``block`` samples at a time
    (every value as computed at once: each row is a function of its own sample only)."""
    x, x_ref, u, Q = (np.asarray(a, dtype=float) for a in (x, x_ref, u, Q))
    n = len(x)
    eQe, w_model, tau2 = np.empty(n), np.empty(n), np.empty((n, 4))
    for i in range(0, n, block):
        s = slice(i, min(i + block, n))
        e = x[s] - x_ref[s]
        eQe[s] = np.einsum("ni,ij,nj->n", e, Q, e)
        d, tau = mismatch(x[s], u[s], nominal, true)
        w_model[s] = np.einsum("ni,ni->n", d, d)
        tau2[s] = tau ** 2
    return eQe, w_model, tau2


def _window(t, t0, t1):
    return (t >= t0 - 1e-12) & (t < t1 - 1e-12)


def attenuation(t, x, x_ref, u, V, Q, rho, nominal, true, noise=None, windows=None, block: int = BLOCK) -> dict:
    """The realized attenuation of eq. (100) per window.

    Args:
        t, x, x_ref, u, V: the run's samples (paper order; u[k] held on [t_k, t_k+1), V[k] the
            controller's 1/2 e'Pe at t_k).
        Q (8 x 8), rho: the controller's weights.
        nominal, true: ScaraModel of the controller's model and of the simulated robot.
        noise: (N, 4) the measurement noise added at each sample, or None.
        windows: {name: (t0, t1)}; default: the whole run and its second half.
        block: samples per block of the per-sample terms (:func:`per_sample_terms`).

    Returns {name: {...}} with the terms of eq. (100), gamma^2 = the realized ratio, rho^2,
    ``holds`` (gamma^2 <= rho^2) and ``margin`` = rho^2 / gamma^2 (None when gamma^2 <= 0: the
    error's energy fell by more than the disturbance's could raise it).
    """
    t = np.asarray(t, dtype=float)
    Ts = float(t[1] - t[0]) if len(t) > 1 else 1e-3
    eQe, w_model, tau2 = per_sample_terms(x, x_ref, u, Q, nominal, true, block)
    w_noise = np.zeros(len(t)) if noise is None else np.einsum("ni,ni->n", noise, noise)
    V = np.asarray(V, dtype=float)
    duration = float(t[-1] + Ts)
    windows = windows or {"run": (float(t[0]), duration), "second_half": (duration / 2, duration)}
    rho2 = float(rho) ** 2
    out = {}
    for name, (t0, t1) in windows.items():
        k = _window(t, t0, t1)
        idx = np.flatnonzero(k)
        if idx.size == 0:
            continue
        i0, i1 = idx[0], idx[-1]
        integral_eQe = float(eQe[k].sum() * Ts)
        integral_model = float(w_model[k].sum() * Ts)
        integral_noise = float(w_noise[k].sum() * Ts)
        lhs = 2.0 * V[i1] - 2.0 * V[i0] + integral_eQe
        w2 = integral_model + integral_noise
        gamma2 = lhs / w2 if w2 > 0 else (None if lhs > 0 else 0.0)  # None: no disturbance, yet error
        out[name] = {
            "window_s": [float(t[i0]), float(t[i1] + Ts)],
            "integral_eQe": integral_eQe,
            "two_V_start": float(2.0 * V[i0]),
            "two_V_end": float(2.0 * V[i1]),
            "integral_w2_model": integral_model,
            "integral_w2_noise": integral_noise,
            "rms_mismatch_torque": [float(v) for v in np.sqrt(tau2[k].mean(axis=0))],
            "gamma2": None if gamma2 is None else float(gamma2),
            "rho2": rho2,
            "margin": float(rho2 / gamma2) if gamma2 is not None and gamma2 > 0 else None,
        }
    return out
