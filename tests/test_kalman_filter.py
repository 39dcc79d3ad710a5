"""HinfKalmanFilter as a LeafSystem on its own (issue #3, items 3 and 9), against a textbook
filter written here (the time update by RK4 and the second-order Phi, eq. (103) in its
printed D form): the kernel (scara_drake.kernels.hinf_filter) is the only implementation in the package."""

import numpy as np
import pytest

from scara_drake.base.errors import ConfigError
from scara_drake.base.state import paper_from_drake
from scara_drake.estimation.hinf_kalman_filter import C_POSITIONS, HinfKalmanFilter, ThetaTooLargeError

X0 = np.array([0.3, 0.2, 0.5, -0.1, 0.1, 0.05, 0.2, 0.3])
U = np.array([2.0, 1.0, 25.0, 0.01])


def _context(kf, y, u=U, steps=0):
    context = kf.CreateDefaultContext()
    kf.GetInputPort("y").FixValue(context, y)
    kf.GetInputPort("u").FixValue(context, u)
    if steps:
        kf.set_posterior(context, updates=steps)
    return context


def _after(kf, context):
    """A copy of the context after the periodic update (read through the named accessors)."""
    after = context.Clone()
    after.SetDiscreteState(kf.EvalUniquePeriodicDiscreteUpdate(context))
    return after


def test_ports(model):
    kf = HinfKalmanFilter(model, x0=X0)
    assert [kf.get_input_port(i).get_name() for i in range(2)] == ["y", "u"]
    assert [(kf.get_output_port(i).get_name(), kf.get_output_port(i).size()) for i in range(3)] == [
        ("x_hat", 8), ("theta_hat", 9), ("d_hat", 4)]
    # x_hat at t_k uses y(t_k) and the torque held over the last period
    assert kf.HasDirectFeedthrough(kf.GetInputPort("y").get_index(), kf.GetOutputPort("x_hat").get_index())
    # without parameter states the controller is given the nominal parameters and no force
    context = _context(kf, X0[[0, 2, 4, 6]])
    np.testing.assert_array_equal(kf.GetOutputPort("theta_hat").Eval(context), model.theta_params)
    np.testing.assert_array_equal(kf.GetOutputPort("d_hat").Eval(context), np.zeros(4))


def rk4_step(model, x, u, h):
    """The textbook classical Runge-Kutta step of x' = f(x) + g(x) u."""
    k1 = model.xdot(x, u)
    k2 = model.xdot(x + 0.5 * h * k1, u)
    k3 = model.xdot(x + 0.5 * h * k2, u)
    k4 = model.xdot(x + h * k3, u)
    return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def _prior(model, kf, x, P, u):
    """The time update by hand: RK4 for the estimate, Phi = I + A Ts + (A Ts)^2 / 2."""
    A, _ = model.jacobians(x, u)
    At = A * kf.Ts
    Phi = np.eye(8) + At + 0.5 * At @ At
    return rk4_step(model, x, u, kf.Ts), Phi @ P @ Phi.T + kf.Qn


def _by_hand(model, kf, x, P, y, u, theta, propagate=True):
    if propagate:
        x, P = _prior(model, kf, x, P, u)
    C, Rinv = C_POSITIONS, np.linalg.inv(kf.Rn)
    D = np.linalg.inv(np.eye(8) - theta * kf.W @ P + C.T @ Rinv @ C @ P)  # eq. (103)
    K = P @ D @ C.T @ Rinv
    return x + K @ (y - C @ x), P @ D


