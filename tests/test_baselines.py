"""The baselines of issue #4 item 2 (computed torque, LQR, PD + gravity) and their shared
base class HeldTorqueController: ports, one update by hand, the half-sample midpoint,
closed-loop convergence on the eight setpoint tests."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import A_REF, SETPOINTS, X_HAT, X_REF, fixed_context, one_update
from scipy.linalg import solve_continuous_are

from scara_drake.base.state import join, split
from scara_drake.control.baselines import ComputedTorqueController, LqrController, PdGravityController
from scara_drake.control.held_torque import mid_range_state
from scara_drake.control.tuning import hinf_tuning
from scara_drake.sim.simulate import simulate

CLASSES = {"computed-torque": ComputedTorqueController, "lqr": LqrController, "pd": PdGravityController}




# ---------------------------------------------------------------- one update by hand
def test_computed_torque_update_by_hand(model):
    Kp, Kd = np.array([100.0, 80.0, 120.0, 60.0]), np.array([20.0, 18.0, 22.0, 15.0])
    c = ComputedTorqueController(model, Kp=Kp, Kd=Kd)
    u, V, stats = one_update(c, fixed_context(c))  # first update: no midpoint shift
    q, v = split(X_HAT)
    q_d, v_d = split(X_REF)
    e, de = q - q_d, v - v_d
    a = A_REF - Kd * de - Kp * e
    expected = model.mass_matrix(q) @ a + model.coriolis(q, v) + model.gravity(q) + model.friction(v)
    np.testing.assert_allclose(u, expected, rtol=1e-12, atol=1e-12)
    assert V == pytest.approx(0.5 * de @ de + 0.5 * e @ (Kp * e), rel=1e-12)
    assert stats["updates"] == 1


def test_lqr_update_by_hand(model):
    """K = R^-1 B^T S from scipy's CARE on A, B at the nominal point (u = G there), with the
    tuned Q (data/hinf_tuning.json, lqr_Q) and R = M^-T M^-1 there."""
    c = LqrController(model)
    u, V, _ = one_update(c, fixed_context(c))
    x_nom = mid_range_state(model)
    G = np.array([0.0, 0.0, model.params.p[3] * model.params.g, 0.0])
    A, B = model.jacobians(x_nom, G)
    Q = np.diag(hinf_tuning(model).lqr_Q)
    minv = model.mass_matrix_inverse(split(x_nom)[0])
    R = minv.T @ minv
    S = solve_continuous_are(A, B, Q, R)
    K = np.linalg.solve(R, B.T @ S)
    e = X_HAT - X_REF
    np.testing.assert_allclose(u, -K @ e + G, rtol=1e-7, atol=1e-8)
    assert V == pytest.approx(e @ S @ e, rel=1e-7)
    # the closed loop at the nominal point is A - B K (the law's numerical linearization)
    np.testing.assert_allclose(c.closed_loop_jacobian(x_nom), A - B @ K, atol=1e-5 * np.abs(A - B @ K).max())
    assert np.all(np.linalg.eigvals(A - B @ K).real < 0)


def test_pd_update_by_hand(model):
    Kp, Kd = np.array([200.0, 30.0, 250.0, 0.1]), np.array([40.0, 6.0, 50.0, 0.02])
    c = PdGravityController(model, Kp=Kp, Kd=Kd)
    u, V, _ = one_update(c, fixed_context(c))
    q, v = split(X_HAT)
    q_d, v_d = split(X_REF)
    e, de = q - q_d, v - v_d
    expected = -Kp * e - Kd * de + np.array([0.0, 0.0, model.params.p[3] * model.params.g, 0.0])
    np.testing.assert_allclose(u, expected, rtol=1e-12, atol=1e-12)
    assert V == pytest.approx(0.5 * de @ model.mass_matrix(q) @ de + 0.5 * e @ (Kp * e), rel=1e-12)


def test_default_gains(model):
    ct = ComputedTorqueController(model)
    np.testing.assert_array_equal(ct.Kp, 100.0)
    np.testing.assert_array_equal(ct.Kd, 20.0)
    pd = PdGravityController(model)
    M = model.mass_matrix(model.params.q_mid)
    np.testing.assert_allclose(pd.Kp, 100.0 * M, rtol=1e-14)
    np.testing.assert_allclose(pd.Kd, 20.0 * M - np.diag(model.params.b), rtol=1e-14, atol=1e-15)
    # every default baseline is stable at rest at the nominal point, with |p| Ts well below 1;
    # measured fastest poles: CT 10, PD 10 (its matrix gains are M(q_mid) wn^2, ...), LQR 13.17
    # rad/s (its Q is fitted to wn = 10, zeta = 1 per joint, not pole-placed)
    for c, fastest in ((ct, 10.0), (pd, 10.0), (LqrController(model), 13.17)):
        poles = np.linalg.eigvals(c.closed_loop_jacobian(mid_range_state(model)))
        assert np.all(poles.real < 0), (c.get_name(), poles)
        assert c.check_feasible(mid_range_state(model)) == pytest.approx(fastest, rel=1e-2)
        assert fastest * c.Ts < 0.25


# ---------------------------------------------------------------- the base class
def test_second_update_is_evaluated_at_the_middle_of_the_hold_interval(model):
    """Update k >= 1: the law sees x + Ts/2 x'(x, u_prev), the reference's Taylor expansion to
    t_k + Ts/2 and a_ref + (a_ref - a_prev)/2 (HeldTorqueController.midpoint)."""
    c = ComputedTorqueController(model)
    context = fixed_context(c)
    context.SetDiscreteState(c.EvalUniquePeriodicDiscreteUpdate(context))
    u1 = context.get_discrete_state(0).get_value().copy()
    a_new = A_REF + np.array([0.2, -0.1, 0.4, 1.0])
    c.GetInputPort("a_ref").FixValue(context, a_new)
    u2, _, stats = one_update(c, context)
    h = 0.5e-3
    q_d, v_d = split(X_REF)
    x_ref_mid = join(q_d + h * v_d + 0.5 * h * h * a_new, v_d + h * a_new)
    x_mid = X_HAT + h * model.xdot(X_HAT, u1)
    expected, _ = c.control(x_mid, x_ref_mid, a_new + 0.5 * (a_new - A_REF))
    np.testing.assert_allclose(u2, expected, rtol=1e-12, atol=1e-12)
    assert stats["updates"] == 2
    # and without the midpoint the second update is the plain law at t_k
    plain = ComputedTorqueController(model, midpoint=False)
    ctx = fixed_context(plain, a_ref=a_new)
    ctx.SetDiscreteState(0, u1)
    np.testing.assert_allclose(one_update(plain, ctx)[0], plain.control(X_HAT, X_REF, a_new)[0], rtol=1e-12)




def test_absent_actuator_outputs_zero(model):
    c = ComputedTorqueController(model, actuated=(True, True, True, False))
    u, _, _ = one_update(c, fixed_context(c))
    assert u[3] == 0.0 and np.all(u[:3] != 0.0)
    full_controller = ComputedTorqueController(model)
    full, _, _ = one_update(full_controller, fixed_context(full_controller))
    np.testing.assert_array_equal(u[:3], full[:3])  # "drop": the other torques are unchanged


def test_collocated_computed_torque_gives_zero_passive_torque(model):
    """passive='collocated': the wrist's acceleration from its own row makes u4 = 0 by itself,
    and the actuated joints get exactly e'' = -Kd e' - Kp e on the model."""
    c = ComputedTorqueController(model, actuated=(True, True, True, False), passive="collocated")
    u_law, _ = c.control(X_HAT, X_REF, A_REF)
    assert abs(u_law[3]) < 1e-12
    q, v = split(X_HAT)
    qdd = model.accelerations(q, v, u_law)
    e, de = (X_HAT - X_REF)[[0, 2, 4]], (X_HAT - X_REF)[[1, 3, 5]]
    np.testing.assert_allclose(qdd[:3], A_REF[:3] - c.Kd[:3] * de - c.Kp[:3] * e, rtol=1e-10)
    with pytest.raises(ValueError, match="passive"):
        ComputedTorqueController(model, passive="ignore")


