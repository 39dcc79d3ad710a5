"""The H-infinity Riccati solvers of eq. (82)/(90) (issue #3, item 1)."""

import numpy as np
import pytest
import scipy.linalg as sla

from scara_drake import ScaraModel
from scara_drake.control.hinf_controller import default_hinf_weights
from scara_drake.control.riccati import (
    HinfRiccatiSolver,
    RiccatiError,
    _solve_schur,
    hinf_gain,
    hinf_quadratic_term,
    min_feasible_rho,
    solve_hinf_riccati,
    validate_hinf_solution,
)
from scara_drake.robot.crosscheck import random_states


def _random_problem(rng, n=6, m=3):
    A = rng.standard_normal((n, n))
    B = rng.standard_normal((n, m))
    Q = np.diag(rng.uniform(0.5, 5.0, n))
    R = np.diag(rng.uniform(0.1, 2.0, m))
    return A, B, Q, R


def test_large_rho_is_lqr_with_half_weight():
    """rho -> infinity leaves A^T P + P A + Q - 2 P B R^-1 B^T P = 0: LQR with R/2.
    (rho = 1e4: the L L^T / rho^2 = 1e-8 term moves P by ~1e-8 relative; scipy calls the
    stacked weight singular beyond rho ~ 1e5.)"""
    rng = np.random.default_rng(0)
    for _ in range(10):
        A, B, Q, R = _random_problem(rng)
        P = solve_hinf_riccati(A, B, Q, R, rho=1e4, L=np.eye(6))
        P_lqr = sla.solve_continuous_are(A, B, Q, R / 2)
        assert np.abs(P - P_lqr).max() <= 1e-6 * np.abs(P_lqr).max()


@pytest.mark.parametrize("method", ["scipy", "schur", "sign", "auto"])
def test_solution_satisfies_eq_82_on_random_problems(method):
    rng = np.random.default_rng(1)
    solved = 0
    for _ in range(30):
        A, B, Q, R = _random_problem(rng)
        rho = 3.0 * np.sqrt(Q.max())
        try:
            P = solve_hinf_riccati(A, B, Q, R, rho, method=method)
        except RiccatiError:
            continue
        solved += 1
        S = hinf_quadratic_term(B, R, np.eye(6), rho)
        residual = A.T @ P + P @ A + Q - P @ S @ P
        assert np.abs(residual).max() < 1e-8 * np.abs(P).max() * max(1, np.abs(S).max())
        assert np.linalg.eigvalsh(P).min() > 0
        assert np.linalg.eigvals(A - B @ hinf_gain(B, R, P)).real.max() < 0
    assert solved >= 25  # measured: all 30 are feasible at rho = 3 sqrt(max Q)


@pytest.mark.parametrize("method,bound", [("schur", 1e-11), ("sign", 3e-12)])
def test_the_solvers_agree_with_scipy_on_scara_linearizations(method, bound):
    """Relative to the largest entry, over 40 random states: schur measured 8.8e-13 (the
    bound was 1e-7, from a ~2e-9 measured with the weights of then), the sign function (the
    default cold solver, numpy only) 2.7e-13; bounds ~11x the measured."""
    model = ScaraModel()
    Q, R, rho = default_hinf_weights(model)
    xs, us = random_states(model.params, 40, seed=2, speed_factor=0.5, effort_fraction=0.2)
    worst = 0.0
    for x, u in zip(xs, us):
        A, B = model.jacobians(x, u)
        P1 = solve_hinf_riccati(A, B, Q, R, rho, method="scipy")
        P2 = solve_hinf_riccati(A, B, Q, R, rho, method=method)
        worst = max(worst, np.abs(P1 - P2).max() / np.abs(P1).max())
    assert worst < bound


def test_the_sign_function_finds_scipys_smallest_feasible_rho():
    """Where the sign iteration meets eigenvalues near the imaginary axis (the feasibility
    edge), its smallest feasible rho agrees with scipy's to the bisection's 1e-6 (measured:
    the same rho at all five points)."""
    model = ScaraModel()
    Q, R, _ = default_hinf_weights(model)
    xs, us = random_states(model.params, 5, seed=3, speed_factor=0.5, effort_fraction=0.2)
    for x, u in zip(xs, us):
        A, B = model.jacobians(x, u)
        rhos = [min_feasible_rho(A, B, Q, R, method=m, rtol=1e-6) for m in ("scipy", "sign")]
        assert rhos[1] == pytest.approx(rhos[0], rel=2e-6)


