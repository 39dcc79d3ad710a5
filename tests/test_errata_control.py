"""Errata E20-E27: sections 4-5 (H-infinity control, the H-infinity Kalman filter) and the
printed tables. Each test evaluates the printed form and shows that it fails where the
corrected form works; docs/ERRATA.md quotes the numbers measured here."""

import csv

import numpy as np
import pytest

from scara_drake.control.hinf_controller import NonlinearHinfController, default_hinf_weights
from scara_drake.control.riccati import RiccatiError, min_feasible_rho, solve_hinf_riccati
from scara_drake.estimation.hinf_kalman_filter import discretize
from scara_drake.kernels.dynamics import rk4_step
from scara_drake.robot.crosscheck import DrakeReference
from scara_drake.sim.simulate import simulate
from scara_drake.studies.paper_tables import PACKAGED_DIR

REFERENCE = PACKAGED_DIR  # the printed tables ship with the package


@pytest.fixture(scope="module")
def hold_runs():
    """A constant hold with the quill high in its stroke (0.205 m, so that the sag stays above
    the lower stop), 4 s, no noise: the printed law and the feedforward law."""
    from scara_drake.robot.reference import Constant, ProfileTrajectory

    hold = ProfileTrajectory("quill_high_hold", [Constant(0.5), Constant(0.8), Constant(0.205), Constant(0.6)],
                             duration=4.0, x0=[0.2, 0, 0.5, 0, 0.15, 0, 0.3, 0])
    return {law: simulate(reference=hold, duration_s=4.0, noise_std=0.0, controller=name)
            for law, name in (("paper", "hinf-printed"), ("feedforward", "hinf"))}


def test_E20_printed_law_cannot_hold_the_quill(model, hold_runs):
    """u = -K e (eq. 81/91) leaves the gravity force p4 g to the feedback: the quill settles
    where -K_p e_p = G, i.e. e_p = -K_p^-1 G. Measured: quill error -0.1954 m (from 0.205 m down
    to 0.0096 m, nearly the whole 0.21 m stroke) against the prediction -0.1954 m; the
    feedforward law u = u_ref - K e holds it to < 1e-6 m."""
    paper, ff = hold_runs["paper"], hold_runs["feedforward"]
    x_end = paper.x[-1]
    controller = NonlinearHinfController(model, design="printed", law="paper")  # what hinf-printed runs
    A, B = model.jacobians(x_end, paper.u[-1])
    P = solve_hinf_riccati(A, B, controller.Q, controller.R, controller.rho)
    K = np.linalg.solve(controller.R, B.T @ P)
    e_p = -np.linalg.solve(K[:, [0, 2, 4, 6]], model.gravity(x_end[[0, 2, 4, 6]]))
    quill_error = x_end[4] - paper.x_ref[-1, 4]
    assert quill_error == pytest.approx(e_p[2], rel=0.02)
    assert quill_error < -0.15  # more than 0.15 m of sag
    assert x_end[4] > 0  # it settles above the lower stop (the transient touches it for 14 ms)
    # the revolute joints, free of gravity, converge under either law
    assert np.abs(paper.x[-1, [0, 2, 6]] - paper.x_ref[-1, [0, 2, 6]]).max() < 1e-4
    assert np.abs(ff.x[-1] - ff.x_ref[-1]).max() < 1e-5
    assert abs(ff.x[-1, 4] - ff.x_ref[-1, 4]) < 1e-6


def test_E21_small_rho_is_infeasible_not_more_robust(model):
    """Section 5.1 concludes global stability "by selecting rho sufficiently small"
    (rho^2 < |e|_Q^2 / |d|^2); but eq. (82) has no stabilizing solution below a rho_min set
    by Q and L. Measured with L = I, Q = q I, r = 0.01: rho_min = 1.03, 3.17, 10.0, 31.6 for
    q = 1, 10, 100, 1000 (~sqrt(q)); for q >= 100 within 3 % for any r in [1e-4, 1]; with
    the project's default weights (Q = diag(100, 1, ...), full R) rho_min = 1.75."""
    x = np.array([0.3, 0.1, 0.5, -0.2, 0.1, 0.0, 0.2, 0.1])
    A, B = model.jacobians(x, np.array([1.0, 1.0, 24.5, 0.0]))
    for q in [100.0, 1000.0]:
        rho_min = min_feasible_rho(A, B, q * np.eye(8), 0.01)
        assert rho_min == pytest.approx(np.sqrt(q), rel=0.05)
        for r in [1e-4, 1.0]:  # nearly independent of the input weight
            assert min_feasible_rho(A, B, q * np.eye(8), r) == pytest.approx(rho_min, rel=0.05)
        with pytest.raises(RiccatiError):
            solve_hinf_riccati(A, B, q * np.eye(8), 0.01, 0.5 * rho_min)
    Q, R, _ = default_hinf_weights(model)
    assert min_feasible_rho(A, B, Q, R) == pytest.approx(1.75, rel=0.02)


