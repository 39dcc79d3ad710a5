"""scara_drake.kernels (numba) against the numpy/scipy paths they replace.

Every comparison is relative to the size of the reference, max |ours - theirs| / max |theirs|,
and bounded at 1e-12 (the issue's requirement); the measured values are in the docstrings.
Central differences (for the derivatives that have no numpy counterpart) are bounded at 1e-6.
The closed loop with kernels is compared with the numpy loop at the end.
"""

import os
import subprocess
import sys

import numpy as np
import pytest

from scara_drake import ScaraModel, ScaraParameters
from scara_drake import kernels as K
from scara_drake.crosscheck import random_states
from scara_drake.fastpath import numba_available
from scara_drake.riccati import PRINTED_INPUT_FACTOR, HinfRiccatiSolver, lyapunov, solve_hinf_riccati
from scara_drake.state import split
from scara_drake.systems.baselines import ComputedTorqueController
from scara_drake.systems.flatness_controller import FlatnessController
from scara_drake.systems.hinf_controller import E_VELOCITY, NonlinearHinfController, default_hinf_weights
from scara_drake.systems.hinf_kalman_filter import KF_COUNTERS, HinfKalmanFilter, rk4_step
from scara_drake.tuning import CONSISTENT, hinf_tuning

TOL = 1e-12
N_STATES = 200


def _rel(ours, theirs):
    ours, theirs = np.asarray(ours, float), np.asarray(theirs, float)
    assert ours.shape == theirs.shape
    return np.abs(ours - theirs).max() / max(np.abs(theirs).max(), 1e-300)


PARAMS = {
    "nominal": ScaraParameters.from_urdf(),
}
PARAMS["m2 x 1.6"] = PARAMS["nominal"].scaled(m2=1.6)
PARAMS["payload 2 kg"] = PARAMS["nominal"].with_payload(2.0)


@pytest.fixture(scope="module", params=list(PARAMS))
def case(request):
    params = PARAMS[request.param]
    model = ScaraModel(params)
    xs, us = random_states(params, N_STATES, seed=7)
    return model, K.theta_from_params(params), params.g, xs, us


# ------------------------------------------------------------------------------ model
def test_theta_is_p_and_b():
    p = PARAMS["payload 2 kg"]
    assert np.array_equal(K.theta_from_params(p), np.r_[p.p, p.b])


def test_model_terms_equal_scara_model(case):
    model, theta, g, xs, us = case
    worst = {}
    for x, u in zip(xs, us):
        q, v = split(x)
        a = model.accelerations(q, v, u)
        pairs = {
            "accelerations": (K.accelerations(x, u, theta, g), a),
            "xdot": (K.xdot(x, u, theta, g), model.xdot(x, u)),
            "mass_matrix": (K.mass_matrix(q, theta), model.mass_matrix(q)),
            "mass_matrix_inverse": (K.mass_matrix_inverse(q, theta), model.mass_matrix_inverse(q)),
            "inverse_dynamics": (K.inverse_dynamics(q, v, a, theta, g), model.inverse_dynamics(q, v, a)),
        }
        A, B = model.jacobians(x, u)
        Ak, Bk = K.jacobians(x, u, theta, g)
        pairs["A"], pairs["B"] = (Ak, A), (Bk, B)
        for name, (ours, theirs) in pairs.items():
            worst[name] = max(worst.get(name, 0.0), _rel(ours, theirs))
    assert max(worst.values()) <= TOL, worst


def test_regressor_is_linear_in_theta(case):
    """Y(q, v, a, g) theta = M a + C + G + d~ for the parameters of the model (incl. the
    perturbed ones), and Y does not depend on theta."""
    model, theta, g, xs, us = case
    rng = np.random.default_rng(1)
    worst = 0.0
    for x in xs:
        q, v = split(x)
        a = rng.uniform(-50, 50, 4)
        Y = K.regressor(q, v, a, g)
        assert Y.shape == (4, 9)
        tau = model.mass_matrix(q) @ a + model.coriolis(q, v) + model.gravity(q) + model.friction(v)
        worst = max(worst, _rel(Y @ theta, tau), _rel(Y @ theta, model.inverse_dynamics(q, v, a)))
    assert worst <= TOL


def test_acceleration_theta_jacobian_equals_central_differences(case):
    model, theta, g, xs, us = case
    worst = 0.0
    d = np.array([0.5, -0.2, 3.0, 0.01])
    for x, u in zip(xs[:50], us[:50]):
        J = K.accelerations_theta_jacobian_d(x, u, d, theta, g)
        fd = np.empty((4, 9))
        for k in range(9):
            h = 1e-6 * max(abs(theta[k]), 1e-3)
            tp, tm = theta.copy(), theta.copy()
            tp[k] += h
            tm[k] -= h
            fd[:, k] = (K.accelerations_d(x, u, d, tp, g) - K.accelerations_d(x, u, d, tm, g)) / (2 * h)
        # -M^-1 Y(q, v, q'') by numpy
        q, v = split(x)
        qdd = model.accelerations(q, v, u + d)
        ref = -model.mass_matrix_inverse(q) @ K.regressor(q, v, qdd, g)
        assert _rel(J, ref) <= TOL
        assert np.allclose(K.accelerations_theta_jacobian(x, u, theta, g),
                           -model.mass_matrix_inverse(q) @ K.regressor(q, v, model.accelerations(q, v, u), g),
                           rtol=0, atol=TOL * np.abs(ref).max())
        worst = max(worst, np.abs(J - fd).max() / np.abs(J).max())
    assert worst < 1e-6