@pytest.mark.parametrize("theta", [0.0, 0.05])
def test_one_update_by_hand(model, theta):
    kf = HinfKalmanFilter(model, x0=X0, theta=theta, R=1e-6)
    y = X0[[0, 2, 4, 6]] + np.array([1e-3, -2e-3, 5e-4, 1e-3])
    context = _context(kf, y, steps=5)  # not the first sample: the time update runs
    after = _after(kf, context)
    x_expected, P_expected = _by_hand(model, kf, X0, kf.P0, y, U, theta)
    z, P = kf.posterior(after)
    # the Joseph form + the H-inf correction equal eq. (103)'s D form to round-off
    np.testing.assert_allclose(z, x_expected, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(P, P_expected, rtol=1e-8, atol=1e-18)
    np.testing.assert_allclose(paper_from_drake(kf.GetOutputPort("x_hat").Eval(context)), x_expected, rtol=1e-10,
                               atol=1e-14)
    assert kf.counters(after)["updates"] == 6


def test_first_sample_is_measurement_update_only(model):
    kf = HinfKalmanFilter(model, x0=X0, theta=0.0, R=1e-6)
    y = X0[[0, 2, 4, 6]] + 1e-3
    x_expected, _ = _by_hand(model, kf, X0, kf.P0, y, U, 0.0, propagate=False)
    np.testing.assert_allclose(paper_from_drake(kf.GetOutputPort("x_hat").Eval(_context(kf, y))), x_expected,
                               rtol=1e-10)


def _first_update(kf, y):
    """(z, P) after the first sample (a measurement update only)."""
    return kf.posterior(_after(kf, _context(kf, y)))


def test_theta_zero_is_the_standard_kalman_filter(model):
    """With theta = 0, P(k) = (P^-^-1 + C^T R^-1 C)^-1: the standard information form."""
    kf = HinfKalmanFilter(model, x0=X0, theta=0.0, R=1e-6)
    _, P = _first_update(kf, X0[[0, 2, 4, 6]])  # the Joseph form of the full Kalman gain
    info = np.linalg.inv(kf.P0) + C_POSITIONS.T @ np.linalg.inv(kf.Rn) @ C_POSITIONS
    np.testing.assert_allclose(P, np.linalg.inv(info), rtol=1e-9)


def test_theta_enlarges_the_covariance(model):
    y = X0[[0, 2, 4, 6]]
    P0 = _first_update(HinfKalmanFilter(model, x0=X0, theta=0.0, R=1e-6), y)[1]
    P1 = _first_update(HinfKalmanFilter(model, x0=X0, theta=10.0, R=1e-6), y)[1]
    assert np.linalg.eigvalsh(P1 - P0).min() > 0


def test_too_large_theta_fails_clearly(model):
    kf = HinfKalmanFilter(model, x0=X0, theta=1e6)
    with pytest.raises(ThetaTooLargeError, match=r"theta = 1e\+06 is too large"):
        kf.check_theta(X0, U)
    HinfKalmanFilter(model, x0=X0, theta=0.01).check_theta(X0, U)  # the default passes


def test_too_large_theta_at_run_time_falls_back_and_counts(model):
    kf = HinfKalmanFilter(model, x0=X0, theta=1e6)
    after = _after(kf, _context(kf, X0[[0, 2, 4, 6]], steps=3))
    assert kf.counters(after)["theta_violations"] == 1
    assert np.all(np.isfinite(kf.posterior(after)[0]))


def test_nonfinite_channel_is_rejected_and_the_others_used(model):
    kf = HinfKalmanFilter(model, x0=X0, R=1e-6)
    y = X0[[0, 2, 4, 6]] + 1e-3
    y[1] = np.nan
    after = _after(kf, _context(kf, y, steps=2))
    assert kf.counters(after)["rejected_measurements"] == 1 and kf.counters(after)["dropouts"] == 0
    # by hand: eq. (103) with C and R restricted to the three finite channels
    x_prior, P_prior = _prior(model, kf, X0, kf.P0, U)
    keep = [0, 2, 3]
    C, Rinv = C_POSITIONS[keep], np.linalg.inv(kf.Rn[np.ix_(keep, keep)])
    D = np.linalg.inv(np.eye(8) - kf.theta * kf.W @ P_prior + C.T @ Rinv @ C @ P_prior)
    x_expected = x_prior + P_prior @ D @ C.T @ Rinv @ (y[keep] - C @ x_prior)
    np.testing.assert_allclose(kf.posterior(after)[0], x_expected, rtol=1e-10)


def test_dropout_is_predict_only(model):
    kf = HinfKalmanFilter(model, x0=X0)
    after = _after(kf, _context(kf, np.full(4, np.nan), steps=2))
    assert kf.counters(after)["dropouts"] == 1
    z, P = kf.posterior(after)
    np.testing.assert_allclose(z, rk4_step(model, X0, U, kf.Ts), rtol=1e-12)
    np.testing.assert_allclose(P, _prior(model, kf, X0, kf.P0, U)[1], rtol=1e-12)


def test_spike_is_gated(model):
    """A 0.05 m jump on the quill is ~10^3 standard deviations of the innovation: gated."""
    kf = HinfKalmanFilter(model, x0=X0, R=1e-10, P0=np.tile([1e-10, 1e-6], 4))
    x_prior = _prior(model, kf, X0, kf.P0, U)[0]
    y = x_prior[[0, 2, 4, 6]].copy()
    y[2] += 0.05
    after = _after(kf, _context(kf, y, steps=2))
    assert kf.counters(after)["gated_measurements"] == 1
    assert abs(kf.posterior(after)[0][4] - x_prior[4]) < 1e-9  # the spike did not move the quill
    assert kf.gated_run(after)[2] == 1  # one gated sample in a row on channel 3


def test_gated_channel_resyncs_after_a_run_of_rejections(model):
    kf = HinfKalmanFilter(model, x0=X0, R=1e-10, P0=np.tile([1e-10, 1e-6], 4), resync_after=3)
    x_prior = _prior(model, kf, X0, kf.P0, U)[0]
    y = x_prior[[0, 2, 4, 6]].copy()
    y[2] += 0.05
    context = _context(kf, y, steps=2)
    kf.set_posterior(context, gated_run=[0, 0, 3, 0])  # channel 3 already gated 3 times in a row
    after = _after(kf, context)
    assert kf.counters(after)["gate_resyncs"] == 1 and kf.counters(after)["gated_measurements"] == 0
    # accepted: with prior and noise variances equal (1e-10) the estimate moves half of the 0.05 jump
    assert kf.posterior(after)[0][4] - x_prior[4] > 0.02


def test_estimates_velocities_from_positions(model):
    """Open loop, constant torque, noisy positions: the velocity estimate converges."""
    rng = np.random.default_rng(0)
    kf = HinfKalmanFilter(model, x0=np.where(np.arange(8) % 2, 0.0, X0), R=1e-10)
    x_true = X0.copy()
    u = np.array([0.0, 0.0, 24.525, 0.0])
    context = _context(kf, x_true[[0, 2, 4, 6]], u)
    for k in range(300):
        if k:
            x_true = rk4_step(model, x_true, u, kf.Ts)
        kf.GetInputPort("y").FixValue(context, x_true[[0, 2, 4, 6]] + 1e-5 * rng.standard_normal(4))
        context = _after(kf, context)
    x = kf.posterior(context)[0]
    # measured after 0.3 s, from an initial velocity error of 0.3 rad/s: velocity errors
    # 5.5e-4 (1.2e-3 after 10 ms), position errors 3.3e-6; bounds ~5x
    assert np.abs(x - x_true)[1::2].max() < 3e-3
    assert np.abs(x - x_true)[0::2].max() < 2e-5


def test_payload_prior_correlates_the_parameters_along_the_payload_direction(model):
    """payload_prior_kg = s adds s^2 v v^T to the parameters' prior covariance, v = d theta / d m
    of a payload on the tool (p1..p4; not p5, not the friction)."""
    plain = HinfKalmanFilter(model, parameters=True)
    prior = HinfKalmanFilter(model, parameters=True, payload_prior_kg=2.0)
    v = HinfKalmanFilter.payload_direction(model)
    assert np.all(v[:4] > 0) and np.all(v[4:] == 0)
    from scara_drake.robot.model import ScaraModel

    np.testing.assert_allclose(ScaraModel(model.params.with_payload(2.0)).theta_params,
                               model.theta_params + 2.0 * v, rtol=1e-12)  # linear in the mass
    t = prior.theta_slice
    np.testing.assert_allclose(prior.P0[t, t] - plain.P0[t, t], 4.0 * np.outer(v, v), rtol=1e-12, atol=0)
    np.testing.assert_array_equal(prior.P0[:8, :8], plain.P0[:8, :8])
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match=f"payload_prior_kg = {bad!r}"):
            HinfKalmanFilter(model, parameters=True, payload_prior_kg=bad)