def test_E22_printed_kf_time_update_is_biased(model):
    """eq. (104) x^-(k+1) = A(k) x(k) + B(k) u(k) with the discretized Jacobians drops the
    affine term f(x*) + g(x*) u* - A x* - B u* of the linearization (eq. 19) (and writes the
    true state x(k) where the estimate is meant). Measured one-step prediction error against
    Drake's plant over Ts = 1 ms: printed 9.8e-3 (quill speed), the nonlinear RK4
    propagation used by HinfKalmanFilter < 1e-9."""
    ref = DrakeReference()
    Ts = 1e-3
    x = np.array([0.3, 0.5, 0.8, -0.4, 0.1, 0.05, 0.2, 1.0])
    u = np.array([2.0, 1.0, 24.0, 0.01])
    from pydrake.systems.analysis import Simulator

    plant, context = ref.plant, ref.context
    ref._set(x, u)
    sim = Simulator(plant, context.Clone())
    sim.get_mutable_integrator().set_target_accuracy(1e-13)
    sim.AdvanceTo(Ts)
    from scara_drake.base.state import paper_from_drake

    x_true = paper_from_drake(plant.GetPositionsAndVelocities(sim.get_context()))
    A, B = model.jacobians(x, u)
    Phi = discretize(A, Ts)
    Gamma = Ts * (np.eye(8) + 0.5 * A * Ts) @ B  # discretized B for a held u
    printed = Phi @ x + Gamma @ u
    nonlinear = rk4_step(x, u, model.theta_params, model.params.g, Ts)  # the filter's propagation
    assert np.abs(printed - x_true).max() > 5e-3
    assert np.abs(nonlinear - x_true).max() < 1e-9


def test_E23_without_the_wrist_motor_the_wrist_angle_is_uncontrollable(model):
    """Claim (i): "applicable when the number of control inputs is not equal to the robot's
    number of DOFs". With the wrist actuator removed, nothing depends on theta4 and
    theta4'' = theta1'' + theta2'' - (b4/p5) theta4': the mode of x7 (eigenvalue 0) is
    uncontrollable (PBH rank 7 < 8), so eq. (82) has no stabilizing solution with x7 in the
    error; without x7 it has one."""
    x = np.array([0.3, 0.0, 0.5, 0.0, 0.1, 0.0, 0.2, 0.0])
    A, B = model.jacobians(x, np.array([0.0, 0.0, 24.525, 0.0]))
    B3 = B[:, :3]
    assert np.linalg.matrix_rank(np.hstack([A, B3]), tol=1e-9) == 7  # PBH test at lambda = 0
    assert np.linalg.matrix_rank(np.hstack([A, B]), tol=1e-9) == 8
    Q, R, rho = default_hinf_weights(model)
    with pytest.raises(RiccatiError):
        solve_hinf_riccati(A, B3, Q, R[:3, :3], rho)
    keep = np.array([True] * 6 + [False, True])
    P = solve_hinf_riccati(A[np.ix_(keep, keep)], B3[keep], Q[keep], R[:3, :3], rho)
    assert np.linalg.eigvalsh(P).min() > 0


