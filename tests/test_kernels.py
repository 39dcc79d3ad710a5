"""scara_drake.kernels (numba) against the numpy/scipy paths they replace.

Every comparison is relative to the size of the reference, max |ours - theirs| / max |theirs|,
and bounded at 1e-12 (the issue's requirement); the measured values are printed by
``benchmarks/kernels.py`` and given in the docstrings below. Central differences (for the
derivatives that have no numpy counterpart) are bounded at 1e-6.
"""

import os
import subprocess
import sys

import numpy as np
import pytest

from scara_drake import ScaraModel, ScaraParameters
from scara_drake import kernels as K
from scara_drake.crosscheck import random_states
from scara_drake.riccati import HinfRiccatiSolver, lyapunov, solve_hinf_riccati
from scara_drake.state import split
from scara_drake.systems.hinf_controller import NonlinearHinfController, default_hinf_weights
from scara_drake.systems.hinf_kalman_filter import KF_COUNTERS, HinfKalmanFilter, discretize, rk4_step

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
def _trajectory(model, n, seed=0, noise=1e-5):
    """A true trajectory (RK4 under PD + gravity torques) and its position measurements."""
    rng = np.random.default_rng(seed)
    params = model.params
    x = np.zeros(8)
    x[0::2] = params.q_mid
    target = params.q_mid + np.array([0.6, -0.8, 0.05, 1.0])
    xs, us, ys = [], [], []
    for _ in range(n):
        q, v = split(x)
        u = 40 * (target - q) * np.array([1, 0.5, 20, 0.02]) - 5 * v * np.array([1, 0.5, 20, 0.02])
        u[2] += params.p[3] * params.g
        u = np.clip(u, -np.array(params.effort_limit), params.effort_limit) + rng.normal(0, 0.05, 4)
        x = rk4_step(model, x, u, 1e-3)
        xs.append(x)
        us.append(u)
        ys.append(x[0::2] + rng.normal(0, noise, 4))
    return np.array(xs), np.array(us), np.array(ys)


@pytest.fixture(scope="module")
def kf_run():
    """The numpy filter along a trajectory: per step (x, P, u, y) in and what came out."""
    model = ScaraModel()
    kf = HinfKalmanFilter(model, theta=0.01)
    _, us, ys = _trajectory(model, 400)
    x, P = np.zeros(8), kf.P0.copy()
    x[0::2] = ys[0]
    steps = []
    for u, y in zip(us, ys):
        x_prior, P_prior = kf.time_update(x, P, u)
        use, *_ = kf.screen(x_prior, P_prior, y, np.zeros(4))
        x_new, P_new, ok = kf.measurement_update(x_prior, P_prior, y, channels=use)
        steps.append((x, P, u, y, x_prior, P_prior))
        x, P = x_new, P_new
    return model, kf, steps


def test_time_update_equals_the_filter(kf_run):
    model, kf, steps = kf_run
    theta, g = K.theta_from_params(model.params), model.params.g
    worst_x = worst_P = 0.0
    for x, P, u, _, x_prior, P_prior in steps:
        xk, Pk = K.kf_time_update(x, P, u, theta, g, kf.Ts, kf.Qn)
        worst_x, worst_P = max(worst_x, _rel(xk, x_prior)), max(worst_P, _rel(Pk, P_prior))
        A, _ = model.jacobians(x, u)
        assert _rel(K.discretize(A, kf.Ts), discretize(A, kf.Ts)) <= TOL
    assert worst_x <= TOL and worst_P <= TOL, (worst_x, worst_P)


