"""docs/ERRATA.md E30-E37, tested: section 6 of Rigatos et al. (2023), flatness-based
control in successive loops (eq. 105-122). (Table VI/VII's disagreement is E25.)

Each test evaluates the printed form and shows it failing -- a singular matrix, a steady
offset, a lag, a diverging loop, a Lyapunov function that grows -- measured on Drake's
MultibodyPlant closed with the controller on the true state (``true_state_loop``, the
model-matched plant), and the corrected form working.

Run ``python tests/test_errata_flatness.py`` to print the measured numbers quoted in
docs/ERRATA.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import lsim

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_flatness_controller import SP1_Q, true_state_loop  # noqa: E402

from scara_drake.base.state import POSITION_INDICES, VELOCITY_INDICES, split  # noqa: E402
from scara_drake.control.flatness_controller import Z_FROM_X, FlatnessController, z_from_x  # noqa: E402
from scara_drake.control.held_torque import HeldTorqueController  # noqa: E402
from scara_drake.robot.crosscheck import DrakeReference, random_states  # noqa: E402
from scara_drake.robot.model import ScaraModel  # noqa: E402
from scara_drake.robot.reference import setpoint  # noqa: E402

K1, K2 = 5.0, 20.0  # the controller's defaults


@pytest.fixture(scope="module")
def drake():
    return DrakeReference()


def g_paper(model, x, i, j):
    """g_ij(x) of eq. (12), 1-based, i = 1..8 (state row), j = 1..4 (input)."""
    return model.g(x)[i - 1, j - 1]


# ============================================================================ printed controllers
class StepwiseFlatness(HeldTorqueController):
    """Section 6 built step by step in Python, subsystem by subsystem (the package's
    FlatnessController computes the same law in one kernel: test_the_steps_are_the_packages_law);
    the printed forms below replace one step each."""

    def __init__(self, model, K1=K1, K2=K2, **kwargs):
        super().__init__(model, name="stepwise_flatness", **kwargs)
        self.K1, self.K2 = np.full(4, float(K1)), np.full(4, float(K2))

    def virtual_input(self, z14, z14_d, z14_d_dot):
        """v1 = z_{5,8}^d = z_{1,4}^d' - K1 (z_{1,4} - z_{1,4}^d), eq. (114) with g_{1,4} = I,
        f_{1,4} = 0 (eq. 108) and the derivative restored (E31)."""
        return np.asarray(z14_d_dot) - self.K1 * (np.asarray(z14) - np.asarray(z14_d))

    def virtual_input_rate(self, z58, z14_d_dot, z14_d_ddot):
        """z_{5,8}^d' = d/dt v1 = z_{1,4}^d'' - K1 (z_{1,4}' - z_{1,4}^d'), z_{1,4}' = z_{5,8}."""
        return np.asarray(z14_d_ddot) - self.K1 * (np.asarray(z58) - np.asarray(z14_d_dot))

    def real_input(self, z, z58_d, z58_d_dot, model=None):
        """u = g_{5,8}^-1 [z_{5,8}^d' - f_{5,8} - K2 (z_{5,8} - z_{5,8}^d)], eq. (115) with the
        derivative restored (E32): ``inverse_dynamics(q, q', z_{5,8}^d' - K2 e_{5,8})``."""
        z = np.asarray(z)
        q, v = z[..., :4], z[..., 4:]
        a = np.asarray(z58_d_dot) - self.K2 * (v - np.asarray(z58_d))
        return (model or self.model).inverse_dynamics(q, v, a)

    def control(self, x_hat, x_ref, a_ref, model=None):
        z, z_d = z_from_x(x_hat), z_from_x(x_ref)
        z58_d = self.virtual_input(z[:4], z_d[:4], z_d[4:])
        z58_d_dot = self.virtual_input_rate(z[4:], z_d[4:], a_ref)
        u = self.real_input(z, z58_d, z58_d_dot, model)
        e14, e58 = z[:4] - z_d[:4], z[4:] - z58_d
        return u, 0.5 * float(e14 @ e14 + e58 @ e58)


def test_the_steps_are_the_packages_law(model):
    rng = np.random.default_rng(7)
    steps, package = StepwiseFlatness(model), FlatnessController(model, K1=K1, K2=K2)
    for _ in range(10):
        x, x_ref, a_ref = rng.uniform(-1, 1, 8), rng.uniform(-1, 1, 8), rng.uniform(-2, 2, 4)
        (u1, V1), (u2, V2) = steps.control(x, x_ref, a_ref), package.control(x, x_ref, a_ref)
        np.testing.assert_allclose(u1, u2, rtol=1e-12, atol=1e-12)
        assert V1 == pytest.approx(V2, rel=1e-12)


class PrintedEq114(StepwiseFlatness):
    """eq. (114) as printed: v1 = z_{1,4}^d - K1 e_{1,4} (the position setpoint, no dot);
    its time derivative z_{1,4}^d' - K1 e_{1,4}' feeds eq. (115) (corrected)."""

    def virtual_input(self, z14, z14_d, z14_d_dot):
        return np.asarray(z14_d) - self.K1 * (np.asarray(z14) - np.asarray(z14_d))

    def virtual_input_rate(self, z58, z14_d_dot, z14_d_ddot):
        return np.asarray(z14_d_dot) - self.K1 * (np.asarray(z58) - np.asarray(z14_d_dot))


class PrintedEq115(StepwiseFlatness):
    """eq. (115) as printed: u = g58^-1 [z_{5,8}^d - f58 - K2 e58] (v1 itself, no dot),
    with eq. (114) corrected."""

    def control(self, x_hat, x_ref, a_ref, model=None):
        z, z_d = z_from_x(x_hat), z_from_x(x_ref)
        v1 = self.virtual_input(z[:4], z_d[:4], z_d[4:])
        u = self.real_input(z, v1, v1, model)  # the bracket's first term is v1 where v1' belongs
        e14, e58 = z[:4] - z_d[:4], z[4:] - v1
        return u, 0.5 * float(e14 @ e14 + e58 @ e58)


class WithG14(StepwiseFlatness):
    """eq. (115) with the g_{1,4}^-1 = I that eq. (117) writes in its place: the bracket
    (an acceleration) is applied as the torque."""

    def real_input(self, z, z58_d, z58_d_dot, model=None):
        z = np.asarray(z)
        x = np.empty(8)
        x[Z_FROM_X] = z
        f58 = (model or self.model).f(x)[VELOCITY_INDICES]
        return np.asarray(z58_d_dot) - f58 - self.K2 * (z[4:] - np.asarray(z58_d))


def x0_at(q, v):
    x = np.empty(8)
    x[POSITION_INDICES], x[VELOCITY_INDICES] = q, v
    return x


# ============================================================================ E30
def test_E30_eq105_transposed_g_indices(model, drake):
    """Printed (105)/(106): row r of the matrix is (g_1r, g_2r, g_3r, g_4r), the first four
    rows of g read down a column. With eq. (12)'s g those are the rows of x1..x4, two of
    them zero: rank 2, so (106) has no inverse and tau1, tau3 would act on nothing.
    Corrected: rows 2, 4, 6, 8 of g (g_21..g_24, g_41.., g_61.., g_81..), = M^-1 (eq. 107/109).
    """
    for x, u in zip(*random_states(model.params, 10, seed=30)):
        printed = np.array([[g_paper(model, x, c, r) for c in range(1, 5)] for r in range(1, 5)])
        assert np.linalg.matrix_rank(printed) == 2
        assert np.all(printed[:, [0, 2]] == 0.0)  # g11 = g31 = 0 ... : columns of tau1, tau3 vanish
        corrected = np.array([[g_paper(model, x, r, c) for c in range(1, 5)] for r in (2, 4, 6, 8)])
        np.testing.assert_allclose(corrected, model.mass_matrix_inverse(split(x)[0]), rtol=1e-12)
        # (106) with the corrected matrix returns the torque that produced Drake's accelerations
        xdd = drake.xdot(x, u)[VELOCITY_INDICES]
        f_even = model.f(x)[VELOCITY_INDICES]
        np.testing.assert_allclose(np.linalg.solve(corrected, xdd - f_even), u, rtol=1e-9, atol=1e-9)
        # read as the 4x4 M^-1 with g_ij = (M^-1)_ij, the transposition is harmless (symmetric)
        minv = model.mass_matrix_inverse(split(x)[0])
        np.testing.assert_allclose(minv.T, minv, rtol=0, atol=1e-12 * np.abs(minv).max())


# ============================================================================ E31
def test_E31_eq114_missing_derivative_gives_a_steady_offset(model):
    """Printed (114): v1 = z_{1,4}^d - K1 e: at rest (z_{5,8} = v1 = 0) on a constant setpoint
    z_{1,4}^d - K1 e = 0, so e = z_{1,4}^d / K1 instead of 0. Measured on setpoint1 (q_d =
    0.5, 0.8, 0.10, 0.6), K1 = 5: final error = q_d / K1 = (0.1, 0.16, 0.02, 0.12) to < 1e-6;
    with the derivative restored the error is < 1e-9 after 6 s."""
    x0 = x0_at(setpoint(1).x0[POSITION_INDICES], np.zeros(4))
    _, x, x_ref, _, _ = true_state_loop(PrintedEq114(model, K1=K1, K2=K2), "setpoint1", x0, duration=6.0)
    e_printed = (x - x_ref)[-1, POSITION_INDICES]
    np.testing.assert_allclose(e_printed, SP1_Q / K1, atol=1e-6)
    _, x, x_ref, _, _ = true_state_loop(FlatnessController(model, K1=K1, K2=K2), "setpoint1", x0, duration=6.0)
    assert np.abs((x - x_ref)[-1]).max() < 1e-9


def _linear_error_prediction(traj, t, e0, de0, k1, k2):
    """e'' + K2 e' + (1 + K2) K1 e = q_d' - q_d'' per joint: the model-matched loop of the
    printed eq. (115) (inverse dynamics make it exactly linear)."""
    _, qd, qdd = traj.evaluate(t)
    out = np.empty((len(t), 4))
    for j in range(4):
        A = np.array([[0.0, 1.0], [-(1 + k2) * k1, -k2]])
        B = np.array([[0.0], [1.0]])
        _, y, _ = lsim((A, B, np.array([[1.0, 0.0]]), np.zeros((1, 1))), qd[:, j] - qdd[:, j], t,
                       X0=[e0[j], de0[j]])
        out[:, j] = y
    return out


def test_E32_eq115_missing_derivative_makes_the_loop_lag(model):
    """Printed (115): the bracket starts with z_{5,8}^d = v1 (a velocity) where its rate
    v1' (an acceleration) belongs. On the model-matched plant the joint errors then obey
    e'' + K2 e' + (1 + K2) K1 e = q_d' - q_d'': no offset on a constant setpoint, but a lag on
    a moving one. Measured on setpoint4 (sines, 6 s): the printed form's position error
    follows that linear prediction to 5e-5 of its size (bound 1e-3), RMSE over 3-6 s of
    theta1..theta4 = 8.6e-3, 1.4e-2, 1.1e-3, 5.5e-2 rad (m); corrected: <= 3.0e-6 (bound
    1e-5)."""
    traj = setpoint(4)
    x0 = traj.x0
    t, x, x_ref, _, _ = true_state_loop(PrintedEq115(model, K1=K1, K2=K2), "setpoint4", x0, duration=6.0)
    q, v = split(x)
    q_d, v_d = split(x_ref)
    e = q - q_d
    pred = _linear_error_prediction(traj, t, e[0], (v - v_d)[0], K1, K2)
    late = t >= 3.0
    rmse_printed = np.sqrt(np.mean(e[late] ** 2, axis=0))
    assert np.abs(e - pred).max() < 1e-3 * np.abs(e[late]).max()
    assert rmse_printed.min() > 5e-4
    t, x, x_ref, _, _ = true_state_loop(FlatnessController(model, K1=K1, K2=K2), "setpoint4", x0, duration=6.0)
    e_corr = (x - x_ref)[:, POSITION_INDICES]
    rmse_corr = np.sqrt(np.mean(e_corr[t >= 3.0] ** 2, axis=0))
    assert rmse_corr.max() < 1e-5
    assert np.all(rmse_printed > 100 * rmse_corr)


# ============================================================================ E33
def test_E33_eq117_g14_in_place_of_g58(model):
    """Printed (117) substitutes (115) with g_{1,4} g_{1,4}^-1 where (115) has g_{5,8}^-1.
    Both products are I, so the conclusion of (117) is unaffected; but (117) no longer
    describes (115): with g_{1,4}^-1 = I in (115) the torque is the bracket itself (an
    acceleration), and the loop does not converge. Measured on setpoint1 over 3 s: the quill
    sags by (p4 - 1) g / (K1 K2) = 0.147 m (its "gravity compensation" is g, not p4 g), and
    the wrist, which sees ~(M^-1)_44 ~ 800 times the intended gain (K1 + K2) Ts * 800 = 20 >> 2,
    chatters at its 10 N m limit (saturated on 3000 of 3000 updates, bound 50 %; its
    sampled velocity error stays ~4 rad/s). With g_{5,8}^-1 the error is < 1e-9 rad."""
    x = np.array([0.3, 0.1, 0.5, -0.2, 0.1, 0.0, 0.2, 0.3])
    g58 = model.g(x)[VELOCITY_INDICES]
    g14 = np.eye(4)
    np.testing.assert_allclose(g14 @ np.linalg.inv(g14), g58 @ np.linalg.inv(g58), atol=1e-9)
    x0 = setpoint(1).x0
    run = true_state_loop(WithG14(model, K1=K1, K2=K2), "setpoint1", x0, duration=3.0)
    e = run.x - run.x_ref
    p4, g = model.params.p[3], model.params.g
    assert e[-1, 4] == pytest.approx(-(p4 - 1.0) * g / (K1 * K2), rel=1e-2)
    assert run.counters["saturated_updates"] > 0.5 * run.counters["updates"]
    assert np.abs(e[-500:, 7]).min() > 1.0
    _, x, x_ref, _, _ = true_state_loop(FlatnessController(model, K1=K1, K2=K2), "setpoint1", x0, duration=6.0)
    assert np.abs((x - x_ref)[-1, POSITION_INDICES]).max() < 1e-9


# ============================================================================ E34
def test_E34_eq107_f8_of_x(model, drake):
    """Printed (107): the last drift entry is f_8(x) among f_2(z), f_4(z), f_6(z). The same
    function at the same point in other coordinates, so harmless: (107) with f_i(x(z)),
    g_ij(x(z)) equals Drake's x' reordered to z. Read literally with the vector z put where
    x belongs (f_8(z) as a function of x's slots), it is wrong (measured: 64 % off at a
    test state; bound 1 %)."""
    for x, u in zip(*random_states(model.params, 10, seed=34)):
        z = z_from_x(x)
        zdot_107 = np.concatenate([z[4:], model.f(x)[VELOCITY_INDICES] + model.g(x)[VELOCITY_INDICES] @ u])
        np.testing.assert_allclose(zdot_107, z_from_x(drake.xdot(x, u)), rtol=1e-9, atol=1e-9)
    x = np.array([0.3, 0.9, 0.5, -0.7, 0.1, 0.2, 0.2, 1.1])
    assert abs(model.f(z_from_x(x))[7] - model.f(x)[7]) > 1e-2 * abs(model.f(x)[7])


# ============================================================================ E35
def test_E35_eq113_h1_for_h2(model, drake):
    """Printed (113): u = ... => u = h_1(y_2, y_2'), the name of eq. (112)'s map v1 = h_1(y_1,
    y_1'); the map of (113) is a second one, h_2. h_1 (the derivative) returns the
    accelerations, not the torque (measured: off by >= 5.8x max|u|; bound 1 %);
    h_2(y2, y2') = g58^-1 (y2' - f58) returns the torque (< 1e-9)."""
    for x, u in zip(*random_states(model.params, 10, seed=35)):
        y2dot = drake.xdot(x, u)[VELOCITY_INDICES]  # y2 = z58 = x[VELOCITY_INDICES]
        h2 = np.linalg.solve(model.g(x)[VELOCITY_INDICES], y2dot - model.f(x)[VELOCITY_INDICES])
        np.testing.assert_allclose(h2, u, rtol=1e-9, atol=1e-9)
        h1 = y2dot  # eq. (112)'s map, v1 = h_1(y, y') = y'
        assert np.abs(h1 - u).max() > 1e-2 * np.abs(u).max()


# ============================================================================ E36
def test_E36_eq116_eq118_coupling_term(model):
    """(116) substitutes v1 for z_{5,8}, i.e. assumes e_{5,8} = 0. With e_{5,8} = z_{5,8} -
    v1 the true position error dynamics are e_{1,4}' = -K1 e_{1,4} + e_{5,8}, a cascade,
    and (118) holds only once the inner loop has converged. Start on the setpoint with a
    velocity error eps: printed (118) predicts e_{1,4} = 0 for all t; measured, e_{1,4}
    follows eps (exp(-K1 t) - exp(-K2 t)) / (K2 - K1) (peak 0.0315 s |eps| at t = 0.092 s)
    to 1e-4 of its peak (bound 1e-3)."""
    eps = np.array([0.5, -0.4, 0.05, 1.0])
    x0 = x0_at(SP1_Q, eps)  # e14(0) = 0, e58(0) = eps
    t, x, _, _, _ = true_state_loop(FlatnessController(model, K1=K1, K2=K2), "setpoint1", x0, duration=1.0)
    e14 = x[:, POSITION_INDICES] - SP1_Q
    cascade = np.outer((np.exp(-K1 * t) - np.exp(-K2 * t)) / (K2 - K1), eps)
    peak = np.abs(cascade).max(axis=0)
    assert np.all(peak > 0.03 * np.abs(eps))  # far from the printed e14 = 0
    assert np.all(np.abs(e14 - cascade).max(axis=0) < 1e-3 * peak)


def test_E37_eq122_lyapunov_condition(model):
    """(122): "V' < 0 for all e_{1,4} != 0, e_{5,8} != 0". With the coupling of E36,
    V' = -e14^T K1 e14 + e14^T e58 - e58^T K2 e58, negative definite iff 4 k1 k2 > 1 per
    joint (not for all k1, k2 > 0); and the claim must hold for (e_{1,4}, e_{5,8}) != 0,
    not only where both are non-zero (the printed quantifier leaves out e.g. e58 = 0).
    Measured with K1 = K2 = 0.4 (4 k1 k2 = 0.64) from e14 = e58 = 0.05 (quill 0.005): V grows
    by 5.8 % over the first 0.3 s (bound > 3 %); with the defaults (4 k1 k2 = 400) V never
    grows along the run from the same errors (every step decreases it; bound: no step
    increase above 1e-12 V(0)) and falls to 1.2e-9 V(0) in 2 s."""
    # the quadratic form per joint: [[-k1, 1/2], [1/2, -k2]]
    for k1, k2, definite in ((0.4, 0.4, False), (K1, K2, True), (0.5, 0.5, False), (1.0, 0.3, True)):
        eig = np.linalg.eigvalsh(np.array([[-k1, 0.5], [0.5, -k2]]))
        assert (eig.max() < 0) == definite == (4 * k1 * k2 > 1)
    d = np.full(4, 0.05)
    d[2] = 0.005  # the quill
    x0 = x0_at(SP1_Q + d, d - 0.4 * d)  # e58 = v + K1 e14 = d
    V = true_state_loop(FlatnessController(model, K1=0.4, K2=0.4), "setpoint1", x0, duration=0.3).V
    assert V[-1] > 1.03 * V[0]
    x0 = x0_at(SP1_Q + d, d - K1 * d)
    V = true_state_loop(FlatnessController(model, K1=K1, K2=K2), "setpoint1", x0, duration=2.0).V
    assert np.diff(V).max() < 1e-12 * V[0]
    assert V[-1] < 1e-6 * V[0]
    # the printed quantifier: on the axis e58 = 0, e14 != 0, V' = -e14^T K1 e14 < 0 too
    e14 = np.array([0.1, -0.2, 0.01, 0.3])
    assert -e14 @ (K1 * e14) < 0


if __name__ == "__main__":  # print the numbers quoted in docs/ERRATA.md
    m = ScaraModel()
    x0 = x0_at(setpoint(1).x0[POSITION_INDICES], np.zeros(4))
    _, x, xr, _, _ = true_state_loop(PrintedEq114(m, K1=K1, K2=K2), "setpoint1", x0, duration=6.0)
    print("E31 printed (114), setpoint1 final position error:", (x - xr)[-1, POSITION_INDICES], "q_d/K1:", SP1_Q / K1)
    for cls in (PrintedEq115, FlatnessController):
        t, x, xr, _, _ = true_state_loop(cls(m, K1=K1, K2=K2), "setpoint4", setpoint(4).x0, duration=6.0)
        e = (x - xr)[:, POSITION_INDICES]
        print(f"E32 {cls.__name__}: setpoint4 RMSE 3-6 s", np.sqrt(np.mean(e[t >= 3] ** 2, axis=0)))
    run = true_state_loop(WithG14(m, K1=K1, K2=K2), "setpoint1", setpoint(1).x0, duration=3.0)
    print("E33 g14 in (115): final error", run.x[-1] - run.x_ref[-1], run.counters)
    eps = np.array([0.5, -0.4, 0.05, 1.0])
    t, x, _, _, _ = true_state_loop(FlatnessController(m, K1=K1, K2=K2), "setpoint1", x0_at(SP1_Q, eps), duration=1.0)
    cascade = np.outer((np.exp(-K1 * t) - np.exp(-K2 * t)) / (K2 - K1), eps)
    e14 = x[:, POSITION_INDICES] - SP1_Q
    print("E36 cascade: peak/|eps|", np.abs(cascade).max(axis=0) / np.abs(eps),
          "max dev / peak", np.abs(e14 - cascade).max(axis=0) / np.abs(cascade).max(axis=0))
    d = np.full(4, 0.05)
    d[2] = 0.005
    V = true_state_loop(FlatnessController(m, K1=0.4, K2=0.4), "setpoint1", x0_at(SP1_Q + d, 0.6 * d), 0.3).V
    print("E37 K = 0.4: V(0.3)/V(0) =", V[-1] / V[0], " max V:", V.max() / V[0])
    V = true_state_loop(FlatnessController(m, K1=K1, K2=K2), "setpoint1", x0_at(SP1_Q + d, d - K1 * d), 2.0).V
    print("E37 defaults: max step increase of V / V(0) =", np.diff(V).max() / V[0], "V(2)/V(0) =", V[-1] / V[0])