def test_bad_configuration(model):
    with pytest.raises(ValueError, match="Kp"):
        ComputedTorqueController(model, Kp=0.0)
    with pytest.raises(ValueError, match="actuated"):
        PdGravityController(model, actuated=(False,) * 4)
    with pytest.raises(ValueError, match="u_limit"):
        LqrController(model, u_limit=-1.0)
    with pytest.raises(ValueError, match="Ts"):
        PdGravityController(model, Ts=-1e-3)


# ---------------------------------------------------------------- closed loop, all 8 tests
# 2nd-half RMSE, noise 1e-5, the H-inf KF in the loop, default gains; bounds ~3x the
# measured maximum over the 8 tests (positions x1,x3,x5,x7 / velocities x2,x4,x6,x8).
# Computed torque runs the full 10 s; LQR and PD, whose errors are lags of the moving
# references, 6 s (every setpoint moves in 3-6 s), to keep the suite short:
#   computed torque, 10 s: measured max 6.1e-6 / 1.6e-4 (setpoint6; noise floor: setpoint1 1.2e-6 / 4.9e-5)
#   LQR, 6 s (no feedforward): measured max 2.1e-1 / 1.74 (setpoint6 x7, x8)
#   PD + gravity, 6 s (no feedforward): measured max 1.4e-1 / 1.08 (setpoint6 x7, x8)
# On the constant setpoint1 all three reach the noise floor (measured <= 2.4e-6 / 2.3e-4).
BOUNDS = {
    "computed-torque": (2e-5, 5e-4),
    "lqr": (6e-1, 5.0),
    "pd": (5e-1, 3.0),
}
DURATION = {"computed-torque": 10.0, "lqr": 6.0, "pd": 6.0}
SETPOINT1_BOUNDS = (1e-5, 1e-3)


@pytest.fixture(scope="module")
def baseline_runs():
    return {(name, ref): simulate(ref, controller=name, noise_std=1e-5, duration_s=DURATION[name], figures=False)
            for name in BOUNDS for ref in SETPOINTS}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(BOUNDS))
@pytest.mark.parametrize("ref", SETPOINTS)
def test_closed_loop_on_every_setpoint(baseline_runs, name, ref):
    m = baseline_runs[(name, ref)].metrics()
    r2 = np.array(list(m["rmse_second_half"].values()))
    pos, vel = BOUNDS[name] if ref != "setpoint1" else SETPOINT1_BOUNDS
    assert m["finite"] and m["counters"]["controller_nonfinite_outputs"] == 0
    assert r2[[0, 2, 4, 6]].max() < pos, r2
    assert r2[[1, 3, 5, 7]].max() < vel, r2


@pytest.mark.slow
def test_feedforward_matters(baseline_runs):
    """Computed torque beats the feedback-only baselines on every moving reference by > 100x
    in the x1, x3 position RMSE (2nd halves of the runs above; measured: >= 29000x for LQR,
    >= 11000x for PD)."""
    for ref in SETPOINTS[1:]:
        ct = max(baseline_runs[("computed-torque", ref)].metrics()["rmse_second_half"][k] for k in ("x1", "x3"))
        for name in ("lqr", "pd"):
            other = max(baseline_runs[(name, ref)].metrics()["rmse_second_half"][k] for k in ("x1", "x3"))
            assert other > 100 * ct, (ref, name, other, ct)