@pytest.mark.parametrize("theta", [0.0, 0.01, 1e9])  # 1e9: M indefinite, the theta = 0 fallback
@pytest.mark.parametrize("channels", [(1, 1, 1, 1), (1, 0, 1, 1), (0, 1, 0, 0)])
def test_measurement_update_equals_the_filter(kf_run, theta, channels):
    model, kf, steps = kf_run
    use = np.array(channels, dtype=bool)
    worst_x = worst_P = 0.0
    for _, _, _, y, x_prior, P_prior in steps[::4]:
        x_ref, P_ref, ok_ref = kf.measurement_update(x_prior, P_prior, y, theta=theta, channels=use)
        x, P, ok, fine = K.kf_measurement_update(x_prior, P_prior, y, use, kf.Rn, kf.W, theta)
        assert fine and ok == ok_ref
        assert ok == (theta < 1.0)
        worst_x = max(worst_x, _rel(x, x_ref))
        worst_P = max(worst_P, _rel(P, P_ref))
    assert worst_x <= TOL and worst_P <= TOL, (worst_x, worst_P)


def test_measurement_update_with_a_full_R_and_singular_prior(kf_run):
    model, kf, steps = kf_run
    rng = np.random.default_rng(6)
    G = rng.normal(size=(4, 4)) * 1e-4
    Rn = G @ G.T + 1e-8 * np.eye(4)
    kf2 = HinfKalmanFilter(model, R=Rn)
    use = np.array([1, 1, 0, 1], bool)
    for _, _, _, y, x_prior, P_prior in steps[::20]:
        x_ref, P_ref, _ = kf2.measurement_update(x_prior, P_prior, y, channels=use)
        x, P, _, fine = K.kf_measurement_update(x_prior, P_prior, y, use, kf2.Rn, kf2.W, kf2.theta)
        assert fine and _rel(x, x_ref) <= TOL and _rel(P, P_ref) <= TOL
    with pytest.raises(np.linalg.LinAlgError):
        kf.measurement_update(x_prior, np.zeros((8, 8)), y)
    assert not K.kf_measurement_update(x_prior, np.zeros((8, 8)), y, np.ones(4, bool), kf.Rn, kf.W, 0.01)[3]


def test_screen_equals_the_filter(kf_run):
    model, kf, steps = kf_run
    _, _, _, y, x_prior, P_prior = steps[100]
    S = np.diag(P_prior)[0::2] + np.diag(kf.Rn)
    for offset, run in [(0.0, 0), (50.0, 0), (50.0, 5), (np.nan, 2), (np.inf, 9)]:
        y2 = y.copy()
        y2[[1, 3]] += offset * np.sqrt(S[[1, 3]]) if np.isfinite(offset) else offset
        gated_run = np.array([0.0, run, 0.0, run])
        ref = kf.screen(x_prior, P_prior, y2, gated_run)
        ours = K.kf_screen(x_prior, P_prior, y2, kf.Rn, kf.gate, gated_run, kf.resync_after)
        for a, b in zip(ours[:4], ref):
            assert np.array_equal(a, b)
        assert _rel(ours[4], S) <= TOL


def _kf_context(kf, x, P, y, u, steps, gated_run):
    context = kf.CreateDefaultContext()
    kf.GetInputPort("y").FixValue(context, y)
    kf.GetInputPort("u").FixValue(context, u)
    context.SetDiscreteState(0, x)
    context.SetDiscreteState(1, P.ravel())
    context.SetDiscreteState(2, [steps] + [0] * (len(KF_COUNTERS) - 1))
    context.SetDiscreteState(3, gated_run)
    return context