def test_auto_asks_scipy_when_the_sign_iteration_fails(monkeypatch):
    from scara_drake.control import riccati

    model = ScaraModel()
    Q, R, rho = default_hinf_weights(model)
    A, B = model.jacobians(np.array([0.3, 0.0, 0.5, 0.0, 0.1, 0.0, 0.2, 0.0]), np.array([0, 0, 24.5, 0]))

    def fails(*args):
        raise RiccatiError("the sign iteration did not converge")

    monkeypatch.setattr(riccati, "_solve_sign", fails)
    monkeypatch.setitem(riccati._SOLVERS, "sign", fails)
    expected = solve_hinf_riccati(A, B, Q, R, rho, method="scipy")
    np.testing.assert_array_equal(solve_hinf_riccati(A, B, Q, R, rho), expected)
    with pytest.raises(RiccatiError, match="did not converge"):
        solve_hinf_riccati(A, B, Q, R, rho, method="sign")


def test_too_small_rho_raises_naming_r_and_rho():
    model = ScaraModel()
    x = np.array([0.3, 0.0, 0.5, 0.0, 0.1, 0.0, 0.2, 0.0])
    A, B = model.jacobians(x, np.array([0, 0, 24.5, 0]))
    with pytest.raises(RiccatiError, match=r"r = 0\.01, rho = 1\b"):
        solve_hinf_riccati(A, B, 100 * np.eye(8), 0.01, rho=1.0)
    with pytest.raises(RiccatiError, match=r"R = diag\(0\.1, 0\.2, 0\.3, 0\.4\), rho = 2"):
        solve_hinf_riccati(A, B, 100 * np.eye(8), [0.1, 0.2, 0.3, 0.4], rho=2.0, method="schur")


def test_unvalidated_schur_returns_garbage_that_validation_catches():
    """Why every solution is validated: below the feasible rho the Hamiltonian still has
    n stable eigenvalues for these weights, and P = U21 U11^-1 is not a solution."""
    model = ScaraModel()
    x = np.array([0.3, 0.0, 0.5, 0.0, 0.1, 0.0, 0.2, 0.0])
    A, B = model.jacobians(x, np.array([0, 0, 24.5, 0]))
    Q, R = 100 * np.eye(8), 0.01 * np.eye(4)
    garbage = 0
    for rho in [0.5, 1.0, 2.0, 5.0, 9.0]:
        try:
            P = _solve_schur(A, B, Q, R, rho, np.eye(8))
        except (RiccatiError, np.linalg.LinAlgError):
            continue
        with pytest.raises(RiccatiError):
            validate_hinf_solution(A, B, Q, R, rho, np.eye(8), P)
        garbage += 1
    assert garbage >= 1


def test_min_feasible_rho_is_about_sqrt_q():
    """With L = I, feasibility needs rho >~ sqrt(max Q_ii) (measured 1.03, 3.17, 10.0, 31.6)."""
    model = ScaraModel()
    x = np.array([0.3, 0.1, 0.5, -0.2, 0.1, 0.0, 0.2, 0.1])
    A, B = model.jacobians(x, np.array([1, 1, 24.5, 0.0]))
    for q in [1, 10, 100, 1000]:
        rho_min = min_feasible_rho(A, B, q * np.eye(8), 0.01)
        assert np.sqrt(q) <= rho_min <= 1.05 * np.sqrt(q)
        solve_hinf_riccati(A, B, q * np.eye(8), 0.01, 1.01 * rho_min)
        with pytest.raises(RiccatiError):
            solve_hinf_riccati(A, B, q * np.eye(8), 0.01, 0.99 * rho_min)


def test_warm_started_solver_equals_reference_along_a_path():
    model = ScaraModel()
    Q, R, rho = default_hinf_weights(model)
    solver = HinfRiccatiSolver(Q, R, rho)
    P = None
    worst = 0.0
    for k in range(50):
        t = 0.01 * k
        x = np.array([np.sin(t), np.cos(t), 0.5 + 0.3 * t, 0.3, 0.1, 0.0, t, 1.0])
        A, B = model.jacobians(x, np.array([1.0, 0.5, 24.5, 0.01]))
        P = solver.solve(A, B, P)
        P_ref = solve_hinf_riccati(A, B, Q, R, rho)
        worst = max(worst, np.abs(P - P_ref).max() / np.abs(P_ref).max())
    assert worst < 1e-9
    assert solver.stats["newton"] >= 45  # the warm start, not the fallback, did the work


@pytest.mark.parametrize("kwargs,message", [
    (dict(Q=np.array([[1.0, 2.0], [0.0, 1.0]])), "Q must be"),
    (dict(R=-1.0), "R .* must be positive definite"),
    (dict(rho=0.0), "rho = 0.0"),
    (dict(rho=-3.0), "rho = -3.0"),
])
def test_bad_weights_are_rejected(kwargs, message):
    rng = np.random.default_rng(3)
    A, B, Q, R = _random_problem(rng, n=2, m=1)
    args = dict(Q=Q, R=R, rho=5.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        solve_hinf_riccati(A, B, args["Q"], args["R"], args["rho"])
