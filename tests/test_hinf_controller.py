"""NonlinearHinfController as a LeafSystem on its own (issue #3, items 2 and 9)."""

import numpy as np
import pytest
from helpers import A_REF, after_update, fixed_context, one_update

from scara_drake.base.state import split
from scara_drake.control.hinf_controller import NonlinearHinfController
from scara_drake.control.riccati import RiccatiError, hinf_gain, solve_hinf_riccati
from scara_drake.robot.model import ScaraModel

# a reference at rest, so that the printed law (no feedforward) is checked on a plain error
X_HAT = np.array([0.31, 0.2, 0.52, -0.1, 0.11, 0.01, 0.21, 0.3])
X_REF = np.array([0.30, 0.0, 0.50, 0.00, 0.10, 0.00, 0.20, 0.0])


def _context(controller, x_hat=X_HAT, x_ref=X_REF, a_ref=A_REF):
    return fixed_context(controller, x_hat, x_ref, a_ref)


_updated = one_update




@pytest.mark.parametrize("law", ["paper", "feedforward"])
def test_one_update_by_hand_printed_design(model, law):
    """design="printed": linearize at (x_hat, u(t - Ts)), eq. (82) as printed (2 B R^-1 B^T),
    K = R^-1 B^T P, eq. (81)/(91)."""
    c = NonlinearHinfController(model, design="printed", law=law, u0=[1.0, 0.5, 24.0, 0.0])
    u, V, stats = _updated(c, _context(c))
    A, B = model.jacobians(X_HAT, np.array([1.0, 0.5, 24.0, 0.0]))
    P = solve_hinf_riccati(A, B, c.Q, c.R, c.rho, method="schur")  # input factor 2: the print
    K = hinf_gain(B, c.R, P)
    e = X_HAT - X_REF
    expected = -K @ e
    if law == "feedforward":
        # first update: no previous a_ref, so the midpoint extrapolation uses a constant A_REF
        q_d, v_d = split(X_REF)
        h = 0.5e-3
        expected = expected + model.inverse_dynamics(q_d + h * v_d + 0.5 * h * h * A_REF, v_d + h * A_REF, A_REF)
    np.testing.assert_allclose(u, expected, rtol=1e-7, atol=1e-9)
    assert V == pytest.approx(0.5 * e @ P @ e, rel=1e-7)
    assert stats["updates"] == 1 and stats["riccati_failures"] == 0


def test_one_update_by_hand_consistent_design(model):
    """The default: the Riccati equation of cost (80) (input factor 1, ERRATA E26) on the
    acceleration-normalized plant, R(q) = M^-T M^-1: S = E E^T - I / rho^2, the torque gain
    M(q_hat) E^T P; the tuned Q and rho of data/hinf_tuning.json; linearized at u_ref, the
    reference's torque (ERRATA E27), not at the held u0."""
    c = NonlinearHinfController(model, law="paper", u0=[1.0, 0.5, 24.0, 0.0])
    assert c.scheduled and c.input_factor == 1.0 and c.operating_point == "reference"
    u, V, _ = _updated(c, _context(c))
    q_d, v_d = split(X_REF)
    A, B = model.jacobians(X_HAT, model.inverse_dynamics(q_d, v_d, A_REF))
    M = model.mass_matrix(X_HAT[[0, 2, 4, 6]])
    R = np.linalg.inv(M) .T @ np.linalg.inv(M)
    P = solve_hinf_riccati(A, B, c.Q, R, c.rho, input_factor=1.0)  # the same P with R(q) and the real B
    K = np.linalg.solve(R, B.T @ P)
    e = X_HAT - X_REF
    np.testing.assert_allclose(u, -K @ e, rtol=1e-7, atol=1e-9)
    assert V == pytest.approx(0.5 * e @ P @ e, rel=1e-7)


def test_the_estimated_model_drives_the_law(model, params):
    """With theta_hat and d_hat connected, the linearization, the gain and the feedforward use
    the model at theta_hat and the torque is reduced by d_hat."""
    heavy = model.with_theta(ScaraModel(params.with_m2_change(0.6).with_payload(1.0)).theta_params)
    d_hat = np.array([0.5, -0.2, 3.0, 0.01])
    c = NonlinearHinfController(model)
    context = _context(c)
    c.GetInputPort("theta_hat").FixValue(context, heavy.theta_params)
    c.GetInputPort("d_hat").FixValue(context, d_hat)
    u, _, _ = _updated(c, context)
    twin = NonlinearHinfController(heavy)  # the same controller built on the heavy model,
    twin_context = _context(twin)
    twin.set_held_torque(twin_context, d_hat)  # linearized at the same felt force u + d
    u_twin, _, _ = _updated(twin, twin_context)
    np.testing.assert_allclose(u, u_twin - d_hat, rtol=1e-6, atol=1e-9)
    u_nominal, _, _ = _updated(c, _context(c))
    assert np.abs(u - u_nominal).max() > 1.0  # the estimate matters


def test_forced_update_does_not_run_the_periodic_event(model):
    c = NonlinearHinfController(model)
    context = _context(c)
    state = c.AllocateDiscreteVariables()
    c.CalcForcedDiscreteVariableUpdate(context, state)
    after = context.Clone()
    after.SetDiscreteState(state)  # a forced update: after_update would run the periodic one
    assert np.array_equal(c.GetOutputPort("u").Eval(after), np.zeros(4))
    u, _, _ = _updated(c, context)
    assert np.abs(u).max() > 1.0