def test_kf_step_equals_the_filter_estimate(kf_run):
    """kf_step is HinfKalmanFilter._estimate: gating, resync, dropouts, resets included."""
    model, kf, steps = kf_run
    theta, g = K.theta_from_params(model.params), model.params.g
    cases = []
    for i, (x, P, u, y, _, _) in enumerate(steps[1::10]):
        y = y.copy()
        gated_run = np.zeros(4)
        if i % 5 == 1:
            y[2] += 1.0  # a spike: gated
        if i % 5 == 2:
            y[2] += 1.0
            gated_run[2] = kf.resync_after  # accepted again
        if i % 5 == 3:
            y[:] = np.nan  # dropout
        if i % 5 == 4:
            P = np.full((8, 8), np.inf)  # diverged: reset from y
        cases.append((x, P, u, y, 0 if i == 0 else 7, gated_run))
    seen = set()
    for x, P, u, y, nsteps, gated_run in cases:
        x_ref, P_ref, ev = kf._estimate(_kf_context(kf, x, P, y, u, nsteps, gated_run))
        xk, Pk, inc, run = K.kf_step(x, P, u, y, gated_run, nsteps == 0, theta, g, kf.Ts, kf.Qn, kf.Rn, kf.W,
                                     kf.theta, kf.gate, kf.resync_after, kf.P0, 0, 0)
        assert _rel(xk, x_ref) <= TOL and _rel(Pk, P_ref) <= TOL
        expected = [1, ev["rejected"], not ev["theta_ok"], ev["gated"], ev["dropout"], ev["resync"], ev["reset"]]
        assert np.array_equal(inc, np.array(expected, float))
        assert np.array_equal(run, ev["gated_run"])
        seen.update(name for name, v in zip(KF_COUNTERS, inc) if v)
    assert seen == {"updates", "rejected_measurements", "gated_measurements", "dropouts", "gate_resyncs", "resets"}


def test_kf_step_into_equals_kf_step(kf_run):
    """The packed hot path writes what kf_step returns."""
    model, kf, steps = kf_run
    theta, g = K.theta_from_params(model.params), model.params.g
    cfg = K.kf_config(kf.Ts, kf.theta, kf.gate, kf.resync_after, kf.Qn, kf.Rn, kf.W, kf.P0, theta, g)
    out, x_o, P_o, inc_o, run_o = K.kf_out(8)
    for i, (x, P, u, y, _, _) in enumerate(steps[::25]):
        y = y.copy()
        if i % 3 == 1:
            y[1] = np.nan
        gated_run = np.array([0.0, 0.0, 3.0, 0.0])
        ref = K.kf_step(x, P, u, y, gated_run, i == 0, theta, g, kf.Ts, kf.Qn, kf.Rn, kf.W, kf.theta, kf.gate,
                        kf.resync_after, kf.P0, 0, 0)
        K.kf_step_into(cfg, x, P, u, y, gated_run, i == 0, out)
        for a, b in zip((x_o, P_o, inc_o, run_o), ref):
            assert np.array_equal(a, b)


def test_recursions_stay_equal_over_many_samples():
    """Filter and warm-started Riccati solver run on their own outputs for 400 samples: the
    kernel chains stay within 1e-12 of the numpy chains (measured ~7e-14 over 1000), with
    the same Newton iteration counts."""
    model = ScaraModel()
    theta, g = K.theta_from_params(model.params), model.params.g
    kf = HinfKalmanFilter(model)
    cfg = K.kf_config(kf.Ts, kf.theta, kf.gate, kf.resync_after, kf.Qn, kf.Rn, kf.W, kf.P0, theta, g)
    out, x_o, P_o, _, _ = K.kf_out(8)
    xs, us, ys = _trajectory(model, 400, seed=5)
    Q, R, rho = default_hinf_weights(model)
    s_np, s_k = HinfRiccatiSolver(Q, R, rho), HinfRiccatiSolver(Q, R, rho)
    x_np, P_np = np.r_[xs[0]], kf.P0.copy()
    x_k, P_k = x_np.copy(), P_np.copy()
    Pc_np = Pc_k = None
    worst_kf = worst_ric = 0.0
    zero = np.zeros(4)
    for u, y in zip(us, ys):
        xp, Pp = kf.time_update(x_np, P_np, u)
        use, *_ = kf.screen(xp, Pp, y, zero)
        x_np, P_np, _ = kf.measurement_update(xp, Pp, y, channels=use)
        K.kf_step_into(cfg, x_k, P_k, u, y, zero, False, out)
        x_k, P_k = x_o.copy(), P_o.copy()
        worst_kf = max(worst_kf, _rel(x_k, x_np), _rel(P_k, P_np))
        A, B = model.jacobians(x_np, u)
        Pc_np = s_np.solve(A, B, Pc_np)
        Pc_k, _ = K.riccati_solve(s_k, A, B, Pc_k)
        worst_ric = max(worst_ric, _rel(Pc_k, Pc_np))
    assert worst_kf <= TOL and worst_ric <= TOL, (worst_kf, worst_ric)
    assert s_k.stats == s_np.stats and s_k.stats["newton"] >= 390


