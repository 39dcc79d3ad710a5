"""The kernels against independent oracles (issue #24): scipy for the Lyapunov and Riccati
equations, Drake's MultibodyPlant for the dynamics the laws use, the laws written out by hand.
The filter's kernel is tested against a textbook filter in tests/test_kalman_filter.py, the
dynamics against Drake in tests/test_model.py."""

import numpy as np
import pytest
import scipy.linalg as sla

from scara_drake.control.hinf_controller import E_VELOCITY
from scara_drake.control.riccati import HinfRiccatiSolver, solve_hinf_riccati
from scara_drake.kernels import dynamics, laws, newton_kleinman
from scara_drake.kernels.compiled import kernels
from scara_drake.robot.crosscheck import random_states


def _stable(rng, n):
    F = rng.standard_normal((n, n))
    return F - (np.abs(np.linalg.eigvals(F)).max() + 0.5) * np.eye(n)


@pytest.mark.parametrize("n", [1, 2, 6, 8, 12])
def test_lyapunov_equals_scipy(n):
    rng = np.random.default_rng(n)
    F = _stable(rng, n)
    C = rng.standard_normal((n, n))
    C = C + C.T
    X = newton_kleinman.lyapunov(F, C)
    np.testing.assert_allclose(X, sla.solve_continuous_lyapunov(F.T, C), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(F.T @ X + X @ F, C, atol=1e-10 * np.abs(C).max())


def test_the_quill_decouples_into_its_own_component(model):
    """At any state the (scheduled) H-inf problem is 6 + 2 states: the quill's pair alone."""
    Q = np.diag(np.tile([100.0, 1.0], 4))
    for x, u in zip(*random_states(model.params, 5, seed=3)):
        A, _ = model.jacobians(x, u)
        S = E_VELOCITY @ E_VELOCITY.T - np.eye(8) / 30.0**2
        label, count = newton_kleinman.components(A, S, Q)
        assert count == 2 and label[4] == label[5] != label[0]
        assert len({label[i] for i in (0, 1, 2, 3, 6, 7)}) == 1


def test_the_warm_solve_equals_scipys_along_a_path(model):
    """Newton-Kleinman warm-started from the last P, along states 1 ms apart: scipy's CARE is
    the oracle. Newton stops once the residual is below newton_tol = 1e-6 of its terms, so P
    is that close, not exact (measured: 1.7e-6 relative at worst)."""
    Q, R, rho = np.diag(np.tile([100.0, 1.0], 4)), np.eye(4), 40.0
    solver = HinfRiccatiSolver(Q, R, rho, input_factor=1.0)
    x = np.array([0.1, 0.5, 0.4, -0.3, 0.1, 0.02, 0.2, 0.4])
    P = None
    worst = 0.0
    for _ in range(50):
        x = x + 1e-3 * model.xdot(x, np.array([1.0, 0.5, 25.0, 0.0]))
        A, _ = model.jacobians(x, np.array([1.0, 0.5, 25.0, 0.0]))
        P = solver.solve(A, E_VELOCITY, P)
        ref = solve_hinf_riccati(A, E_VELOCITY, Q, R, rho, input_factor=1.0)
        worst = max(worst, np.abs(P - ref).max() / np.abs(ref).max())
    assert worst < 1e-5
    assert solver.stats["newton"] == 49 and solver.stats["fallback"] == 1  # the first has no warm start


def test_a_warm_start_far_from_the_solution_is_not_certified():
    rng = np.random.default_rng(0)
    A = _stable(rng, 4)
    B, Rinv, Q = rng.standard_normal((4, 2)), np.eye(2), np.eye(4)
    P, K = np.empty((4, 4)), np.empty((2, 4))
    settings = np.array([2.0, 1e-6, 6, 1.0, 0.0])
    status = kernels().riccati_warm(A, B, Rinv, np.zeros((4, 4)), Q, -np.eye(4), settings, P, K)
    assert status != newton_kleinman.ACCEPTED


def test_guard_silences_clamps_replaces_and_counts():
    mem = np.zeros(9)
    u, V = np.array([1.0, 2.0, 3.0, 4.0]), np.array([7.0])
    limits, actuated = np.array([10.0, 10.0, 300.0, 1.0]), np.array([1.0, 0.0, 1.0, 1.0])
    laws.guard(np.array([5.0, 5.0, 500.0, -0.5]), 2.0, limits, actuated, np.ones(4), u, V, mem)
    np.testing.assert_array_equal(u, [5.0, 0.0, 300.0, -0.5])  # the absent actuator silent, the quill clamped
    assert mem[laws.SATURATED] == 1 and mem[laws.NONFINITE] == 0 and V[0] == 2.0
    held = u.copy()
    laws.guard(np.array([np.nan, 1.0, 1.0, 1.0]), np.inf, limits, actuated, 2 * np.ones(4), u, V, mem)
    np.testing.assert_array_equal(u, held)  # the held torque, not NaN
    assert mem[laws.NONFINITE] == 1 and V[0] == 2.0
    np.testing.assert_array_equal(mem[:4], 2.0)  # the next update's a_prev


def _drake_inverse_dynamics(model, q, v, a):
    from pydrake.multibody.tree import MultibodyForces

    from scara_drake.robot.plant import make_plant

    plant = make_plant(params=model.params)
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, q)
    plant.SetVelocities(ctx, v)
    forces = MultibodyForces(plant)
    plant.CalcForceElementsContribution(ctx, forces)
    return plant.CalcInverseDynamics(ctx, a, forces)