def test_payload_prior_moves_the_arm_masses_with_the_gravity_it_sees():
    """The standard cycle with an unknown 2 kg payload, 20 ms in: without the prior only p4
    (the quill's gravity) has moved; with a 2 kg prior p1..p3 follow it (measured: p1 at
    0.001 and 0.876 of its true change, p4 at 0.87 and 0.93)."""
    from scara_drake.robot.model import ScaraModel
    from scara_drake.sim.closed_loop import build_closed_loop
    from scara_drake.sim.scenario import resolve_scenario

    base = resolve_scenario("cycle_payload_2kg")
    nominal = ScaraModel(base.replace(robot={"payload_kg": 0.0}).true_params()).theta_params
    true = ScaraModel(base.true_params()).theta_params
    share = {}
    for sigma in (0.0, 2.0):
        # the parameter-estimating filter alone (with the forces beside it, d3 takes the
        # gravity first: the packaged cycle's filter is pinned in test_cycle.py)
        loop = build_closed_loop(base.replace(controller="hinf-parameters",
                                              estimator={"payload_prior_kg": sigma, "disturbance": "parameters",
                                                         "parameter_prior": 0.2, "parameter_walk": 3e-4,
                                                         "significance": 3.0}))
        sim = loop.create_simulator()
        sim.AdvanceTo(0.02)
        z = loop.estimator.posterior(loop.estimator.GetMyContextFromRoot(sim.get_context()))[0]
        share[sigma] = (z[loop.estimator.theta_slice] - nominal)[:4] / (true - nominal)[:4]
    assert abs(share[0.0][0]) < 0.1 and share[0.0][3] > 0.5
    assert np.all(share[2.0] > 0.5)