def _numpy_info_update(x_prior, P_prior, y, use, Rn, W, theta):
    """The information-form update of HinfKalmanFilter.measurement_update for any n."""
    n = len(x_prior)
    C = np.eye(n)[[0, 2, 4, 6]][use]
    Rinv = np.linalg.inv(Rn[np.ix_(use, use)])
    info = np.linalg.inv(P_prior) + C.T @ Rinv @ C
    M, ok = info, True
    try:
        np.linalg.cholesky(info - theta * W)
        M = info - theta * W
    except np.linalg.LinAlgError:
        ok = False
    P = np.linalg.inv(M)
    P = 0.5 * (P + P.T)
    return x_prior + (P @ C.T @ Rinv) @ (y[use] - C @ x_prior), P, ok


@pytest.mark.parametrize("nd,npar", [(1, 0), (0, 1), (1, 1)])
def test_augmented_filter_step(kf_run, nd, npar):
    """Augmented states: time update with the augmented Jacobian, then the information form."""
    model, kf, steps = kf_run
    theta, g = K.theta_from_params(model.params), model.params.g
    n = K.augmented_size(nd, npar)
    extra = n - 8
    Qn = np.zeros((n, n))
    Qn[:8, :8] = kf.Qn
    Qn[8:, 8:] = 1e-6 * np.eye(extra)
    W = np.eye(n)
    worst = 0.0
    for x, P8, u, y, _, _ in steps[::40]:
        z = np.concatenate([x] + ([np.full(4, 0.1)] if nd else []) + ([theta] if npar else []))
        P = np.eye(n) * 1e-4
        P[:8, :8] = P8
        zk, Pk = K.kf_time_update_augmented(z, P, u, theta, g, kf.Ts, Qn, nd, npar)
        A, _ = K.augmented_jacobians(z, u, theta, g, nd, npar)
        Phi = discretize(A, kf.Ts)
        worst = max(worst, _rel(Pk, Phi @ P @ Phi.T + Qn))
        assert np.array_equal(zk, K.augmented_rk4_step(z, u, theta, g, kf.Ts, nd, npar))
        for use in (np.ones(4, bool), np.array([1, 0, 1, 1], bool)):
            ref = _numpy_info_update(zk, Pk, y, use, kf.Rn, W, 0.01)
            xk, Pu, ok, fine = K.kf_measurement_update(zk, Pk, y, use, kf.Rn, W, 0.01)
            assert fine and ok == ref[2]
            worst = max(worst, _rel(xk, ref[0]), _rel(Pu, ref[1]))
    assert worst <= TOL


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


def _riccati_path(n, count=30, seed=11, coupled=False):
    """(solver, [(A, B, P_guess)]): linearizations along a path, each warm-started from the
    scipy solution at the previous point, as in the controller. ``coupled``: a Q that
    couples the quill to the arm, so that the equation does not split (one component)."""
    model = ScaraModel()
    Q, R, rho = default_hinf_weights(model)
    rng = np.random.default_rng(seed)
    x = np.r_[0.3, 0.5, 0.8, -0.3, 0.15, 0.05, 0.5, 2.0]
    u = np.array([3.0, 1.0, 25.0, 0.05])
    Qd = np.asarray(Q, float)  # the diagonal
    problems = []
    prev = None
    for _ in range(count):
        x = x + rng.normal(0, 0.02, 8)  # ~20 samples of motion apart: a harder warm start
        A, B = model.jacobians(x, u)
        Qk = np.diag(Qd)
        if coupled:
            Qk = Qk + 0.5 * np.sqrt(np.outer(Qd, Qd)) * (np.arange(8)[:, None] % 2 == np.arange(8) % 2)
        if n == 12:
            A, B, Qk = _integral_problem(A, B, Qk)
        P = solve_hinf_riccati(A, B, Qk, R, rho)
        if prev is not None:
            problems.append((A, B, prev))
        prev = P
    solver = HinfRiccatiSolver(Qk, R, rho, n=n)
    return solver, problems