def test_E24_lemma_eq96_misses_P_and_a_transpose():
    """eq. (96) prints 1/2 e^T L d + 1/2 d L^T P e - ...; eq. (98) (the one used) has
    1/2 e^T P L d + 1/2 d^T L^T P e. The corrected left side minus the right side is
    -1/2 |P e / rho - rho d|^2 <= 0; the printed one adds 1/2 e^T (I - P) d, which is positive
    near d = P e / rho^2 when P < I (measured: up to +0.72 at rho = 2)."""
    rng = np.random.default_rng(0)
    n, rho = 8, 2.0
    P = np.diag(rng.uniform(0.1, 0.5, n))
    L = np.eye(n)
    worst_printed = worst_corrected = -np.inf
    for _ in range(2000):
        e = rng.standard_normal(n)
        d = P @ e / rho**2 + 0.01 * rng.standard_normal(n)
        common = -(1 / (2 * rho**2)) * e @ P @ L @ L.T @ P @ e - 0.5 * rho**2 * d @ d
        printed = 0.5 * e @ L @ d + 0.5 * d @ L.T @ P @ e + common
        corrected = 0.5 * e @ P @ L @ d + 0.5 * d @ L.T @ P @ e + common
        worst_printed = max(worst_printed, printed)
        worst_corrected = max(worst_corrected, corrected)
    assert worst_corrected <= 1e-9  # (98): always <= 0 (a completed square)
    assert worst_printed > 0  # the printed left side is not bounded by 1/2 rho^2 |d|^2


def _table(name):
    with open(REFERENCE / name) as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].startswith("#")]
    return rows[0], {r[0]: np.array([float(v) for v in r[1:]]) for r in rows[1:]}


def test_E25_printed_tables_disagree_with_themselves():
    """The paper does not say which test Tables II and VII use; their 0 % rows equal test 3 of
    Tables I and VI in most columns (6 of 8 and 5 of 8), not all. Printed: x3 0.0866 vs
    0.0865, x5 0.0617 vs 0.0547 (H-inf); x4 0.2354 vs 0.2554, x5 0.1898 vs 0.1896, x7 0.2381 vs
    0.2781 (flatness). Table II's x1 column is not monotonic at 50 % (0.0295 between 0.0286 and
    0.0284)."""
    header, t1 = _table("paper_table01_hinf_rmse_nominal.csv")
    _, t2 = _table("paper_table02_hinf_rmse_m2_change.csv")
    _, t6 = _table("paper_table06_flat_rmse_nominal.csv")
    _, t7 = _table("paper_table07_flat_rmse_m2_change.csv")
    states = header[1:]
    hinf_diff = [s for s, a, b in zip(states, t1["3"], t2["0"]) if a != b]
    flat_diff = [s for s, a, b in zip(states, t6["3"], t7["0"]) if a != b]
    assert hinf_diff == ["x3", "x5"]  # the six others are equal: test 3 is the likeliest source
    assert flat_diff == ["x4", "x5", "x7"]
    for other in ("1", "2", "4", "5", "6", "7", "8"):  # no other test matches that well
        assert sum(a == b for a, b in zip(t1[other], t2["0"])) < 6
    x1 = [t2[k][0] for k in ["40", "50", "60"]]
    assert x1[1] > x1[0] > x1[2]