def test_at_rest_only_the_quills_gravity_is_learned(model):
    """A robot at rest under noise: p4 (gravity, seen at rest) still updates, the parameters
    only motion reveals do not (they learned the noise: p3 drifted to 0.46 of its value after
    190 s at rest, measured before the rest hold); with rest_speed = 0 they move."""
    q = model.params.q_mid
    x = np.zeros(8)
    x[0::2] = q
    u = model.inverse_dynamics(q, np.zeros(4), np.zeros(4))
    rng = np.random.default_rng(0)
    moved = {}
    for rest_speed in (1e-2, 0.0):
        kf = HinfKalmanFilter(model, parameters=True, x0=x, R=1e-10, rest_speed=rest_speed)
        context = _context(kf, q, u)
        for _ in range(300):
            kf.GetInputPort("y").FixValue(context, q + rng.normal(0.0, 1e-5, 4))
            context = _after(kf, context)
        z = kf.posterior(context)[0]
        moved[rest_speed] = z[kf.theta_slice] - kf.theta_nominal
    held = np.delete(np.arange(9), 3)
    np.testing.assert_array_equal(moved[1e-2][held], 0.0)
    assert moved[1e-2][3] != 0.0
    assert np.abs(moved[0.0][held]).max() > 0.0


@pytest.mark.slow
def test_a_long_rest_leaves_the_estimate_and_the_controller_alone():
    """200 s of setpoint3 (at rest after ~1 s): no rho back-off, no projection, the controller's
    parameters within 1e-3 of nominal (before the rest hold: 33,427 back-offs, 9,941
    projections and p3 at 0.46; after: 0, 0, measured |theta_c / nominal - 1| = 0)."""
    from scara_drake.sim.simulate import simulate

    r = simulate("setpoint3", duration_s=200.0, log_every=100, figures=False)
    assert r.counters["controller_rho_backoffs"] == 0
    assert r.counters["kf_parameter_projections"] == 0
    assert r.metrics()["rmse_second_half"]["x5"] < 1e-5  # measured 1.1e-6