@pytest.fixture(scope="module", params=["8", "12", "8 coupled"])
def riccati_path(request):
    return _riccati_path(int(request.param.split()[0]), coupled="coupled" in request.param)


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
        assert _rel(K.hinf_quadratic_term(B, solver.Rinv, solver.LLt_rho2), solver.quadratic_term(B)) <= TOL
        assert _rel(K.hinf_gain(B, solver.Rinv, P), solver.gain(B, P)) <= TOL


def test_lyapunov_solvers_equal_lapack(riccati_path):
    solver, problems = riccati_path
    worst = {"schur": 0.0, "kron": 0.0, "lapack": 0.0}
    for A, B, P in problems:
        S = solver.quadratic_term(B)
        F, C = A - S @ P, -solver.Q - P @ S @ P
        X = lyapunov(F, C)
        X_sym = 0.5 * (X + X.T)  # what _newton keeps
        for name, fn in (("schur", K.lyapunov_schur), ("kron", K.lyapunov_kron)):
            Xk, ok = fn(F, C)
            assert ok and np.array_equal(Xk, Xk.T)
            worst[name] = max(worst[name], _rel(Xk, X_sym))
        Xl, ok = K.lyapunov_lapack(F, C)
        assert ok
        worst["lapack"] = max(worst["lapack"], _rel(Xl, X))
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
                                              P_guess, solver.newton_tol, solver.max_newton, K.LYAP_AUTO)
        statuses.add(int(status))
        assert status == K.RICCATI_ACCEPTED  # this path's warm starts are all good
        worst = max(worst, _rel(P, P_ref), _rel(Kk, solver.gain(B, P_ref)))
    assert worst <= TOL
    assert K.riccati_warm(A, B, solver.Rinv, solver.LLt_rho2, solver.Q, solver._Q_norm, -P_guess,
                          solver.newton_tol, solver.max_newton, K.LYAP_AUTO)[2] == K.RICCATI_FALLBACK


def test_riccati_solve_is_a_drop_in_for_the_solver(riccati_path):
    solver, problems = riccati_path
    twin = HinfRiccatiSolver(solver.Q, solver.R, solver.rho, solver.L, n=len(solver.Q))
    solver.stats = dict.fromkeys(solver.stats, 0)
    for A, B, P_guess in problems[:10] + [(problems[0][0], problems[0][1], -problems[0][2])]:
        P_ref = solver.solve(A, B, P_guess)
        P, Kk = K.riccati_solve(twin, A, B, P_guess)
        assert _rel(P, P_ref) <= TOL and _rel(Kk, solver.gain(B, P_ref)) <= TOL
    P, _ = K.riccati_solve(twin, A, B, None)  # no warm start: the reference solver
    assert _rel(P, solver.solve(A, B, None)) <= TOL
    assert twin.stats == solver.stats


# ------------------------------------------------------------------------------ controller
@pytest.fixture(scope="module")
def controller():
    model = ScaraModel()
    return model, NonlinearHinfController(model)


def test_feedforward_equals_the_controller(controller):
    model, ctrl = controller
    theta, g = K.theta_from_params(model.params), model.params.g
    xs, us = random_states(model.params, 50, seed=8)
    rng = np.random.default_rng(9)
    for x in xs:
        a, a_prev = rng.normal(0, 5, 4), rng.normal(0, 5, 4)
        assert _rel(K.feedforward(x, a, a_prev, theta, g, ctrl.Ts, True), ctrl.feedforward(x, a, a_prev)) <= TOL
        assert _rel(K.feedforward(x, a, a_prev, theta, g, ctrl.Ts, False), ctrl.feedforward(x, a)) <= TOL