def test_disturbance_force_enters_like_a_torque(case):
    model, theta, g, xs, us = case
    rng = np.random.default_rng(2)
    for x, u in zip(xs[:50], us[:50]):
        d = rng.normal(0, 2, 4)
        assert _rel(K.xdot_d(x, u, d, theta, g), model.xdot(x, u + d)) <= TOL
        A, B = model.jacobians(x, u + d)
        Ak, Bk = K.jacobians_d(x, u, d, theta, g)
        assert _rel(Ak, A) <= TOL and _rel(Bk, B) <= TOL
        assert _rel(K.rk4_step_d(x, u, d, theta, g, 1e-3), rk4_step(model, x, u + d, 1e-3)) <= TOL


def test_rk4_step_equals_the_filter_propagation(case):
    model, theta, g, xs, us = case
    worst = max(_rel(K.rk4_step(x, u, theta, g, h), rk4_step(model, x, u, h))
                for x, u in zip(xs, us) for h in (1e-3, 5e-4))
    assert worst <= TOL


@pytest.mark.parametrize("nd,npar", [(0, 0), (1, 0), (0, 1), (1, 1)])
def test_augmented_model(nd, npar):
    params = PARAMS["nominal"]
    theta, g = K.theta_from_params(params), params.g
    xs, us = random_states(params, 20, seed=3)
    rng = np.random.default_rng(4)
    n = K.augmented_size(nd, npar)
    assert n == 8 + 4 * nd + 9 * npar
    for x, u in zip(xs, us):
        d = rng.normal(0, 1, 4)
        th = theta * rng.uniform(0.8, 1.2, 9)
        z = np.concatenate([x] + ([d] if nd else []) + ([th] if npar else []))
        d_used = d if nd else np.zeros(4)
        th_used = th if npar else theta
        zdot = K.augmented_xdot(z, u, theta, g, nd, npar)
        assert np.array_equal(zdot[:8], K.xdot_d(x, u, d_used, th_used, g)) and not zdot[8:].any()
        z1 = K.augmented_rk4_step(z, u, theta, g, 1e-3, nd, npar)
        assert np.array_equal(z1[:8], K.rk4_step_d(x, u, d_used, th_used, g, 1e-3))
        assert np.array_equal(z1[8:], z[8:])
        A, B = K.augmented_jacobians(z, u, theta, g, nd, npar)
        assert A.shape == (n, n) and B.shape == (n, 4)
        A8, B8 = K.jacobians_d(x, u, d_used, th_used, g)
        assert np.array_equal(A[:8, :8], A8) and np.array_equal(B[:8], B8) and not B[8:].any()
        fd = np.empty((n, n))
        for k in range(n):
            h = 1e-6 * max(abs(z[k]), 1e-2)
            zp, zm = z.copy(), z.copy()
            zp[k] += h
            zm[k] -= h
            fd[:, k] = (K.augmented_xdot(zp, u, theta, g, nd, npar)
                        - K.augmented_xdot(zm, u, theta, g, nd, npar)) / (2 * h)
        assert np.abs(A - fd).max() <= 1e-6 * np.abs(A).max()
        if nd:  # d x'/d d = M^-1 = B
            assert np.array_equal(A[:8, 8:12], B8)


# ------------------------------------------------------------------------------ linear algebra
def test_inverse_and_cholesky_equal_numpy():
    rng = np.random.default_rng(5)
    for n in (1, 3, 4, 8, 12, 21):
        G = rng.normal(size=(n, n))
        M = G @ G.T + 1e-3 * np.eye(n)
        inv, ok = K.inv(M)
        assert ok and _rel(inv, np.linalg.inv(M)) < 1e-10  # cond(M) up to ~1e5 here
        assert K.cholesky_ok(M)
        assert not K.cholesky_ok(M - 2 * np.linalg.eigvalsh(M).max() * np.eye(n))
        G[:, 0] = 0.0
        assert not K.inv(G)[1]  # numpy raises LinAlgError on an exactly singular matrix


# ------------------------------------------------------------------------------ Kalman filter
def test_plausible_equals_the_model():
    """The Cholesky check of the mass matrix equals ScaraModel.plausible (eigvalsh)."""
    model = ScaraModel()
    rng = np.random.default_rng(15)
    seen = set()
    for _ in range(2000):
        th = model.theta_params * rng.uniform(0.05, 5.0, 9) * rng.choice([1.0, 1.0, 1.0, -1.0], 9)
        ok = model.with_theta(th).plausible()
        assert K.plausible(th) == ok
        seen.add(ok)
    assert seen == {True, False}


def _numpy_sample(kf, memory, y, u):
    """What HinfKalmanFilter stores after one sample (step + _update) and its theta_c."""
    z, P, inc, gated_run, blind, frozen_run = kf.step(memory, y, u)
    out = memory.copy()
    view = kf._view(out)
    view["z"][:] = z
    view["P"][:] = P.ravel()
    view["counters"][:] += inc
    view["gated_run"][:] = gated_run
    view["blind"][:] = blind
    view["frozen_run"][:] = frozen_run
    view["y_last"][:] = y
    return out, kf.for_controller(z, P)


def _kf_start(kf, model):
    """(kernel config, numpy memory, x at rest at mid-range, the kernel's out buffer) for a
    filter run that starts at mid-range."""
    memory = kf.CreateDefaultContext().get_discrete_state_vector().value().copy()
    x = np.zeros(8)
    x[0::2] = model.params.q_mid
    memory[kf._slices["z"]][:8] = x
    return K.kf_config(kf), memory, x, np.zeros(K.kf_out_size(kf.n))


FILTERS = {"plain": {}, "parameters": {"parameters": True}, "forces": {"forces": True},
           "parameters+forces": {"parameters": True, "forces": True}}