def test_computed_torque_is_the_inverse_dynamics_of_the_pd_acceleration(model):
    """Drake's inverse dynamics is the oracle: u = M (a_ref - Kd e' - Kp e) + C + G + d~."""
    rng = np.random.default_rng(5)
    kp, kd = np.array([100.0, 90.0, 80.0, 70.0]), np.array([20.0, 19.0, 18.0, 17.0])
    cfg = np.concatenate([[laws.COMPUTED_TORQUE, 1e-3, model.params.g, 0.0], kp, kd, np.full(4, 1e3), np.ones(4)])
    for _ in range(5):
        x, x_ref = rng.uniform(-1, 1, 8), rng.uniform(-1, 1, 8)
        a_ref = rng.uniform(-2, 2, 4)
        out = np.empty(5)
        kernels().acceleration_law_into(cfg, x, x_ref, a_ref, model.theta_params, out)
        e, de = x[0::2] - x_ref[0::2], x[1::2] - x_ref[1::2]
        expected = _drake_inverse_dynamics(model, x[0::2], x[1::2], a_ref - kd * de - kp * e)
        np.testing.assert_allclose(out[:4], expected, rtol=1e-10, atol=1e-10)
        assert out[4] == pytest.approx(0.5 * (de @ de + e @ (kp * e)), rel=1e-12)


def test_the_midpoint_is_half_a_period_ahead(model):
    x, x_ref = np.array([0.1, 0.2, 0.3, -0.4, 0.1, 0.05, 0.0, 1.0]), np.array([0.1, 0.3, 0.3, -0.2, 0.1, 0.0, 0.0, 0.9])
    a_ref, a_prev, u = np.array([1.0, -1.0, 0.5, 2.0]), np.array([0.8, -1.2, 0.5, 2.2]), np.array([1.0, 2.0, 30.0, 0.0])
    x_mid, x_ref_mid, a_mid = laws.midpoint(x, x_ref, a_ref, a_prev, u, model.theta_params, model.params.g, 1e-3)
    h = 0.5e-3
    np.testing.assert_allclose(x_mid, x + h * model.xdot(x, u), rtol=1e-14)
    np.testing.assert_allclose(x_ref_mid[0::2], x_ref[0::2] + h * x_ref[1::2] + 0.5 * h * h * a_ref, rtol=1e-14)
    np.testing.assert_allclose(x_ref_mid[1::2], x_ref[1::2] + h * a_ref, rtol=1e-14)
    np.testing.assert_allclose(a_mid, 1.5 * a_ref - 0.5 * a_prev, rtol=1e-14)


def test_the_dynamics_kernel_is_plausible_where_the_mass_matrix_is(model):
    assert dynamics.plausible(model.theta_params)
    bad = model.theta_params.copy()
    bad[4] = 10.0  # I4 larger than the arm's p3: M indefinite
    assert not dynamics.plausible(bad)
    bad = model.theta_params.copy()
    bad[6] = -0.1  # negative friction
    assert not dynamics.plausible(bad)