def _set_memory(ctrl, context, a_prev, P_prev, K_prev=None, updates=5):
    """The controller's memory (HeldTorqueController): [a_prev, counters, K, P]."""
    counters = np.zeros(len(ctrl.COUNTERS))
    counters[ctrl.COUNTERS.index("updates")] = updates
    K_prev = np.zeros((4, 8)) if K_prev is None else K_prev
    context.SetDiscreteState(2, np.concatenate([a_prev, counters, K_prev.ravel(), P_prev.ravel()]))


def _memory(ctrl, out):
    """(K, P, counters dict) from a controller's updated discrete state."""
    memory = out.get_vector(2).get_value()
    nc = len(ctrl.COUNTERS)
    counters = dict(zip(ctrl.COUNTERS, memory[4:4 + nc]))
    law = memory[4 + nc:]
    return law[:32].reshape(4, 8), law[32:].reshape(8, 8), counters


def test_controller_update_equals_the_leaf_system(controller):
    """controller_linearize_solve + controller_output = NonlinearHinfController._update."""
    model, ctrl = controller
    theta, g = K.theta_from_params(model.params), model.params.g
    s = ctrl.solver
    rng = np.random.default_rng(10)
    x_hat = np.r_[0.3, 0.5, 0.8, -0.3, 0.15, 0.05, 0.5, 2.0]
    u_prev = np.array([3.0, 1.0, 25.0, 0.05])
    A, B = model.jacobians(x_hat, u_prev)
    P_prev = solve_hinf_riccati(A, B, s.Q, s.R, s.rho)
    statuses = set()
    for _ in range(20):
        x_hat = x_hat + rng.normal(0, 0.003, 8)
        x_ref = x_hat + rng.normal(0, 0.01, 8)
        a_ref, a_prev = rng.normal(0, 3, 4), rng.normal(0, 3, 4)
        context = ctrl.CreateDefaultContext()
        ctrl.GetInputPort("x_hat").FixValue(context, x_hat)
        ctrl.GetInputPort("x_ref").FixValue(context, x_ref)
        ctrl.GetInputPort("a_ref").FixValue(context, a_ref)
        context.SetDiscreteState(0, u_prev)
        _set_memory(ctrl, context, a_prev, P_prev)
        out = context.get_discrete_state().Clone()
        ctrl._update(context, out)
        u_ref, V_ref = out.get_vector(0).get_value(), out.get_vector(1).get_value()[0]
        K_ref, P_ref, counters = _memory(ctrl, out)

        A, B, P, Kk, status, _ = K.controller_linearize_solve(x_hat, u_prev, P_prev, theta, g, s.Rinv,
                                                             s.LLt_rho2, s.Q, s._Q_norm, s.newton_tol,
                                                             s.max_newton, K.LYAP_AUTO)
        statuses.add(int(status))
        if status != K.RICCATI_ACCEPTED:  # the Python decisions of HinfRiccatiSolver.solve
            P, Kk = K.riccati_solve(s, A, B, P_prev)
        u, V, nonfinite, saturated = K.controller_output(x_hat, x_ref, a_ref, a_prev, u_prev, Kk, P, theta, g,
                                                         ctrl.Ts, ctrl.u_limit, True, True)
        assert _rel(P, P_ref) <= TOL and _rel(Kk, K_ref) <= TOL
        assert _rel(u, u_ref) <= TOL and abs(V - V_ref) <= TOL * abs(V_ref)
        assert (counters["nonfinite_outputs"], counters["saturated_updates"]) == (float(nonfinite), float(saturated))
        u_prev, P_prev = u_ref, P_ref
    assert K.RICCATI_ACCEPTED in statuses


def _controller_update(ctrl, x_hat, x_ref, a_ref, a_prev, u_prev, P_prev, K_prev, updates=5):
    context = ctrl.CreateDefaultContext()
    ctrl.GetInputPort("x_hat").FixValue(context, x_hat)
    ctrl.GetInputPort("x_ref").FixValue(context, x_ref)
    ctrl.GetInputPort("a_ref").FixValue(context, a_ref)
    context.SetDiscreteState(0, u_prev)
    _set_memory(ctrl, context, a_prev, P_prev, K_prev, updates)
    out = context.get_discrete_state().Clone()
    ctrl._update(context, out)
    K_new, P_new, counters = _memory(ctrl, out)
    stats = [counters[n] for n in ("updates", "riccati_failures", "nonfinite_outputs", "saturated_updates")]
    return out.get_vector(0).get_value().copy(), out.get_vector(1).get_value().copy(), K_new, P_new, stats