def _events(k, y, kf):
    """The bad samples of the filter's test run: spikes (gated, then resynced), a NaN
    channel, dropouts (blind: the parameters' prediction at theta_c), a frozen channel, a
    violent stretch (NIS hold) and a diverged covariance (reset)."""
    y = y.copy()
    if 100 <= k < 108:
        y[2] += 0.5                      # a spike: gated 5 times, then resynced
    if k % 53 == 7:
        y[1] = np.nan                    # one channel rejected
    if 200 <= k < 204:
        y[:] = np.nan                    # dropouts
    if 300 <= k < 330:
        y[3] = 0.25                      # frozen (freeze_after = 20)
    if 400 <= k < 403:
        y[0] += 5e-4                     # ~50 sigma: inside the gate, NIS far above hold_nis
    return y


@pytest.mark.parametrize("name", list(FILTERS))
def test_kf_step_equals_the_filter_along_a_run(name):
    """kf_step_into = HinfKalmanFilter.step + for_controller for 500 samples on its own
    outputs (a true robot 30 % heavier, noise 1e-5, the bad samples of _events), sample by
    sample from the numpy memory: z, P, theta_c within 1e-12 relative (measured <= 5e-16 for
    the plain, parameter and force filters) and every counter equal; every counter is
    exercised somewhere over the four filters.

    With parameters and forces together, p4 g and the quill's force d3 act alike (both a
    constant force on the quill) and cond(P) reaches 4e15 after the frozen and violent
    stretches: there K = P C^T S^-1 (S ~ 1e-10) turns rounding at eps max|P| (~25, d3's
    variance) into 1e-10 of z, for any two implementations of the same arithmetic (measured
    2.8e-10 relative at worst, 1e-16 before those stretches); that filter's bound is 1e-9."""
    model = ScaraModel()
    truth = model.with_theta(model.theta_params * np.r_[1.3, 1.3, 1.3, 1.3, 1.0, 1.3, 1.3, 1.3, 1.3])
    kf = HinfKalmanFilter(model, R=1e-10, freeze_after=20, kernels=False, **FILTERS[name])
    cfg, memory, x, out = _kf_start(kf, model)
    msize = memory.size
    rng = np.random.default_rng(16)
    worst = 0.0
    for k in range(500):
        t = 1e-3 * k
        u = np.array([4 * np.sin(3 * t), 2 * np.cos(5 * t), 27 + 5 * np.sin(7 * t), 0.02 * np.sin(11 * t)])
        x = rk4_step(truth, x, u, 1e-3)
        y = _events(k, x[0::2] + rng.normal(0, 1e-5, 4), kf)
        if k == 450:
            memory[kf._slices["P"]] = np.inf  # a diverged covariance: reset
        ref, theta_c = _numpy_sample(kf, memory, y, u)
        K.kf_step_into(cfg, memory, y, u, out)
        c = kf._slices["counters"]
        assert np.array_equal(out[c], ref[c]), (k, dict(zip(KF_COUNTERS, out[c])), dict(zip(KF_COUNTERS, ref[c])))
        for part in ("z", "P", "gated_run", "blind", "frozen_run"):
            s = kf._slices[part]
            worst = max(worst, _rel(out[s], ref[s]) if np.abs(ref[s]).max() > 0 else np.abs(out[s]).max())
        assert np.array_equal(out[kf._slices["y_last"]], ref[kf._slices["y_last"]], equal_nan=True)
        worst = max(worst, _rel(out[msize:msize + 9], theta_c))
        d_hat = out[kf._slices["z"]][8:12] if kf.forces else np.zeros(4)  # the output d_hat: z's d
        assert np.array_equal(out[msize + 9:], d_hat)
        memory = ref
    assert worst <= (1e-9 if name == "parameters+forces" else TOL), worst
    counts = dict(zip(KF_COUNTERS, memory[kf._slices["counters"]]))
    assert counts["updates"] == 500 and counts["resets"] == 1 and counts["gate_resyncs"] >= 1
    assert counts["dropouts"] == 4 and counts["frozen_measurements"] >= 10 and counts["rejected_measurements"] > 10
    if kf.parameters:
        assert counts["parameter_holds"] >= 1


@pytest.mark.parametrize("theta", [0.0, 0.01, 1e9])  # 1e9: P0^-1 - theta W indefinite, theta = 0 used
def test_kf_step_theta_and_projection(theta):
    """The H-infinity correction (eq. 103, by the block-triangular G and the Schur-complement
    positivity check) and the theta = 0 fallback, and the projection of an implausible
    estimate, equal the numpy path."""
    model = ScaraModel()
    kf = HinfKalmanFilter(model, theta=theta, parameters=True, kernels=False)
    cfg = K.kf_config(kf)
    memory = kf.CreateDefaultContext().get_discrete_state_vector().value().copy()
    memory[kf._slices["z"]][:8] = np.r_[0.3, 0.5, 0.8, -0.3, 0.15, 0.05, 0.5, 2.0]
    memory[kf._slices["counters"]][0] = 3
    out = np.zeros(K.kf_out_size(kf.n))
    for y_off, p2 in ((0.0, 1.0), (1e-4, 1.0), (1e-4, 4.9)):  # p2 x 4.9: M indefinite at cos = -1
        mem = memory.copy()
        mem[kf._slices["z"]][8 + 1] *= p2
        y = mem[kf._slices["z"]][0:8:2] + y_off
        ref, theta_c = _numpy_sample(kf, mem, y, np.r_[1.0, 0.5, 25.0, 0.01])
        K.kf_step_into(cfg, mem, y, np.r_[1.0, 0.5, 25.0, 0.01], out)
        assert np.array_equal(out[kf._slices["counters"]], ref[kf._slices["counters"]])
        assert _rel(out[:ref.size], ref) <= TOL and _rel(out[ref.size:ref.size + 9], theta_c) <= TOL
    counts = dict(zip(KF_COUNTERS, ref[kf._slices["counters"]]))
    assert counts["theta_violations"] == (1 if theta == 1e9 else 0)


