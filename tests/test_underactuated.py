"""The under-actuated case (issue #4 item 3, the paper's claim (i)): the wrist motor removed.

Runs examples/underactuated_wrist.py's variants for 4 s with the H-inf KF in the loop
(noise 1e-5). Bounds are from measured runs (stated per test); the 10 s numbers are in the
issue's report.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from scara_drake.base.state import split
from scara_drake.control.hinf_controller import NonlinearHinfController
from scara_drake.control.riccati import RiccatiError
from scara_drake.robot.crosscheck import DrakeReference, random_states
from scara_drake.robot.reference import setpoint

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import underactuated_wrist as uw  # noqa: E402

DURATION = 4.0
RUNS = [("setpoint1", "hinf-3-no-x7"), ("setpoint1", "ct-3-dropped"), ("setpoint1", "ct-3-collocated"),
        ("setpoint4", "hinf-3-no-x7"), ("setpoint4", "hinf-3-arm"), ("setpoint4", "ct-3-collocated")]


@pytest.fixture(scope="module")
def runs():
    return {(ref, name): uw.run_variant(name, ref, DURATION) for ref, name in RUNS}


def r2(result):
    return np.array(list(result.metrics()["rmse_second_half"].values()))


def test_wrist_angle_in_the_error_has_no_stabilizing_riccati_solution(model):
    """x7 is an uncontrollable mode at 0 (left null vector of [A, B_3] = xi / b4), so eq. (82)
    has no stabilizing solution with x7 tracked; without it there is one."""
    x0 = setpoint(1).x0
    A, B = model.jacobians(x0, model.gravity(split(x0)[0]))
    B3 = B[:, :3]
    assert np.linalg.matrix_rank(np.hstack([A, B3])) == 7 and np.linalg.matrix_rank(np.hstack([A, B])) == 8
    w = np.zeros(8)
    p5, b4 = model.params.p[4], model.params.b[3]
    w[[1, 3, 6, 7]] = -p5 / b4, -p5 / b4, 1.0, p5 / b4
    np.testing.assert_allclose(w @ np.hstack([A, B3]), 0.0, atol=1e-12)
    with pytest.raises(RiccatiError):
        NonlinearHinfController(model, actuated=uw.WRIST_MOTOR_REMOVED).check_feasible(x0)
    for tracked in (uw.ALL_BUT_X7, uw.ARM_ONLY):
        c = NonlinearHinfController(model, actuated=uw.WRIST_MOTOR_REMOVED, tracked=tracked)
        assert c.check_feasible(x0) * c.Ts < 0.05


def test_xi_is_a_constant_of_motion_without_the_wrist_motor(model):
    """d/dt [p5 (x8 - x2 - x4) + b4 x7] = 0 whenever u4 = 0: row 4 of eq. (1) has no Coriolis
    or gravity term. Checked on Drake's x' at 20 random states (< 1e-9 of the terms)."""
    drake = DrakeReference()
    p5, b4 = model.params.p[4], model.params.b[3]
    for x, u in zip(*random_states(model.params, 20, seed=4)):
        u = u.copy()
        u[3] = 0.0
        xd = drake.xdot(x, u)
        terms = np.array([p5 * xd[7], p5 * xd[1], p5 * xd[3], b4 * xd[6]])
        assert abs(p5 * (xd[7] - xd[1] - xd[3]) + b4 * xd[6]) < 1e-9 * np.abs(terms).max()


def test_no_wrist_torque_and_xi_conserved_in_every_run(runs, model):
    """measured: max |u4| = 0 and max |xi - xi(0)| < 3e-17 in every run (bound 1e-12)."""
    for key, result in runs.items():
        assert np.all(result.u[:, 3] == 0.0), key
        xi = uw.conserved_quantity(model, result.x)
        assert np.abs(xi - xi[0]).max() < 1e-12, key


def test_hinf_without_wrist_motor_tracks_the_arm_and_leaves_the_wrist_angle(runs):
    """setpoint1 (x0 at rest, 0.3 rad off in the wrist): 2nd-half RMSE of x1, x3, x5
    measured 2.8e-5, 1.9e-5, 1.6e-6 (bound 1e-4); the wrist angle, which starts and ends at
    rest, ends where it started (measured: moved 1.8e-7 rad; bound 1e-4, xi conserved), so its
    error stays -0.3 rad."""
    result = runs[("setpoint1", "hinf-3-no-x7")]
    rmse = r2(result)
    assert rmse[[0, 2, 4]].max() < 1e-4, rmse
    assert result.x[-1, 6] - result.x[0, 6] == pytest.approx(0.0, abs=1e-4)
    assert result.x[-1, 6] - result.x_ref[-1, 6] == pytest.approx(-0.3, abs=1e-4)


def test_leaving_the_wrist_velocity_out_tracks_the_arm_better(runs):
    """setpoint4 (moving wrist reference): tracking x8 through the arm's accelerations costs
    arm tracking. Measured 2nd-half RMSE x1, x3: 2.3e-2, 1.9e-2 with x8 tracked, 5.5e-4,
    1.4e-3 without (13x-42x better; bound 5x); the wrist velocity is not tracked in either
    (x8 RMSE 2.2 rad/s both)."""
    with_x8, without = r2(runs[("setpoint4", "hinf-3-no-x7")]), r2(runs[("setpoint4", "hinf-3-arm")])
    assert np.all(with_x8[[0, 2]] > 5 * without[[0, 2]]), (with_x8, without)
    assert without[7] > 1.0 and with_x8[7] > 1.0


def test_computed_torque_with_the_wrist_torque_dropped_has_an_arm_offset(runs, model):
    """Dropping u4 but keeping the law: u1, u2 still carry the wrist's coupling torque
    -p5 a4 for the commanded a4 = -Kp e4, which the passive wrist never takes. At rest the
    arm settles where M_aa e_a + M_a4 e4 = 0, e_a = -M_aa^-1 M_a4 e4 (measured to 0.03 % of
    the offset, bound 3 %; the offset is 4.8e-4 rad in theta1, -2.1e-3 rad in theta2 for
    e4 = -0.3 rad)."""
    result = runs[("setpoint1", "ct-3-dropped")]
    e = result.x[-1] - result.x_ref[-1]
    q, _ = split(result.x[-1])
    M = model.mass_matrix(q)
    arm = [0, 1, 2]
    predicted = -np.linalg.solve(M[np.ix_(arm, arm)], M[arm, 3] * e[6])
    np.testing.assert_allclose(e[[0, 2, 4]], predicted, atol=3e-2 * np.abs(predicted).max())
    assert np.abs(predicted).max() > 1e-3


def test_collocated_computed_torque_tracks_the_arm_exactly(runs):
    """With the passive wrist's acceleration in the inverse dynamics (collocated partial
    feedback linearization) computed torque works with three motors: arm 2nd-half RMSE
    measured <= 1.5e-6 on setpoint1 and setpoint4, as with four motors (bound 5e-6)."""
    for ref in ("setpoint1", "setpoint4"):
        rmse = r2(runs[(ref, "ct-3-collocated")])
        assert rmse[[0, 2, 4]].max() < 5e-6, (ref, rmse)


def test_example_main_runs(capsys):
    assert uw.main(["--reference", "setpoint1", "--duration", "0.05", "--variants", "ct-3-collocated"]) == 0
    out = capsys.readouterr().out
    assert "ct-3-collocated" in out and "x8" in out