def test_riccati_failure_keeps_the_last_gain_and_counts(model):
    c = NonlinearHinfController(model, law="paper", rho_backoff=())
    context = _context(c)
    context.SetDiscreteState(c.EvalUniquePeriodicDiscreteUpdate(context))
    u_good = c.GetOutputPort("u").Eval(context).copy()
    c.solver.rho = c.solver.rho / 100  # make eq. (82) infeasible from now on
    c.solver.LLt_rho2 = c.solver.L @ c.solver.L.T / c.solver.rho**2
    c.solver.warm_start = False
    u, _, stats = _updated(c, context)
    assert stats["riccati_failures"] == 1
    np.testing.assert_allclose(u, u_good, rtol=1e-6)  # same gain, same error -> same torque
    assert np.all(np.isfinite(u))


def test_rho_backoff_solves_where_rho_is_infeasible(model):
    """Where eq. (82) has no solution at rho, the period is solved at 1.5 rho, then 3 rho
    (counted as rho_backoffs), not left with a stale gain."""
    c = NonlinearHinfController(model, law="paper")
    context = _context(c)
    context.SetDiscreteState(c.EvalUniquePeriodicDiscreteUpdate(context))
    c.solver.rho = c.solver.rho / 100  # the primary rho becomes infeasible; the back-offs keep theirs
    c.solver.LLt_rho2 = c.solver.L @ c.solver.L.T / c.solver.rho**2
    c.solver.warm_start = False
    u, _, stats = _updated(c, context)
    assert stats["rho_backoffs"] == 1 and stats["riccati_failures"] == 0
    assert np.all(np.isfinite(u))






def test_feasibility_check_reports_the_smallest_rho(model):
    c = NonlinearHinfController(model, design="printed", Q=100.0, rho=1.0)
    with pytest.raises(RiccatiError, match=r"smallest feasible rho at the initial state is ([0-9.]+)") as err:
        c.check_feasible(X_REF)
    rho_min = float(err.value.args[0].rsplit(" ", 1)[-1])
    assert 10.0 <= rho_min <= 10.3  # ~sqrt(max Q_ii) with L = I (measured 10.1)
    NonlinearHinfController(model, design="printed", Q=100.0, rho=1.01 * rho_min).check_feasible(X_REF)
    with pytest.raises(RiccatiError, match="smallest feasible rho at the initial state is"):
        NonlinearHinfController(model, rho=5.0).check_feasible(X_REF)  # the default design: rho_min ~18


def test_scalar_r_makes_wrist_poles_too_fast_for_the_sampling(model):
    """The prototype finding: r = 0.01, Q = 10 I gives poles ~1.8e4 rad/s, |p| Ts >> 1."""
    c = NonlinearHinfController(model, design="printed", Q=10.0, R=0.01, rho=10.0)
    with pytest.raises(ValueError, match=r"fastest closed-loop pole \(1\.[0-9]+e\+04 rad/s\)"):
        c.check_feasible(X_REF)
    default = NonlinearHinfController(model)
    assert default.check_feasible(X_REF) * default.Ts < 0.05


def test_bad_configuration(model):
    with pytest.raises(ValueError, match="Ts = 0"):
        NonlinearHinfController(model, Ts=0)
    with pytest.raises(ValueError, match="law = 'pd'"):
        NonlinearHinfController(model, law="pd")
    with pytest.raises(ValueError, match="rho = -1"):
        NonlinearHinfController(model, rho=-1)
    with pytest.raises(ValueError, match="Q must be positive semi-definite"):
        NonlinearHinfController(model, Q=-np.ones(8))


def test_feedforward_is_evaluated_at_the_middle_of_the_hold_interval(model):
    """Second update: a_ref(t_k + Ts/2) ~ a_ref + (a_ref - a_prev)/2 and positions,
    velocities advanced by Taylor over Ts/2."""
    c = NonlinearHinfController(model)
    context = _context(c)
    context.SetDiscreteState(c.EvalUniquePeriodicDiscreteUpdate(context))
    a_prev = A_REF.copy()
    a_now = A_REF + 0.01
    c.GetInputPort("a_ref").FixValue(context, a_now)
    after = after_update(c, context)
    u = c.GetOutputPort("u").Eval(after)
    q_d, v_d = split(X_REF)
    h = 0.5e-3
    u_ff = model.inverse_dynamics(q_d + h * v_d + 0.5 * h * h * a_now, v_d + h * a_now, a_now + 0.5 * (a_now - a_prev))
    K, _ = c.gain_and_solution(after)  # the acceleration gain: the torque gain is M(q_hat) K
    np.testing.assert_allclose(u, u_ff - c.torque_gain(K, X_HAT) @ (X_HAT - X_REF), rtol=1e-10)
    c_plain = NonlinearHinfController(model, feedforward_midpoint=False)
    u_plain, _, _ = _updated(c_plain, _context(c_plain))
    assert np.abs(u_plain - u).max() > 1e-6  # the option changes the torque


def test_feedforward_flag_selects_the_law(model):
    assert NonlinearHinfController(model, feedforward=False).law_name == "paper"
    assert NonlinearHinfController(model, feedforward=True).law_name == "feedforward"
    assert NonlinearHinfController(model).law_name == "feedforward"


def test_operating_point_is_checked_and_named(model):
    with pytest.raises(ValueError, match="operating_point = 'current': must be one of previous, reference"):
        NonlinearHinfController(model, operating_point="current")
    assert NonlinearHinfController(model, design="printed").operating_point == "previous"  # the paper's