@pytest.mark.parametrize("name", list(FILTERS))
def test_filter_system_kernel_path_equals_the_numpy_path(name):
    """The LeafSystem with kernels (the ``posterior`` port, ports, update) against
    kernels=False: the outputs x_hat, theta_hat, d_hat and the stored memory over 50 updates;
    the ``posterior`` port, split by its parts as the closed loop's Demultiplexer does, holds
    the same x_hat, theta_hat, d_hat and the memory the update stores."""
    model = ScaraModel()
    x = np.r_[0.3, 0.0, 0.8, 0.0, 0.15, 0.0, 0.5, 0.0]
    systems = [HinfKalmanFilter(model, x0=x, kernels=k, **FILTERS[name]) for k in (True, False)]
    assert systems[0].kernels and not systems[1].kernels
    contexts = [s.CreateDefaultContext() for s in systems]
    rng = np.random.default_rng(17)
    for _ in range(50):
        y, u = x[0::2] + rng.normal(0, 1e-4, 4), np.r_[1.0, 0.5, 25.0, 0.01]
        outs = []
        for s, c in zip(systems, contexts):
            s.GetInputPort("y").FixValue(c, y)
            s.GetInputPort("u").FixValue(c, u)
            outs.append([s.GetOutputPort(p).Eval(c).copy() for p in ("x_hat", "theta_hat", "d_hat")])
            if s.kernels:
                sizes = s.posterior_parts()
                pieces = np.split(s.GetOutputPort("posterior").Eval(c), np.cumsum(list(sizes.values()))[:-1])
                parts = dict(zip(sizes, pieces))
                for i, port in enumerate(("x_hat", "theta_hat", "d_hat")):
                    assert np.array_equal(parts[port], outs[-1][i])
                memory = np.r_[parts["x_hat"], parts["memory_rest"]]
            c.SetDiscreteState(s.EvalUniquePeriodicDiscreteUpdate(c))
            if s.kernels:
                assert np.array_equal(c.get_discrete_state_vector().value(), memory)
        for a, b in zip(*outs):
            assert _rel(a, b) <= TOL if np.abs(b).max() > 0 else not a.any()
        m0, m1 = (c.get_discrete_state_vector().value() for c in contexts)
        assert _rel(m0, m1) <= TOL
        assert systems[0].counters(contexts[0]) == systems[1].counters(contexts[1])


# ------------------------------------------------------------------------------ Riccati
def _integral_problem(A, B, Q, q_int=10.0):
    """n = 12: the 8 error states plus the integrals of the four position errors."""
    A12 = np.zeros((12, 12))
    A12[:8, :8] = A
    A12[8 + np.arange(4), [0, 2, 4, 6]] = 1.0
    B12 = np.vstack([B, np.zeros((4, 4))])
    Q12 = np.zeros((12, 12))
    Q12[:8, :8] = Q
    Q12[8:, 8:] = q_int * np.eye(4)
    return A12, B12, Q12


def _riccati_path(n, count=30, seed=11, coupled=False, consistent=False):
    """(solver, [(A, B, P_guess)]): linearizations along a path, each warm-started from the
    scipy solution at the previous point, as in the controller. ``coupled``: a Q that
    couples the quill to the arm, so that the equation does not split (one component).
    ``consistent``: the default controller's problem (B = E, R = I, input factor 1, the tuned
    Q and rho); else the printed design's (B = g(x), fixed R, factor 2)."""
    model = ScaraModel()
    Q, R, rho = default_hinf_weights(model)
    factor = PRINTED_INPUT_FACTOR
    if consistent:
        tuning = hinf_tuning(model)
        Q, R, rho, factor = np.asarray(tuning.Q, float), np.eye(4), tuning.rho, CONSISTENT
    rng = np.random.default_rng(seed)
    x = np.r_[0.3, 0.5, 0.8, -0.3, 0.15, 0.05, 0.5, 2.0]
    u = np.array([3.0, 1.0, 25.0, 0.05])
    Qd = np.asarray(Q, float)  # the diagonal
    problems = []
    prev = None
    for _ in range(count):
        x = x + rng.normal(0, 0.02, 8)  # ~20 samples of motion apart: a harder warm start
        A, B = model.jacobians(x, u)
        if consistent:
            B = E_VELOCITY
        Qk = np.diag(Qd)
        if coupled:
            Qk = Qk + 0.5 * np.sqrt(np.outer(Qd, Qd)) * (np.arange(8)[:, None] % 2 == np.arange(8) % 2)
        if n == 12:
            A, B, Qk = _integral_problem(A, B, Qk)
        P = solve_hinf_riccati(A, B, Qk, R, rho, input_factor=factor)
        if prev is not None:
            problems.append((A, B, prev))
        prev = P
    solver = HinfRiccatiSolver(Qk, R, rho, n=n, input_factor=factor)
    return solver, problems


@pytest.fixture(scope="module", params=["8", "12", "8 coupled", "8 consistent"])
def riccati_path(request):
    return _riccati_path(int(request.param.split()[0]), coupled="coupled" in request.param,
                         consistent="consistent" in request.param)


def test_riccati_blocks(riccati_path):
    """The quill decouples with the default weights; a coupling Q joins everything."""
    solver, problems = riccati_path
    A, B, _ = problems[0]
    label, count = K.riccati_blocks(A, solver.quadratic_term(B), solver.Q)
    n = len(A)
    if not np.all(solver.Q == np.diag(np.diag(solver.Q))):
        assert count == 1
    elif n == 8:
        assert count == 2 and list(label) == [0, 0, 0, 0, 1, 1, 0, 0]
    else:
        assert count == 2 and list(label) == [0, 0, 0, 0, 1, 1, 0, 0, 0, 0, 1, 0]