def test_E26_eq82_is_not_the_riccati_equation_of_cost_80(model):
    """For J = 1/2 int(e'Qe + u'Ru - rho^2 d'd) (eq. 80, R in place of r I) and V = 1/2 e'Pe, the
    Isaacs equation min_u max_d [1/2 e'Qe + 1/2 u'Ru - 1/2 rho^2 d'd + e'P(Ae + Bu + Ld)] = 0
    has the saddle point u = -R^-1 B'P e, d = L'P e / rho^2 and the Riccati equation
    A'P + PA + Q - P (B R^-1 B' - L L' / rho^2) P = 0. The printed eq. (82) has 2 B R^-1 B':
    it is that equation for the input weight R/2, whose saddle-point gain is 2 R^-1 B'P, so
    the printed law (81) applies half the gain its own equation designs.

    Measured at mid-range (Q = diag(100, 1) per joint, R = M^-T M^-1, rho = 1.3 rho_min): the
    Isaacs residual of the consistent P is ~1e-12 of 1/2 e'Qe, of the printed P 0.5-1.5; the
    printed P(R) equals the consistent P(R/2) to round-off; the applied loop's per-joint
    natural frequency is 1/sqrt(2) of the designed one (wn^2, the stiffness, is half)."""
    from scara_drake.control.tuning import joint_modes, mid_range_point

    x, u = mid_range_point(model)
    A, B = model.jacobians(x, u)
    Q = np.diag(np.tile([100.0, 1.0], 4))
    minv = model.mass_matrix_inverse(model.params.q_mid)
    R = minv.T @ minv
    rho = 1.3 * min_feasible_rho(A, B, Q, R, input_factor=1.0)
    P_consistent = solve_hinf_riccati(A, B, Q, R, rho, input_factor=1.0)
    P_printed = solve_hinf_riccati(A, B, Q, R, rho, input_factor=2.0)

    def isaacs_residual(P, e):
        u_star = -np.linalg.solve(R, B.T @ P @ e)
        d_star = P @ e / rho**2
        hamiltonian = 0.5 * e @ Q @ e + 0.5 * u_star @ R @ u_star - 0.5 * rho**2 * d_star @ d_star \
            + e @ P @ (A @ e + B @ u_star + d_star)
        return hamiltonian / (0.5 * e @ Q @ e)

    rng = np.random.default_rng(0)
    errors = rng.normal(size=(20, 8))
    consistent = max(abs(isaacs_residual(P_consistent, e)) for e in errors)
    printed = [abs(isaacs_residual(P_printed, e)) for e in errors]
    assert consistent < 1e-9  # measured 4e-12
    assert min(printed) > 0.3 and max(printed) < 3.0  # measured 0.50 .. 1.49
    # eq. (82) with R is the consistent equation with R/2
    np.testing.assert_allclose(P_printed, solve_hinf_riccati(A, B, Q, R / 2, rho, input_factor=1.0), rtol=1e-8)
    # the applied gain R^-1 B'P is half of the printed equation's own saddle-point gain 2 R^-1 B'P:
    # the stiffness (wn^2) of the applied loop is half the designed one
    applied = joint_modes(A - B @ np.linalg.solve(R, B.T @ P_printed))
    designed = joint_modes(A - B @ (2 * np.linalg.solve(R, B.T @ P_printed)))
    ratio = np.array([a[0] / d[0] for a, d in zip(applied, designed)])
    np.testing.assert_allclose(ratio**2, 0.5, rtol=0.05)  # measured 0.49-0.51 (friction, coupling)


def _operating_point_run(op, duration):
    # at 10 rad/s with the parameter-estimating filter, where it was measured (the erratum is
    # the printed linearization point, not a bandwidth)
    return simulate("setpoint3", duration_s=duration, noise_std=0.0, figures=False, controller="hinf-parameters",
                    controller_options={"operating_point": op})


def test_E27_linearizing_at_the_last_torque_chatters_while_it_saturates():
    """Section 4.2 linearizes at (x(t), u(t - Ts)). The gain then depends on the torque it just
    produced, a one-sample loop u -> A(u) -> K -> u, and while the shoulder saturates in the
    initial transient of setpoint3 it oscillates at the Nyquist frequency. Measured, no noise,
    first 0.3 s: max |second difference of u| 111.9 N m at u(t - Ts), 10 saturated updates;
    0.0068 N m and none at u_ref (the reference's torque on the model). Bounds 50 and 0.1."""
    d2 = {}
    for op in ("previous", "reference"):
        r = _operating_point_run(op, 0.3)
        d2[op] = (np.abs(np.diff(r.u, n=2, axis=0)).max(), r.counters["controller_saturated_updates"])
    assert d2["previous"][0] > 50.0 and d2["previous"][1] > 0
    assert d2["reference"][0] < 0.1 and d2["reference"][1] == 0


@pytest.mark.slow
def test_E27_the_reference_operating_point_tracks_the_same():
    """5 s of setpoint3 without noise: the 2nd-half RMSE per position at u_ref equals the one
    at u(t - Ts) to 1e-3 relative (measured: 4.97e-7, 5.50e-7, 6.6e-8, 8.00e-7 both ways)."""
    rmse = {}
    for op in ("previous", "reference"):
        r = _operating_point_run(op, 5.0)
        n = len(r.t) // 2
        rmse[op] = np.sqrt(((r.x[n:] - r.x_ref[n:])[:, [0, 2, 4, 6]] ** 2).mean(axis=0))
    np.testing.assert_allclose(rmse["reference"], rmse["previous"], rtol=1e-3)
