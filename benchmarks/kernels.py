"""The numba kernels (scara_drake/kernels.py) beside the numpy/scipy paths they replace.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/kernels.py [--quick] [--json FILE]

Inputs are real: a closed-loop run (setpoint5, measurement noise 1e-5) gives the estimates,
torques and measurements, the numpy filter and the Riccati solver are replayed along it,
and every kernel is called on the same inputs as its numpy counterpart. Per-call times are
medians over repeats of a loop over those inputs (loop overhead included for both paths);
numpy and kernel repeats are interleaved so that a noisy neighbour on a shared core hits
both. The first call of each kernel (compilation, or loading the on-disk cache) is timed
separately, in fresh processes with an empty and then a filled NUMBA_CACHE_DIR.
Accuracy columns: max |kernel - numpy| / max |numpy| over the same inputs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def _per_call(fns, items, repeats):
    """Median per-call time (us) of each fn over ``repeats`` loops over ``items``, the fns'
    repeats interleaved."""
    times = [[] for _ in fns]
    for fn in fns:  # warm up (first calls, caches)
        for args in items[:3]:
            fn(*args)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            for args in items:
                fn(*args)
            times[i].append((time.perf_counter() - t0) / len(items) * 1e6)
    return [float(np.median(t)) for t in times]


# ------------------------------------------------------------------------------ data
def record(duration: float, seed: int = 0):
    """A closed-loop run and the numpy filter/solver replayed along it."""
    from scara_drake import ScaraModel
    from scara_drake.riccati import HinfRiccatiSolver
    from scara_drake.simulate import simulate
    from scara_drake.systems.hinf_controller import default_hinf_weights
    from scara_drake.systems.hinf_kalman_filter import HinfKalmanFilter

    r = simulate(reference="setpoint5", duration=duration, noise_std=1e-5, figures=False, seed=seed)
    rng = np.random.default_rng(seed)
    y = r.x[:, 0::2] + rng.normal(0, 1e-5, (len(r.x), 4))
    u_prev = np.vstack([np.zeros((1, 4)), r.u[:-1]])
    model = ScaraModel()
    kf = HinfKalmanFilter(model)
    Q, R, rho = default_hinf_weights(model)
    solver = HinfRiccatiSolver(Q, R, rho)
    kf_items, ctrl_items = [], []
    x, P = r.x_hat[0].copy(), kf.P0.copy()
    P_c = None
    for k in range(1, len(r.x)):
        x_prior, P_prior = kf.time_update(x, P, u_prev[k])
        use, *_ = kf.screen(x_prior, P_prior, y[k], np.zeros(4))
        kf_items.append((x, P, u_prev[k], y[k], x_prior, P_prior, use))
        x, P, _ = kf.measurement_update(x_prior, P_prior, y[k], channels=use)
        A, B = model.jacobians(r.x_hat[k], u_prev[k])
        if P_c is not None:
            ctrl_items.append((r.x_hat[k], u_prev[k], r.x_ref[k], A, B, P_c))
        P_c = solver.solve(A, B, P_c)
    return dict(model=model, kf=kf, solver=solver, kf_items=kf_items, ctrl_items=ctrl_items, result=r)


def integral_problem(A, B, Q_diag, q_int=10.0):
    A12 = np.zeros((12, 12))
    A12[:8, :8] = A
    A12[8 + np.arange(4), [0, 2, 4, 6]] = 1.0
    return A12, np.vstack([B, np.zeros((4, 4))]), np.r_[Q_diag, np.full(4, q_int)]


# ------------------------------------------------------------------------------ timings
def run_timings(data, repeats: int, n_items: int):
    from scara_drake import kernels as K
    from scara_drake.riccati import HinfRiccatiSolver, lyapunov, solve_hinf_riccati
    from scara_drake.state import split
    from scara_drake.systems.hinf_kalman_filter import rk4_step

    model, kf, solver = data["model"], data["kf"], data["solver"]
    theta, g, Ts = K.theta_from_params(model.params), model.params.g, kf.Ts
    kfi = data["kf_items"][:n_items]
    ci = data["ctrl_items"][:n_items]
    rows = []

    def row(section, name, numpy_fn, kernel_fn, items, accuracy=None, kernel_only=False):
        fns = [kernel_fn] if numpy_fn is None else [numpy_fn, kernel_fn]
        t = _per_call(fns, items, repeats)
        entry = {"section": section, "name": name, "numpy_us": None if numpy_fn is None else t[0],
                 "kernel_us": t[-1]}
        entry["ratio"] = None if numpy_fn is None else t[0] / t[-1]
        if accuracy is not None:
            entry["max_rel_diff"] = float(accuracy)
        rows.append(entry)
        return entry

    # ---------------------------------------------------------------- model
    xu = [(it[0], it[2]) for it in kfi]
    acc = max(_rel(K.xdot(x, u, theta, g), model.xdot(x, u)) for x, u in xu)
    row("model", "xdot (8)", lambda x, u: model.xdot(x, u), lambda x, u: K.xdot(x, u, theta, g), xu, acc)
    acc = max(max(_rel(a, b) for a, b in zip(K.jacobians(x, u, theta, g), model.jacobians(x, u))) for x, u in xu)
    row("model", "jacobians -> A (8x8), B (8x4)", lambda x, u: model.jacobians(x, u),
        lambda x, u: K.jacobians(x, u, theta, g), xu, acc)
    qva = []
    for x, u in xu:
        q, v = split(x)
        qva.append((q, v, model.accelerations(q, v, u)))
    acc = max(_rel(K.inverse_dynamics(q, v, a, theta, g), model.inverse_dynamics(q, v, a)) for q, v, a in qva)
    row("model", "inverse_dynamics (4)", lambda q, v, a: model.inverse_dynamics(q, v, a),
        lambda q, v, a: K.inverse_dynamics(q, v, a, theta, g), qva, acc)
    acc = max(_rel(K.rk4_step(x, u, theta, g, Ts), rk4_step(model, x, u, Ts)) for x, u in xu)
    row("model", "rk4_step (8)", lambda x, u: rk4_step(model, x, u, Ts), lambda x, u: K.rk4_step(x, u, theta, g, Ts),
        xu, acc)
    acc = max(_rel(K.regressor(q, v, a, g) @ theta, model.inverse_dynamics(q, v, a)) for q, v, a in qva)
    row("model", "regressor Y (4x9) [Y theta vs inverse_dynamics]", None, lambda q, v, a: K.regressor(q, v, a, g),
        qva, acc)
    row("model", "d qdd / d theta (4x9)", None, lambda x, u: K.accelerations_theta_jacobian(x, u, theta, g), xu)
    zs = [(np.concatenate([x, np.zeros(4), theta]), u) for x, u in xu]
    row("model", "augmented_jacobians n = 21 (d + theta)", None,
        lambda z, u: K.augmented_jacobians(z, u, theta, g, 1, 1), zs)

    # ---------------------------------------------------------------- Kalman filter
    tu = [(it[0], it[1], it[2]) for it in kfi]
    acc = max(max(_rel(a, b) for a, b in zip(K.kf_time_update(x, P, u, theta, g, Ts, kf.Qn),
                                                 kf.time_update(x, P, u))) for x, P, u in tu)
    row("filter", "time_update (RK4 + Jacobian + Phi P Phi' + Q)", lambda x, P, u: kf.time_update(x, P, u),
        lambda x, P, u: K.kf_time_update(x, P, u, theta, g, Ts, kf.Qn), tu, acc)
    zeros4 = np.zeros(4)
    sc = [(it[4], it[5], it[3]) for it in kfi]
    row("filter", "screen (gating)", lambda xp, Pp, y: kf.screen(xp, Pp, y, zeros4),
        lambda xp, Pp, y: K.kf_screen(xp, Pp, y, kf.Rn, kf.gate, zeros4, kf.resync_after), sc, 0.0)
    mu = [(it[4], it[5], it[3], it[6]) for it in kfi]
    acc = max(max(_rel(a, b) for a, b in zip(K.kf_measurement_update(xp, Pp, y, use, kf.Rn, kf.W, kf.theta)[:2],
                                                 kf.measurement_update(xp, Pp, y, channels=use)[:2]))
              for xp, Pp, y, use in mu)
    row("filter", "measurement_update (information form, theta)",
        lambda xp, Pp, y, use: kf.measurement_update(xp, Pp, y, channels=use),
        lambda xp, Pp, y, use: K.kf_measurement_update(xp, Pp, y, use, kf.Rn, kf.W, kf.theta), mu, acc)

    def kf_numpy(x, P, u, y):
        xp, Pp = kf.time_update(x, P, u)
        use, *_ = kf.screen(xp, Pp, y, zeros4)
        return kf.measurement_update(xp, Pp, y, channels=use)

    def kf_kernel(x, P, u, y):
        return K.kf_step(x, P, u, y, zeros4, False, theta, g, Ts, kf.Qn, kf.Rn, kf.W, kf.theta, kf.gate,
                         kf.resync_after, kf.P0, 0, 0)

    st = [(it[0], it[1], it[2], it[3]) for it in kfi]
    acc = max(max(_rel(a, b) for a, b in zip(kf_kernel(*s)[:2], kf_numpy(*s)[:2])) for s in st)
    row("filter", "KF sample: numpy time+screen+measurement vs kf_step", kf_numpy, kf_kernel, st, acc)
    kcfg = K.kf_config(Ts, kf.theta, kf.gate, kf.resync_after, kf.Qn, kf.Rn, kf.W, kf.P0, theta, g)
    kout, kx, kP, _, _ = K.kf_out(8)

    def kf_hot(x, P, u, y):
        K.kf_step_into(kcfg, x, P, u, y, zeros4, False, kout)
        return kx, kP

    acc = max(max(_rel(a, b) for a, b in zip(kf_hot(*s), kf_numpy(*s)[:2])) for s in st)
    kf_row = row("filter", "KF sample: numpy vs kf_step_into (packed constants, output buffer)", kf_numpy, kf_hot,
                 st, acc)
    for nd, npar in ((1, 0), (0, 1), (1, 1)):
        n = K.augmented_size(nd, npar)
        Qa = np.eye(n) * 1e-6
        Qa[:8, :8] = kf.Qn
        Wa = np.eye(n)
        P0a = np.eye(n) * 1e-4
        items = []
        for x, P, u, y in st:
            z = np.concatenate([x] + ([np.zeros(4)] if nd else []) + ([theta] if npar else []))
            Pa = P0a.copy()
            Pa[:8, :8] = P
            items.append((z, Pa, u, y))
        row("filter", f"kf_step augmented n = {n} ({'d' if nd else ''}{'+' if nd and npar else ''}"
            f"{'theta' if npar else ''})", None,
            lambda z, Pa, u, y, nd=nd, npar=npar, Qa=Qa, Wa=Wa, P0a=P0a: K.kf_step(
                z, Pa, u, y, zeros4, False, theta, g, Ts, Qa, kf.Rn, Wa, kf.theta, kf.gate, kf.resync_after, P0a,
                nd, npar), items)

    # ---------------------------------------------------------------- Riccati
    s = solver
    lyap = {}
    for n in (8, 12):
        items = []
        s12 = None
        if n == 12:
            _, _, Qd = integral_problem(ci[0][3], ci[0][4], np.diag(s.Q))
            s12 = HinfRiccatiSolver(Qd, s.R, s.rho, n=12)
        P12 = None
        for _, _, _, A, B, P in ci:
            if n == 12:
                A, B, _ = integral_problem(A, B, np.diag(s.Q))
                P12 = solve_hinf_riccati(A, B, s12.Q, s12.R, s12.rho) if P12 is None else s12.solve(A, B, P12)
                P, sv = P12, s12
            else:
                sv = s
            S = sv.quadratic_term(B)
            items.append((A - S @ P, -sv.Q - P @ S @ P))
        items = items[: max(20, n_items // 4)]
        ref = [lyapunov(F, C) for F, C in items]
        acc_s = max(_rel(K.lyapunov_schur(F, C)[0], 0.5 * (X + X.T)) for (F, C), X in zip(items, ref))
        acc_k = max(_rel(K.lyapunov_kron(F, C)[0], 0.5 * (X + X.T)) for (F, C), X in zip(items, ref))
        acc_l = max(_rel(K.lyapunov_lapack(F, C)[0], X) for (F, C), X in zip(items, ref))
        lyap[n] = [row("riccati", f"lyapunov n = {n} (whole): riccati.lyapunov vs own real Schur (used > 8 states)",
                       lyapunov, K.lyapunov_schur, items, acc_s),
                   row("riccati", f"lyapunov n = {n} (whole): riccati.lyapunov vs Kronecker LU "
                       f"({n * (n + 1) // 2} unknowns; used <= 8)", lyapunov, K.lyapunov_kron, items, acc_k),
                   row("riccati", f"lyapunov n = {n} (whole): riccati.lyapunov vs LAPACK dgees+dtrsyl in numba",
                       lyapunov, K.lyapunov_lapack, items, acc_l)]
        if n == 12:
            nk = []
            P12 = None
            for _, _, _, A, B, _ in ci[: max(20, n_items // 4)]:
                A, B, _ = integral_problem(A, B, np.diag(s.Q))
                if P12 is not None:
                    nk.append((A, B, P12))
                P12 = solve_hinf_riccati(A, B, s12.Q, s12.R, s12.rho) if P12 is None else s12.solve(A, B, P12)
            acc = 0.0
            for A, B, P in nk:
                P_ref = s12.solve(A, B, P)
                Pk, Kk = K.riccati_warm(A, B, s12.Rinv, s12.LLt_rho2, s12.Q, s12._Q_norm, P, s12.newton_tol,
                                        s12.max_newton, K.LYAP_AUTO)[:2]
                acc = max(acc, _rel(Pk, P_ref), _rel(Kk, s12.gain(B, P_ref)))
            row("riccati", "warm solve n = 12: HinfRiccatiSolver.solve vs riccati_warm",
                lambda A, B, P, s12=s12: s12.solve(A, B, P),
                lambda A, B, P, s12=s12: K.riccati_warm(A, B, s12.Rinv, s12.LLt_rho2, s12.Q, s12._Q_norm, P,
                                                        s12.newton_tol, s12.max_newton, K.LYAP_AUTO), nk, acc)

    nk = [(A, B, P) for _, _, _, A, B, P in ci]
    nkS = [(A, s.quadratic_term(B), P) for A, B, P in nk]
    acc = max(_rel(K.newton_kleinman(A, S, s.Q, s._Q_norm, P, s.newton_tol, s.max_newton, K.LYAP_AUTO)[0],
                   s._newton(A, S, P)[0]) for A, S, P in nkS)
    row("riccati", "Newton-Kleinman n = 8 (warm): _newton vs newton_kleinman (6 + 2, AUTO)",
        lambda A, S, P: s._newton(A, S, P),
        lambda A, S, P: K.newton_kleinman(A, S, s.Q, s._Q_norm, P, s.newton_tol, s.max_newton, K.LYAP_AUTO),
        nkS, acc)
    for method, label in ((K.LYAP_SCHUR, "Schur"), (K.LYAP_KRON, "Kronecker")):
        acc = max(_rel(K.newton_kleinman(A, S, s.Q, s._Q_norm, P, s.newton_tol, s.max_newton, method)[0],
                       s._newton(A, S, P)[0]) for A, S, P in nkS)
        row("riccati", f"  the same, every component by {label}", None,
            lambda A, S, P, method=method: K.newton_kleinman(A, S, s.Q, s._Q_norm, P, s.newton_tol, s.max_newton,
                                                             method), nkS, acc)
    its = [int(K.newton_kleinman(A, S, s.Q, s._Q_norm, P, s.newton_tol, s.max_newton, K.LYAP_AUTO)[2])
           for A, S, P in nkS]
    newton_iterations = {int(k): its.count(k) for k in sorted(set(its))}
    row("riccati", "certificate (2 Cholesky): _certified vs riccati_certified", lambda A, B, P: s._certified(A, B, P),
        lambda A, B, P: K.riccati_certified(A, B, s.Rinv, P), nk, 0.0)

    def warm(A, B, P):
        return K.riccati_warm(A, B, s.Rinv, s.LLt_rho2, s.Q, s._Q_norm, P, s.newton_tol, s.max_newton, K.LYAP_AUTO)

    acc = 0.0
    statuses = {0: 0, 1: 0, 2: 0}
    for A, B, P in nk:
        P_ref = s.solve(A, B, P)
        Pk, Kk, status, _ = warm(A, B, P)
        statuses[int(status)] += 1
        acc = max(acc, _rel(Pk, P_ref), _rel(Kk, s.gain(B, P_ref)))
    row("riccati", "warm solve n = 8 + gain: solve + gain vs riccati_warm",
        lambda A, B, P: s.gain(B, s.solve(A, B, P)), warm, nk, acc)

    # ---------------------------------------------------------------- controller
    from scara_drake.systems.hinf_controller import NonlinearHinfController

    ctrl = NonlinearHinfController(model)
    rng = np.random.default_rng(3)
    cu = [(x_hat, u_prev, x_ref, rng.normal(0, 1, 4), rng.normal(0, 1, 4), P) for x_hat, u_prev, x_ref, _, _, P in ci]

    def ctrl_numpy(x_hat, u_prev, x_ref, a_ref, a_prev, P):
        A, B = model.jacobians(x_hat, u_prev)
        P = s.solve(A, B, P)
        K_ = s.gain(B, P)
        e = x_hat - x_ref
        u = -K_ @ e + ctrl.feedforward(x_ref, a_ref, a_prev)
        u = u if np.all(np.isfinite(u)) else u_prev.copy()
        clipped = np.clip(u, -ctrl.u_limit, ctrl.u_limit)
        return clipped, 0.5 * e @ P @ e, P

    def ctrl_kernel(x_hat, u_prev, x_ref, a_ref, a_prev, P):
        A, B, P, K_, status, _ = K.controller_linearize_solve(x_hat, u_prev, P, theta, g, s.Rinv, s.LLt_rho2, s.Q,
                                                              s._Q_norm, s.newton_tol, s.max_newton, K.LYAP_AUTO)
        if status != K.RICCATI_ACCEPTED:
            P, K_ = K.riccati_solve(s, A, B, P)
        u, V, _, _ = K.controller_output(x_hat, x_ref, a_ref, a_prev, u_prev, K_, P, theta, g, Ts, ctrl.u_limit,
                                         True, True)
        return u, V, P

    acc = max(max(_rel(a, b) for a, b in zip(ctrl_kernel(*c), ctrl_numpy(*c))) for c in cu)
    row("controller", "controller update: numpy (jacobians+solve+gain+ff) vs 2 kernels", ctrl_numpy, ctrl_kernel,
        cu, acc)
    step = K.ControllerStep(s, theta, g, Ts, ctrl.u_limit)
    K_prev = np.zeros((4, 8))

    def ctrl_hot(x_hat, u_prev, x_ref, a_ref, a_prev, P):
        u, V, _, P, _, _, _ = step.step(x_hat, x_ref, a_ref, a_prev, u_prev, P, K_prev)
        return u, V, P

    acc = max(max(_rel(a, b) for a, b in zip(ctrl_hot(*c), ctrl_numpy(*c))) for c in cu)
    ctrl_row = row("controller", "controller update: numpy vs ControllerStep (controller_step_into)", ctrl_numpy,
                   ctrl_hot, cu, acc)
    cfg, out = step.cfg, step.out
    row("controller", "controller_step_into alone (no Python wrapper)", None,
        lambda x_hat, u_prev, x_ref, a_ref, a_prev, P: K.controller_step_into(cfg, x_hat, x_ref, a_ref, a_prev,
                                                                              u_prev, P, K_prev, out), cu)
    kf_row["in_total"] = ctrl_row["in_total"] = True
    rows.append(total_row(rows))
    return rows, {"riccati_warm_status_counts": statuses, "newton_iterations_per_solve": newton_iterations}


# ------------------------------------------------------------------------------ first calls
_FIRST_CALLS = r'''
import json, sys, time
t0 = time.perf_counter()
import numpy as np
import scara_drake
t1 = time.perf_counter()
import numba
t2 = time.perf_counter()
import scara_drake.kernels as K
t3 = time.perf_counter()
th = np.array([1.39, 0.89, 0.32, 2.5, 1.25e-3, 1.0, 0.5, 2.0, 0.01])
x, u, P8 = np.full(8, 0.1), np.ones(4), np.eye(8) * 1e-3
A, B = np.eye(8) * -1.0, np.ones((8, 4))
calls = {
    "xdot": lambda: K.xdot(x, u, th, 9.81),
    "jacobians": lambda: K.jacobians(x, u, th, 9.81),
    "inverse_dynamics": lambda: K.inverse_dynamics(u, u, u, th, 9.81),
    "rk4_step": lambda: K.rk4_step(x, u, th, 9.81, 1e-3),
    "regressor": lambda: K.regressor(u, u, u, 9.81),
    "accelerations_theta_jacobian": lambda: K.accelerations_theta_jacobian(x, u, th, 9.81),
    "kf_step": lambda: K.kf_step(x, P8, u, u, np.zeros(4), False, th, 9.81, 1e-3, P8, np.eye(4) * 1e-8, np.eye(8),
                                 0.01, 10.0, 5, P8, 0, 0),
    "kf_measurement_update": lambda: K.kf_measurement_update(x, P8, u, np.ones(4, np.bool_), np.eye(4), np.eye(8), 0.0),
    "riccati_warm": lambda: K.riccati_warm(A, B, np.eye(4), np.eye(8), np.eye(8), 1.0, np.eye(8), 1e-6, 6,
                                           K.LYAP_AUTO),
    "controller_linearize_solve": lambda: K.controller_linearize_solve(x, u, np.eye(8), th, 9.81, np.eye(4), np.eye(8),
                                                                       np.eye(8), 1.0, 1e-6, 6, K.LYAP_AUTO),
    "controller_output": lambda: K.controller_output(x, x, u, u, u, np.ones((4, 8)), P8, th, 9.81, 1e-3, u, True,
                                                     True),
    "warm_up (kf_step_into, controller_step_into, controller_output_into; writeable + read-only)": K.warm_up,
}
first = {}
for name, fn in calls.items():
    t = time.perf_counter()
    fn()
    first[name] = time.perf_counter() - t
t4 = time.perf_counter()
for fn in calls.values():
    fn()
print(json.dumps({"import_scara_drake_s": t1 - t0, "import_numba_s": t2 - t1, "import_kernels_s": t3 - t2,
                  "first_calls_s": first, "all_first_calls_s": t4 - t3}))
'''


def first_calls():
    """Fresh processes: compile with an empty cache, then load the filled cache (twice)."""
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(ROOT))
        for label in ("compile (empty cache)", "cache load", "cache load again"):
            p = subprocess.run([sys.executable, "-c", _FIRST_CALLS], env=env, capture_output=True, text=True,
                               check=True)
            out[label] = json.loads(p.stdout)
    return out


# ------------------------------------------------------------------------------ main
def total_row(rows):
    parts = [r for r in rows if r.get("in_total")]
    total = {"section": "total", "name": "KF + controller per sample (the two hot-path rows)",
             "numpy_us": sum(r["numpy_us"] for r in parts), "kernel_us": sum(r["kernel_us"] for r in parts)}
    total["ratio"] = total["numpy_us"] / total["kernel_us"]
    return total


def combine(passes):
    """Per row: the smallest median over the passes (and the largest, for the spread)."""
    rows = []
    for versions in zip(*passes):
        if versions[0]["section"] == "total":
            rows.append(total_row(rows))
            continue
        r = dict(versions[0])
        for key in ("numpy_us", "kernel_us"):
            vals = [v[key] for v in versions if v[key] is not None]
            r[key] = min(vals) if vals else None
            r[key + "_max"] = max(vals) if vals else None
        r["ratio"] = None if r["numpy_us"] is None else r["numpy_us"] / r["kernel_us"]
        rows.append(r)
    return rows


def format_rows(rows):
    lines = [f"{'kernel':<86}{'numpy us':>18}{'kernel us':>18}{'ratio':>8}{'max rel diff':>14}"]
    section = None
    for r in rows:
        if r["section"] != section:
            section = r["section"]
            lines.append(f"-- {section}")
        def cell(key, r=r):
            if r[key] is None:
                return "-"
            top = r.get(key + "_max")
            return f"{r[key]:.2f}" + (f" [{top:.1f}]" if top is not None else "")

        ratio = "-" if r["ratio"] is None else f"{r['ratio']:.1f}x"
        acc = f"{r['max_rel_diff']:.1e}" if "max_rel_diff" in r else "-"
        lines.append(f"{r['name']:<86}{cell('numpy_us'):>18}{cell('kernel_us'):>18}{ratio:>8}{acc:>14}")
    return "\n".join(lines)


def format_first(fc):
    names = list(next(iter(fc.values()))["first_calls_s"])
    lines = [f"{'first call [ms]':<32}" + "".join(f"{label:>24}" for label in fc)]
    names = [n for n in names if not n.startswith("warm_up")] + [n for n in names if n.startswith("warm_up")]
    for key, label in (("import_scara_drake_s", "import scara_drake"), ("import_numba_s", "import numba"),
                       ("import_kernels_s", "import scara_drake.kernels")):
        lines.append(f"{label:<32}" + "".join(f"{v[key] * 1e3:>24.1f}" for v in fc.values()))
    for name in names:
        label = "warm_up() (hot path)" if name.startswith("warm_up") else name
        lines.append(f"{label:<32}" + "".join(f"{v['first_calls_s'][name] * 1e3:>24.1f}" for v in fc.values()))
    lines.append(f"{'all first calls':<32}" + "".join(f"{v['all_first_calls_s'] * 1e3:>24.1f}" for v in fc.values()))
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="fewer samples and repeats")
    parser.add_argument("--duration", type=float, default=None, help="closed-loop seconds to record")
    parser.add_argument("--runs", type=int, default=3,
                        help="timing passes; each row reports the smallest median over the passes (the least "
                             "disturbed one on a shared machine) and the largest in brackets")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if os.environ.get("OPENBLAS_NUM_THREADS") != "1":
        print("note: set OPENBLAS_NUM_THREADS=1 for these timings", file=sys.stderr)
    duration = args.duration or (0.3 if args.quick else 1.0)
    repeats, n_items = (7, 100) if args.quick else (25, 400)
    fc = first_calls()
    data = record(duration)
    passes = [run_timings(data, repeats, n_items) for _ in range(max(1, args.runs))]
    rows, extra = combine([p[0] for p in passes]), passes[0][1]
    print(f"per call, median of {repeats} loops over {min(n_items, len(data['kf_items']))} samples of a "
          f"setpoint5 closed-loop run, smallest of {len(passes)} passes [largest] "
          f"(OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')})")
    print(format_rows(rows))
    print(f"riccati_warm status counts along the run (0 accepted, 1 validate, 2 fallback): "
          f"{extra['riccati_warm_status_counts']}; Newton iterations per solve: "
          f"{extra['newton_iterations_per_solve']}")
    print()
    print(format_first(fc))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "first_calls": fc, **extra}, indent=1))


if __name__ == "__main__":
    main()