def test_quadratic_term_and_gain(riccati_path):
    solver, problems = riccati_path
    for _, B, P in problems:
        S = K.hinf_quadratic_term(B, solver.Rinv, solver.LLt_rho2, solver.input_factor)
        assert _rel(S, solver.quadratic_term(B)) <= TOL
        assert _rel(K.hinf_gain(B, solver.Rinv, P), solver.gain(B, P)) <= TOL


def test_lyapunov_solvers_equal_lapack(riccati_path):
    """Both kernel Lyapunov solvers equal riccati.lyapunov (LAPACK dgees + dtrsyl)."""
    solver, problems = riccati_path
    worst = {"schur": 0.0, "kron": 0.0}
    for A, B, P in problems:
        S = solver.quadratic_term(B)
        F, C = A - S @ P, -solver.Q - P @ S @ P
        X = lyapunov(F, C)
        X_sym = 0.5 * (X + X.T)  # what _newton keeps
        for name, fn in (("schur", K.lyapunov_schur), ("kron", K.lyapunov_kron)):
            Xk, ok = fn(F, C)
            assert ok and np.array_equal(Xk, Xk.T)
            worst[name] = max(worst[name], _rel(Xk, X_sym))
    assert max(worst.values()) <= TOL, worst


def _structured(n=8, seed=13):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    jordan = -np.eye(n) + np.diag(np.ones(n - 1), 1)
    pairs = np.kron(np.eye(n // 2), [[-1.0, 5.0], [-5.0, -1.0]])
    c = np.poly(-np.arange(1.0, n + 1))
    companion = np.zeros((n, n))
    companion[0], companion[1:, :-1] = -c[1:], np.eye(n - 1)
    unstable = rng.normal(size=(n, n))
    unstable -= (np.linalg.eigvals(unstable).real.max() - 3) * np.eye(n)
    return {"diagonal": np.diag(-np.arange(1.0, n + 1)), "Jordan block": jordan, "rotated Jordan": Q @ jordan @ Q.T,
            "repeated complex pairs": pairs, "rotated pairs": Q @ pairs @ Q.T, "companion": companion,
            "unstable but solvable": unstable, "triangular": -np.triu(rng.random((n, n))) - np.eye(n),
            "scaled 1e6": 1e6 * rng.normal(size=(n, n)) - 1e7 * np.eye(n), "1x1": -np.eye(1) * 3.0,
            "2x2": np.array([[-1.0, 3.0], [-2.0, -0.5]]), "3x3": Q[:3, :3] - 2 * np.eye(3)}


@pytest.mark.parametrize("name", list(_structured()))
def test_lyapunov_solvers_on_structured_matrices(name):
    """Defective, repeated, very non-normal and unstable-but-solvable F: the QR iteration
    converges and both solvers equal LAPACK's."""
    F = _structured()[name]
    n = len(F)
    C = np.random.default_rng(14).normal(size=(n, n))
    C = C + C.T
    X = lyapunov(F, C)
    for fn in (K.lyapunov_schur, K.lyapunov_kron):
        Xk, ok = fn(F, C)
        assert ok and _rel(Xk, X) <= TOL


def test_lyapunov_solvers_refuse_a_singular_equation():
    """F = 0 (lambda_i + lambda_j = 0): no solution, ok False instead of garbage."""
    for fn in (K.lyapunov_schur, K.lyapunov_kron):
        assert not fn(np.zeros((8, 8)), np.eye(8))[1]
    A = np.full((8, 8), np.nan)  # NaN: not converged, no hang, the caller falls back
    P, conv, _, _ = K.newton_kleinman(A, np.eye(8), np.eye(8), 1.0, np.eye(8), 1e-6, 6, K.LYAP_AUTO)
    assert not conv


@pytest.mark.parametrize("method", [K.LYAP_SCHUR, K.LYAP_KRON, K.LYAP_AUTO])
def test_newton_kleinman_equals_the_solver(riccati_path, method):
    solver, problems = riccati_path
    worst = 0.0
    for A, B, P_guess in problems:
        S = solver.quadratic_term(B)
        solver.max_newton = 6
        P_ref, conv_ref = solver._newton(A, S, P_guess)
        P, conv, iters, ok = K.newton_kleinman(A, S, solver.Q, solver._Q_norm, P_guess, solver.newton_tol,
                                               solver.max_newton, method)
        assert ok and conv == conv_ref
        worst = max(worst, _rel(P, P_ref))
        assert K.riccati_certified(A, B, solver.Rinv, P) == solver._certified(A, B, P_ref)
        r, atp, psp = K.riccati_residual(A, S, solver.Q, P)
        AtP = A.T @ P
        assert r == pytest.approx(np.linalg.norm(AtP + AtP.T + solver.Q - P @ S @ P), rel=1e-6, abs=1e-14 * atp)
    assert worst <= TOL


def test_newton_iterations_stop_as_the_solver(riccati_path):
    """With one iteration allowed from a poor warm start, both report non-convergence."""
    solver, problems = riccati_path
    A, B, P_guess = problems[0]
    S = solver.quadratic_term(B)
    solver.max_newton = 1
    try:
        P_ref, conv_ref = solver._newton(A, S, 1.5 * P_guess)
    finally:
        solver.max_newton = 6
    P, conv, iters, ok = K.newton_kleinman(A, S, solver.Q, solver._Q_norm, 1.5 * P_guess, solver.newton_tol, 1,
                                           K.LYAP_AUTO)
    assert not conv and not conv_ref and iters == 1 and _rel(P, P_ref) <= TOL


def test_certificate_rejects_an_indefinite_or_destabilizing_P(riccati_path):
    solver, problems = riccati_path
    A, B, P = problems[0]
    for bad in (-P, P - 2 * np.linalg.eigvalsh(P).min() * np.eye(len(P)), 1e-6 * P):
        assert K.riccati_certified(A, B, solver.Rinv, bad) == solver._certified(A, B, bad)
    assert not K.riccati_certified(A, B, solver.Rinv, -P)


def test_warm_solve_equals_the_solver(riccati_path):
    """riccati_warm + the Python decisions = HinfRiccatiSolver.solve (P and K)."""
    solver, problems = riccati_path
    worst = 0.0
    statuses = set()
    for A, B, P_guess in problems:
        P_ref = solver.solve(A, B, P_guess)
        P, Kk, status, iters = K.riccati_warm(A, B, solver.Rinv, solver.LLt_rho2, solver.Q, solver._Q_norm,
                                              P_guess, solver.newton_tol, solver.max_newton, K.LYAP_AUTO,
                                              solver.input_factor)
        statuses.add(int(status))
        assert status == K.RICCATI_ACCEPTED  # this path's warm starts are all good
        worst = max(worst, _rel(P, P_ref), _rel(Kk, solver.gain(B, P_ref)))
    assert worst <= TOL
    status = K.riccati_warm(A, B, solver.Rinv, solver.LLt_rho2, solver.Q, solver._Q_norm, -P_guess,
                            solver.newton_tol, solver.max_newton, K.LYAP_AUTO, solver.input_factor)[2]
    assert status == K.RICCATI_FALLBACK


def test_riccati_solve_is_a_drop_in_for_the_solver(riccati_path):
    solver, problems = riccati_path
    twin = HinfRiccatiSolver(solver.Q, solver.R, solver.rho, solver.L, n=len(solver.Q),
                             input_factor=solver.input_factor)
    solver.stats = dict.fromkeys(solver.stats, 0)
    for A, B, P_guess in problems[:10] + [(problems[0][0], problems[0][1], -problems[0][2])]:
        P_ref = solver.solve(A, B, P_guess)
        P, Kk = K.riccati_solve(twin, A, B, P_guess)
        assert _rel(P, P_ref) <= TOL and _rel(Kk, solver.gain(B, P_ref)) <= TOL
    P, _ = K.riccati_solve(twin, A, B, None)  # no warm start: the reference solver
    assert _rel(P, solver.solve(A, B, None)) <= TOL
    assert twin.stats == solver.stats


# ------------------------------------------------------------------------------ controller
def test_feedforward_equals_the_controller():
    model = ScaraModel()
    ctrl = NonlinearHinfController(model, kernels=False)
    theta, g = model.theta_params, model.params.g
    xs, _ = random_states(model.params, 50, seed=8)
    rng = np.random.default_rng(9)
    for x in xs:
        a, a_prev = rng.normal(0, 5, 4), rng.normal(0, 5, 4)
        assert _rel(K.feedforward(x, a, a_prev, theta, g, ctrl.Ts, True), ctrl.feedforward(x, a, a_prev)) <= TOL
        assert _rel(K.feedforward(x, a, a_prev, theta, g, ctrl.Ts, False), ctrl.feedforward(x, a)) <= TOL


#: the registry's H-infinity variants: (options, with theta_hat, with d_hat)
CONTROLLERS = {
    "hinf (consistent, u_ref)": ({"law": "feedforward", "design": "consistent"}, True, False),
    "hinf with forces": ({"law": "feedforward", "design": "consistent"}, True, True),
    "hinf-nominal": ({"law": "feedforward", "design": "consistent"}, False, False),
    "hinf-printed (printed, u(t - Ts))": ({"law": "paper", "design": "printed"}, False, False),
    "printed with feedforward and d_hat": ({"law": "feedforward", "design": "printed"}, True, True),
}


def _controller_pair(options):
    model = ScaraModel()
    ctrls = [NonlinearHinfController(model, kernels=k, **options) for k in (True, False)]
    assert ctrls[0].kernels and not ctrls[1].kernels
    return model, ctrls


def _fix(ctrl, context, x_hat, x_ref, a_ref, theta=None, d_hat=None):
    ctrl.GetInputPort("x_hat").FixValue(context, x_hat)
    ctrl.GetInputPort("x_ref").FixValue(context, x_ref)
    ctrl.GetInputPort("a_ref").FixValue(context, a_ref)
    if theta is not None:
        ctrl.GetInputPort("theta_hat").FixValue(context, theta)
    if d_hat is not None:
        ctrl.GetInputPort("d_hat").FixValue(context, d_hat)


def _lockstep(ctrls, contexts, x_in, x_ref, a_ref, theta, d_hat) -> float:
    """One update of each controller on the same inputs; the largest relative difference of
    their discrete states (u, V, memory), the counters asserted equal."""
    states = []
    for c, context in zip(ctrls, contexts):
        _fix(c, context, x_in, x_ref, a_ref, theta, d_hat)
        context.SetDiscreteState(c.EvalUniquePeriodicDiscreteUpdate(context))
        states.append([context.get_discrete_state(i).value().copy() for i in range(3)])
    assert ctrls[0].counters(contexts[0]) == ctrls[1].counters(contexts[1])
    return max(_rel(a, b) for a, b in zip(*states))


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_controller_kernel_equals_the_leaf_system(name):
    """The controller with kernels (ControllerKernel in place on the discrete state) against
    kernels=False over 60 updates on its own torques: the first update (no P yet: scipy), warm
    starts, a jump of the estimate (validation or scipy), a non-finite estimate (a Riccati
    failure, the last gain kept, the held torque), a changing theta_hat and d_hat. u, V, K, P
    within 1e-12 relative (measured <= 1e-14), the counters and the solver's stats equal."""
    options, with_theta, with_d = CONTROLLERS[name]
    model, ctrls = _controller_pair(options)
    contexts = [c.CreateDefaultContext() for c in ctrls]
    rng = np.random.default_rng(12)
    x_hat = np.r_[0.3, 0.5, 0.8, -0.3, 0.15, 0.05, 0.5, 2.0]
    worst = 0.0
    for k in range(60):
        x_hat = x_hat + rng.normal(0, 0.3 if k == 20 else 0.002, 8)
        x_in = np.full(8, np.nan) if k == 30 else x_hat
        x_ref = x_hat + rng.normal(0, 0.01, 8)
        a_ref = rng.normal(0, 3, 4)
        theta = model.theta_params * (1 + 0.05 * np.sin(k)) if with_theta else None
        d_hat = rng.normal(0, 0.5, 4) if with_d else None
        worst = max(worst, _lockstep(ctrls, contexts, x_in, x_ref, a_ref, theta, d_hat))
    assert worst <= TOL, worst
    assert ctrls[0].solver.stats == ctrls[1].solver.stats
    counts = ctrls[0].counters(contexts[0])
    assert counts["updates"] == 60 and counts["riccati_failures"] == 1 and counts["nonfinite_outputs"] == 1
    assert ctrls[0].solver.stats["fallback"] >= 1 and ctrls[0].solver.stats["newton"] >= 40


def test_controller_kernel_rho_backoff_and_failure():
    """Where the primary rho is infeasible (the weights changed in place: the kernel's
    constants follow), the back-off rhos solve (rho_backoffs); where none does, the last gain
    is kept (riccati_failures): both as the numpy path."""
    for backoff, counter in (((1.5, 3.0), "rho_backoffs"), ((), "riccati_failures")):
        model, ctrls = _controller_pair({"law": "paper", "design": "printed", "rho_backoff": backoff})
        results = []
        for c in ctrls:
            context = c.CreateDefaultContext()
            _fix(c, context, np.r_[0.3, 0.5, 0.8, -0.3, 0.15, 0.05, 0.5, 2.0], np.zeros(8), np.zeros(4))
            context.SetDiscreteState(c.EvalUniquePeriodicDiscreteUpdate(context))
            c.solver.rho = c.solver.rho / 100
            c.solver.LLt_rho2 = c.solver.L @ c.solver.L.T / c.solver.rho**2
            c.solver.warm_start = False
            context.SetDiscreteState(c.EvalUniquePeriodicDiscreteUpdate(context))
            results.append((c.counters(context), [context.get_discrete_state(i).value().copy() for i in range(3)]))
        assert results[0][0] == results[1][0] and results[0][0][counter] == 1
        for a, b in zip(results[0][1], results[1][1]):
            assert _rel(a, b) <= TOL


def test_controller_kernel_never_outputs_nonfinite():
    """A non-finite estimate, reference and disturbance estimate: the held torque (finite) is
    kept and counted; with a non-finite held torque, zero."""
    model, (ctrl, _) = _controller_pair({})
    context = ctrl.CreateDefaultContext()
    _fix(ctrl, context, np.full(8, np.nan), np.full(8, np.inf), np.full(4, np.nan), d_hat=np.full(4, np.inf))
    ctrl.set_held_torque(context, [1.0, 2.0, 3.0, 4.0])
    state = ctrl.EvalUniquePeriodicDiscreteUpdate(context)
    assert np.array_equal(state.value(0), [1.0, 2.0, 3.0, 4.0]) and np.isfinite(state.value(1)[0])
    ctrl.set_held_torque(context, [np.nan] * 4)
    state = ctrl.EvalUniquePeriodicDiscreteUpdate(context)
    assert np.array_equal(state.value(0), np.zeros(4))


def test_partial_tracking_uses_the_numpy_path():
    """The kernels cover every state tracked and every input actuated; otherwise numpy."""
    model = ScaraModel()
    assert not NonlinearHinfController(model, tracked=(True,) * 6 + (False, False),
                                       actuated=(True, True, True, False)).kernels
    assert NonlinearHinfController(model).kernels == numba_available()


#: the acceleration-law controllers on the kernel: (class, options)
LAW_CONTROLLERS = {
    "computed torque": (ComputedTorqueController, {}),
    "computed torque, own gains": (ComputedTorqueController, {"Kp": [50.0, 80.0, 120.0, 60.0], "Kd": 15.0}),
    "flatness": (FlatnessController, {}),
    "flatness, own gains, no midpoint": (FlatnessController, {"K1": [4.0, 6.0, 8.0, 5.0], "K2": 12.0,
                                                             "midpoint": False}),
}


@pytest.mark.parametrize("name", list(LAW_CONTROLLERS))
def test_acceleration_law_kernel_equals_the_leaf_system(name):
    """Computed torque and flatness with kernels (acceleration_law_step in place on the
    discrete state) against kernels=False over 60 updates on their own torques, with a
    changing theta_hat and d_hat, a non-finite estimate (the held torque, counted) and a
    saturating jump: u, V and the memory within 1e-12 relative, the counters equal."""
    cls, options = LAW_CONTROLLERS[name]
    model = ScaraModel()
    ctrls = [cls(model, kernels=k, **options) for k in (True, False)]
    assert ctrls[0].kernels and not ctrls[1].kernels
    contexts = [c.CreateDefaultContext() for c in ctrls]
    rng = np.random.default_rng(5)
    x_hat = np.r_[0.3, 0.5, 0.8, -0.3, 0.15, 0.05, 0.5, 2.0]
    worst = 0.0
    for k in range(60):
        x_hat = x_hat + rng.normal(0, 0.002, 8)
        x_in = np.full(8, np.nan) if k == 30 else x_hat
        x_ref = x_hat + rng.normal(0, 0.01, 8)
        a_ref = rng.normal(0, 3e3 if k == 40 else 3, 4)  # k = 40: beyond the effort limits
        theta = model.theta_params * (1 + 0.05 * np.sin(k))
        d_hat = rng.normal(0, 0.5, 4)
        worst = max(worst, _lockstep(ctrls, contexts, x_in, x_ref, a_ref, theta, d_hat))
    assert worst <= TOL, worst
    counts = ctrls[0].counters(contexts[0])
    assert counts["updates"] == 60 and counts["nonfinite_outputs"] == 1 and counts["saturated_updates"] >= 1


def test_acceleration_law_kernel_only_for_the_plain_law():
    """The kernel covers the plain laws with every input actuated; an absent actuator or a
    subclass (which may change any step of the law, as the errata tests' printed variants
    do) takes the numpy path."""
    model = ScaraModel()

    class Mine(ComputedTorqueController):
        def control(self, x_hat, x_ref, a_ref, model=None):
            return np.zeros(4), 0.0

    class MyInput(FlatnessController):
        def real_input(self, z, z58_d, z58_d_dot, model=None):
            return np.zeros(4)

    assert not ComputedTorqueController(model, actuated=(True, True, True, False)).kernels
    assert not FlatnessController(model, kernels=False).kernels
    assert not Mine(model).kernels and not MyInput(model).kernels
    assert ComputedTorqueController(model).kernels == numba_available()
    assert FlatnessController(model).kernels == numba_available()


# ------------------------------------------------------------------------------ closed loop
#: controller -> bounds on the kernel-vs-numpy differences of (x, x_hat, u, V), ~100x the
#: measured: hinf 1.4e-14 rad, 4.1e-14, 2.8e-12 N m (of 45), 1.7e-11 (of 1.2e3); computed
#: torque and flatness 8.3e-15 rad, 3.8e-14, 8.4e-13 N m (of 53), 1.4e-14 (of 70)
LOOP_BOUNDS = {"hinf": (1.4e-12, 4.1e-12, 2.8e-10, 1.7e-9),
               "computed-torque": (1e-12, 4e-12, 1e-10, 2e-12),
               "flatness": (1e-12, 4e-12, 1e-10, 2e-12)}


@pytest.mark.parametrize("controller", list(LOOP_BOUNDS))
def test_closed_loop_with_kernels_equals_the_numpy_loop(controller, monkeypatch):
    """setpoint3, 3 s, noise 1e-5, on the parameter-estimating filter (the default hinf:
    consistent design): the kernel run against SCARA_DRAKE_KERNELS=0, every counter equal
    and the series within LOOP_BOUNDS."""
    from scara_drake.simulate import simulate

    runs = {}
    for mode in ("1", "0"):
        monkeypatch.setenv("SCARA_DRAKE_KERNELS", mode)
        runs[mode] = simulate("setpoint3", controller=controller, duration_s=3.0, noise_std=1e-5, figures=False)
    fast, slow = runs["1"], runs["0"]
    assert fast.counters == slow.counters and fast.counters["controller_updates"] == 3000
    for name, bound in zip(("x", "x_hat", "u", "V"), LOOP_BOUNDS[controller]):
        assert np.abs(getattr(fast, name) - getattr(slow, name)).max() < bound, name
    assert np.all(np.isfinite(fast.u))


# ------------------------------------------------------------------------------ import and cache
def test_import_compiles_nothing_and_the_cache_is_used():
    """Importing the module defines the kernels and does no other work (no numba until a
    kernel is used: scara_drake/jit.py; no compilation, no scipy.linalg, no pydrake); a fresh
    process loads a kernel from the on-disk cache instead of compiling it."""
    code = (
        "import sys\n"
        "import scara_drake.kernels as k\n"
        "assert 'numba' not in sys.modules and k.kf_config and k.ControllerKernel\n"
        "assert all(not f.signatures for f in vars(k).values() if hasattr(f, 'signatures'))\n"
        "assert 'numba' in sys.modules\n"
        "assert 'scipy.linalg' not in sys.modules and 'pydrake' not in sys.modules\n"
        "import numpy as np\n"
        "k.xdot(np.zeros(8), np.zeros(4), np.ones(9), 9.81)\n"
        "s = k.xdot.stats\n"
        "print(sum(s.cache_hits.values()), sum(s.cache_misses.values()))\n"
    )
    K.xdot(np.zeros(8), np.zeros(4), np.ones(9), 9.81)  # make sure the cache entry exists
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    hits, misses = map(int, out.stdout.split())
    assert (hits, misses) == (1, 0)


def test_kf_step_equals_the_filter_at_rest_and_after():
    """The rest hold (HinfKalmanFilter.at_rest): 300 samples at rest (the parameters only
    motion reveals are held, p4 learns), then 200 moving; kernel = numpy to 1e-12 relative."""
    model = ScaraModel()
    kf = HinfKalmanFilter(model, R=1e-10, parameters=True, kernels=False)
    cfg, memory, x, out = _kf_start(kf, model)
    msize = memory.size
    rng = np.random.default_rng(3)
    hold = model.inverse_dynamics(model.params.q_mid, np.zeros(4), np.zeros(4))
    worst, rests = 0.0, 0
    theta = kf.theta_slice
    for k in range(500):
        t = 1e-3 * (k - 300)
        u = hold if k < 300 else hold + np.array([4 * np.sin(3 * t), 2 * np.sin(5 * t), 5 * np.sin(7 * t), 0.0])
        x = rk4_step(model, x, u, 1e-3)
        y = x[0::2] + rng.normal(0, 1e-5, 4)
        ref, theta_c = _numpy_sample(kf, memory, y, u)
        K.kf_step_into(cfg, memory, y, u, out)
        worst = max(worst, _rel(out[:msize], ref), _rel(out[msize:msize + 9], theta_c))
        moved = ref[kf._slices["z"]][theta] - memory[kf._slices["z"]][theta]
        if k > 0 and not np.any(np.delete(moved, 3)):
            rests += 1
        memory = ref
    assert worst <= TOL, worst
    # measured 313: the 299 samples at rest after the first, and the motion's first 14, still
    # below rest_speed; worst 8.3e-18
    assert rests >= 299
