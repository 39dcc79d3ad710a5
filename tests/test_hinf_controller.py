"""NonlinearHinfController as a LeafSystem on its own (issue #3, items 2 and 9)."""

import numpy as np
import pytest

from scara_drake import ScaraModel
from scara_drake.riccati import RiccatiError, hinf_gain, solve_hinf_riccati
from scara_drake.state import split
from scara_drake.systems.hinf_controller import HINF_COUNTERS, NonlinearHinfController

X_HAT = np.array([0.31, 0.2, 0.52, -0.1, 0.11, 0.01, 0.21, 0.3])
X_REF = np.array([0.30, 0.0, 0.50, 0.00, 0.10, 0.00, 0.20, 0.0])
A_REF = np.array([0.1, -0.2, 0.05, 0.3])


@pytest.fixture(scope="module")
def model():
    return ScaraModel()


def _context(controller, x_hat=X_HAT, x_ref=X_REF, a_ref=A_REF):
    context = controller.CreateDefaultContext()
    controller.GetInputPort("x_hat").FixValue(context, x_hat)
    controller.GetInputPort("x_ref").FixValue(context, x_ref)
    controller.GetInputPort("a_ref").FixValue(context, a_ref)
    return context


def _updated(controller, context):
    state = controller.EvalUniquePeriodicDiscreteUpdate(context)
    u = state.get_vector(0).get_value().copy()
    V = state.get_vector(1).get_value()[0]
    stats = dict(zip(HINF_COUNTERS, state.get_vector(4).get_value()))
    return u, V, stats


def test_ports_and_sizes(model):
    c = NonlinearHinfController(model)
    assert [c.get_input_port(i).get_name() for i in range(c.num_input_ports())] == ["x_hat", "x_ref", "a_ref"]
    assert [c.get_input_port(i).size() for i in range(3)] == [8, 8, 4]
    assert [c.get_output_port(i).get_name() for i in range(c.num_output_ports())] == ["u", "V"]
    assert [c.get_output_port(i).size() for i in range(2)] == [4, 1]
    # zero-order hold: the output is a state, so there is no direct feedthrough
    assert not c.HasAnyDirectFeedthrough()
    period = c.GetUniquePeriodicDiscreteUpdateAttribute()
    assert period.period_sec() == 1e-3 and period.offset_sec() == 0.0


@pytest.mark.parametrize("law", ["paper", "feedforward"])
def test_one_update_by_hand(model, law):
    c = NonlinearHinfController(model, law=law, u0=[1.0, 0.5, 24.0, 0.0])
    context = _context(c)
    u, V, stats = _updated(c, context)
    # by hand: linearize at (x_hat, u(t - Ts)), eq. (82), K = R^-1 B^T P, eq. (81)/(91)
    A, B = model.jacobians(X_HAT, np.array([1.0, 0.5, 24.0, 0.0]))
    P = solve_hinf_riccati(A, B, c.Q, c.R, c.rho, method="schur")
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


def test_forced_update_does_not_run_the_periodic_event(model):
    c = NonlinearHinfController(model)
    context = _context(c)
    state = c.AllocateDiscreteVariables()
    c.CalcForcedDiscreteVariableUpdate(context, state)
    assert np.array_equal(state.get_vector(0).get_value(), np.zeros(4))
    u, _, _ = _updated(c, context)
    assert np.abs(u).max() > 1.0


def test_output_holds_the_state_between_updates(model):
    c = NonlinearHinfController(model)
    context = _context(c)
    context.SetDiscreteState(0, [1.0, 2.0, 3.0, 4.0])
    assert np.array_equal(c.GetOutputPort("u").Eval(context), [1.0, 2.0, 3.0, 4.0])


def test_riccati_failure_keeps_the_last_gain_and_counts(model):
    c = NonlinearHinfController(model, law="paper")
    context = _context(c)
    state = c.EvalUniquePeriodicDiscreteUpdate(context)
    context.SetDiscreteState(state)
    u_good = state.get_vector(0).get_value().copy()
    c.solver.rho = c.solver.rho / 100  # make eq. (82) infeasible from now on
    c.solver.LLt_rho2 = c.solver.L @ c.solver.L.T / c.solver.rho**2
    c.solver.warm_start = False
    u, _, stats = _updated(c, context)
    assert stats["riccati_failures"] == 1
    np.testing.assert_allclose(u, u_good, rtol=1e-6)  # same gain, same error -> same torque
    assert np.all(np.isfinite(u))


def test_nonfinite_estimate_never_gives_nonfinite_torque(model):
    c = NonlinearHinfController(model)
    x_bad = X_HAT.copy()
    x_bad[3] = np.nan
    u, V, stats = _updated(c, _context(c, x_hat=x_bad))
    assert np.all(np.isfinite(u)) and np.isfinite(V)
    assert stats["nonfinite_outputs"] == 1


def test_torque_is_clamped_to_the_effort_limits(model):
    c = NonlinearHinfController(model)
    far = X_REF.copy()
    far[0] += 1.5
    u, _, stats = _updated(c, _context(c, x_hat=far))
    assert np.all(np.abs(u) <= np.array(model.params.effort_limit))
    assert stats["saturated_updates"] == 1


def test_feasibility_check_reports_the_smallest_rho(model):
    c = NonlinearHinfController(model, Q=100.0, rho=1.0)
    with pytest.raises(RiccatiError, match=r"smallest feasible rho at the initial state is ([0-9.]+)") as err:
        c.check_feasible(X_REF)
    rho_min = float(err.value.args[0].rsplit(" ", 1)[-1])
    assert 10.0 <= rho_min <= 10.3  # ~sqrt(max Q_ii) with L = I (measured 10.1)
    NonlinearHinfController(model, Q=100.0, rho=1.01 * rho_min).check_feasible(X_REF)


def test_scalar_r_makes_wrist_poles_too_fast_for_the_sampling(model):
    """The prototype finding: r = 0.01, Q = 10 I gives poles ~1.8e4 rad/s, |p| Ts >> 1."""
    c = NonlinearHinfController(model, Q=10.0, R=0.01, rho=10.0)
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
    state = c.EvalUniquePeriodicDiscreteUpdate(context)
    u = state.get_vector(0).get_value()
    q_d, v_d = split(X_REF)
    h = 0.5e-3
    u_ff = model.inverse_dynamics(q_d + h * v_d + 0.5 * h * h * a_now, v_d + h * a_now, a_now + 0.5 * (a_now - a_prev))
    K = state.get_vector(2).get_value().reshape(4, 8)
    np.testing.assert_allclose(u, u_ff - K @ (X_HAT - X_REF), rtol=1e-10)
    c_plain = NonlinearHinfController(model, feedforward_midpoint=False)
    u_plain, _, _ = _updated(c_plain, _context(c_plain))
    assert np.abs(u_plain - u).max() > 1e-6  # the option changes the torque


def test_feedforward_flag_selects_the_law(model):
    assert NonlinearHinfController(model, feedforward=False).law == "paper"
    assert NonlinearHinfController(model, feedforward=True).law == "feedforward"
    assert NonlinearHinfController(model).law == "feedforward"