def test_controller_step_equals_the_leaf_system():
    """ControllerStep (controller_step_into + the Python fallback) = NonlinearHinfController
    along a path: the first update (no P yet: the reference solver), warm starts, a jump
    (validation), a non-finite estimate (a riccati failure, K and P kept)."""
    model = ScaraModel()
    ctrl = NonlinearHinfController(model)
    twin = NonlinearHinfController(model)  # its solver's stats follow the kernel path
    theta, g = K.theta_from_params(model.params), model.params.g
    step = K.ControllerStep(twin.solver, theta, g, ctrl.Ts, ctrl.u_limit)
    rng = np.random.default_rng(12)
    x_hat = np.r_[0.3, 0.5, 0.8, -0.3, 0.15, 0.05, 0.5, 2.0]
    u_prev = np.array([3.0, 1.0, 25.0, 0.05])
    P_prev, K_prev = np.zeros((8, 8)), np.zeros((4, 8))
    failures = 0
    for k in range(25):
        x_hat = x_hat + rng.normal(0, 0.3 if k == 10 else 0.002, 8)
        x_in = np.full(8, np.nan) if k == 15 else x_hat
        x_ref = x_hat + rng.normal(0, 0.01, 8)
        a_ref, a_prev = rng.normal(0, 3, 4), rng.normal(0, 3, 4)
        u_ref, V_ref, K_ref, P_ref, stats = _controller_update(ctrl, x_in, x_ref, a_ref, a_prev, u_prev, P_prev,
                                                                  K_prev)
        u, V, Kk, Pk, failed, nonfinite, saturated = step.step(x_in, x_ref, a_ref, a_prev, u_prev, P_prev, K_prev)
        assert _rel(u, u_ref) <= TOL and abs(V - V_ref[0]) <= TOL * max(abs(V_ref[0]), 1e-300)
        assert _rel(Kk, K_ref.reshape(4, 8)) <= TOL and _rel(Pk, P_ref.reshape(8, 8)) <= TOL
        assert (failed, nonfinite, saturated) == (bool(stats[1]), bool(stats[2]), bool(stats[3]))
        failures += failed
        u_prev, P_prev, K_prev = u.copy(), Pk.copy(), Kk.copy()
    assert failures == 1
    assert twin.solver.stats == ctrl.solver.stats
    assert twin.solver.stats["fallback"] >= 2 and twin.solver.stats["newton"] >= 15


def test_controller_output_replaces_nonfinite_and_clips():
    theta = K.theta_from_params(PARAMS["nominal"])
    Kk, P = np.ones((4, 8)), np.eye(8)
    x = np.zeros(8)
    u_prev = np.array([1.0, 2.0, 3.0, 4.0])
    u, V, nonfinite, saturated = K.controller_output(np.full(8, np.nan), x, np.zeros(4), np.zeros(4), u_prev, Kk, P,
                                                     theta, 9.81, 1e-3, np.full(4, 2.5), False, False)
    assert nonfinite and saturated and np.array_equal(u, [1.0, 2.0, 2.5, 2.5]) and V == 0.0


# ------------------------------------------------------------------------------ import and cache
def test_import_compiles_nothing_and_the_cache_is_used():
    """Importing the module defines the kernels and does no other work (no compilation, no
    scipy.linalg, no LAPACK registration); a fresh process loads a kernel from the on-disk
    cache instead of compiling it."""
    code = (
        "import sys\n"
        "import scara_drake.kernels as k\n"
        "assert all(not f.signatures for f in vars(k).values() if hasattr(f, 'signatures'))\n"
        "assert 'scipy.linalg' not in sys.modules and not k._lapack_registered\n"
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
