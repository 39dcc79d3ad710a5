"""FlatnessController (paper section 6, eq. 107-120; issue #4, items 1 and 5).

``true_state_loop`` (also used by tests/test_errata_flatness.py) closes the loop on
Drake's MultibodyPlant with the controller fed the true state: the model-matched plant
without the filter, where eq. (116)-(119) can be checked to the sampling error.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
from helpers import A_REF, SETPOINTS, X_HAT, X_REF, fixed_context, one_update
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator, SimulatorConfig
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from scara_drake.base.errors import ScenarioError
from scara_drake.base.state import VELOCITY_INDICES, drake_from_paper, paper_from_drake, split
from scara_drake.control.baselines import ComputedTorqueController
from scara_drake.control.flatness_controller import FlatnessController, z_from_x
from scara_drake.robot.plant import add_scara_plant
from scara_drake.robot.reference import resolve
from scara_drake.sim.closed_loop import build_closed_loop
from scara_drake.sim.simulate import simulate

# ---------------------------------------------------------------- helpers


class Run(NamedTuple):
    t: np.ndarray
    x: np.ndarray
    x_ref: np.ndarray
    V: np.ndarray
    counters: dict


def true_state_loop(controller, reference, x0, duration: float, Ts: float = 1e-3) -> Run:
    """Drake plant (nominal URDF = the controller's model) -> true state -> controller.

    Returns (t, x, x_ref, V, counters), sampled at t_k = k Ts (paper order); V[k] is the
    value computed at t_k. Integration as in build_closed_loop: fixed-step RK3 at Ts/2.
    """
    trajectory = resolve(reference)
    builder = DiagramBuilder()
    plant, _ = add_scara_plant(builder)
    ctrl = builder.AddSystem(controller)
    from scara_drake.sim.reference_source import ReferenceSource

    source = builder.AddSystem(ReferenceSource(trajectory))
    builder.Connect(plant.get_state_output_port(), ctrl.GetInputPort("x_hat"))  # [q; v] both
    builder.Connect(source.GetOutputPort("x_ref"), ctrl.GetInputPort("x_ref"))
    builder.Connect(source.GetOutputPort("a_ref"), ctrl.GetInputPort("a_ref"))
    builder.Connect(ctrl.GetOutputPort("u"), plant.get_actuation_input_port())
    logs = {name: LogVectorOutput(port, builder, Ts) for name, port in
            (("x", plant.get_state_output_port()), ("x_ref", source.GetOutputPort("x_ref")),
             ("V", ctrl.GetOutputPort("V")))}
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(context), drake_from_paper(x0))
    simulator = Simulator(diagram, context)
    ApplySimulatorConfig(SimulatorConfig(integration_scheme="runge_kutta3", max_step_size=Ts / 2,
                                         use_error_control=False, publish_every_time_step=False), simulator)
    simulator.AdvanceTo(duration)
    n = int(round(duration / Ts))
    data = {k: log.FindLog(simulator.get_context()).data().T for k, log in logs.items()}
    t = np.arange(n) * Ts
    counters = ctrl.counters(ctrl.GetMyContextFromRoot(simulator.get_context()))
    return Run(t, paper_from_drake(data["x"][:n]), paper_from_drake(data["x_ref"][:n]), data["V"][1:n + 1, 0],
               counters)


# ---------------------------------------------------------------- the LeafSystem


def test_reordered_state_eq107():
    z = z_from_x(np.arange(1.0, 9.0))  # x1..x8
    assert list(z) == [1, 3, 5, 7, 2, 4, 6, 8]


def test_one_update_by_hand(model):
    """u of eq. (114)-(115) written out with g_{5,8}, f_{5,8} taken from the rows 2, 4, 6, 8
    of the model's g(x), f(x) (eq. 12-13), independently of the class's inverse dynamics."""
    K1, K2 = np.array([3.0, 4.0, 5.0, 6.0]), np.array([20.0, 15.0, 25.0, 30.0])
    c = FlatnessController(model, K1=K1, K2=K2)
    u, V, stats = one_update(c, fixed_context(c))

    z14, z58 = X_HAT[[0, 2, 4, 6]], X_HAT[[1, 3, 5, 7]]
    z14_d, z14_d_dot = X_REF[[0, 2, 4, 6]], X_REF[[1, 3, 5, 7]]
    v1 = z14_d_dot - K1 * (z14 - z14_d)                     # eq. (114), g14 = I, f14 = 0
    v1_dot = A_REF - K1 * (z58 - z14_d_dot)                 # d/dt (114), z14' = z58
    g58 = model.g(X_HAT)[VELOCITY_INDICES, :]               # eq. (109)
    f58 = model.f(X_HAT)[VELOCITY_INDICES]
    expected = np.linalg.solve(g58, v1_dot - f58 - K2 * (z58 - v1))  # eq. (115)
    np.testing.assert_allclose(u, expected, rtol=1e-10, atol=1e-10)
    e14, e58 = z14 - z14_d, z58 - v1
    assert V == pytest.approx(0.5 * (e14 @ e14 + e58 @ e58), rel=1e-12)  # eq. (120)
    assert stats == {"updates": 1, "nonfinite_outputs": 0, "saturated_updates": 0}


def test_equals_computed_torque_with_kp_k1k2_kd_k1_plus_k2(model):
    """Substituting v1' into (115): a = q_d'' - (K1 + K2) e' - K1 K2 e, computed torque."""
    K1, K2 = np.array([3.0, 4.0, 5.0, 6.0]), np.array([20.0, 15.0, 25.0, 30.0])
    flat = FlatnessController(model, K1=K1, K2=K2)
    ct = ComputedTorqueController(model, Kp=K1 * K2, Kd=K1 + K2)
    rng = np.random.default_rng(4)
    for _ in range(5):
        x_hat, x_ref, a_ref = rng.normal(size=8), rng.normal(size=8), rng.normal(size=4)
        np.testing.assert_allclose(flat.control(x_hat, x_ref, a_ref)[0], ct.control(x_hat, x_ref, a_ref)[0],
                                   rtol=1e-10, atol=1e-9)








def test_feasibility_check(model):
    c = FlatnessController(model, K1=5.0, K2=20.0)  # distinct poles (the default K1 = K2 repeats them)
    # at rest the linearized closed loop has the poles -K1 and -K2 (per joint)
    poles = np.sort(np.abs(np.linalg.eigvals(c.closed_loop_jacobian(X_REF))))
    np.testing.assert_allclose(poles, np.sort(np.tile([5.0, 20.0], 4)), rtol=1e-5)
    assert c.check_feasible(X_REF) == pytest.approx(20.0, rel=1e-5)
    with pytest.raises(ValueError, match="fastest closed-loop pole"):
        FlatnessController(model, K2=800.0).check_feasible(X_REF)


def test_bad_configuration(model):
    with pytest.raises(ValueError, match="K1"):
        FlatnessController(model, K1=-1.0)
    with pytest.raises(ValueError, match="K2"):
        FlatnessController(model, K2=[1.0, 2.0, np.nan, 3.0])
    with pytest.raises(ValueError, match="Ts"):
        FlatnessController(model, Ts=0.0)


# ---------------------------------------------------------------- error dynamics (eq. 116-119)
SP1_Q = np.array([0.5, 0.8, 0.10, 0.6])  # setpoint1: constant q_d, q_d' = q_d'' = 0


def test_position_error_decays_at_rate_k1(model):
    """e_{1,4}' + K1 e_{1,4} = 0 (eq. 118), per joint, on the model-matched plant.

    Start with e_{5,8}(0) = 0 (q'(0) = -K1 e_{1,4}(0)), so the inner loop has nothing to
    correct and e_{1,4}(t) = e_{1,4}(0) exp(-K1 t) exactly in continuous time. Measured with
    the 1 ms zero-order hold: fitted rates within 0.3 % of K1 (bound 1 %), |e_{5,8}| < 4e-4 of
    its scale K1 |e(0)| (bound 3e-3), and the trajectory within 0.4 % of the exponential.
    """
    K1, K2 = np.array([3.0, 4.0, 5.0, 6.0]), np.array([20.0, 15.0, 25.0, 30.0])
    c = FlatnessController(model, K1=K1, K2=K2)
    e0 = np.array([0.2, -0.3, 0.04, 0.5])
    q0 = SP1_Q + e0
    x0 = np.empty(8)
    x0[[0, 2, 4, 6]], x0[[1, 3, 5, 7]] = q0, -K1 * e0
    t, x, x_ref, _, _ = true_state_loop(c, "setpoint1", x0, duration=1.5)
    q, v = split(x)
    e14 = q - SP1_Q
    e58 = v + K1 * e14
    window = (t >= 0.1) & (t <= 1.5)
    rates = np.array([-np.polyfit(t[window], np.log(np.abs(e14[window, j])), 1)[0] for j in range(4)])
    np.testing.assert_allclose(rates, K1, rtol=1e-2)
    assert np.abs(e58).max(axis=0).max() < 3e-3 * (K1 * np.abs(e0)).min()
    np.testing.assert_allclose(e14, e0 * np.exp(-np.outer(t, K1)), atol=4e-3 * np.abs(e0).max())


def test_velocity_error_decays_at_rate_k2(model):
    """e_{5,8}' + K2 e_{5,8} = 0 (eq. 119): start on the setpoint with a velocity error.

    Measured: fitted rates within 0.5 % of K2 over 0..0.25 s (bound 2 %)."""
    K1, K2 = np.array([3.0, 4.0, 5.0, 6.0]), np.array([20.0, 15.0, 25.0, 30.0])
    c = FlatnessController(model, K1=K1, K2=K2)
    eps = np.array([0.5, -0.4, 0.05, 1.0])
    x0 = np.empty(8)
    x0[[0, 2, 4, 6]], x0[[1, 3, 5, 7]] = SP1_Q, eps
    t, x, _, _, _ = true_state_loop(c, "setpoint1", x0, duration=0.3)
    q, v = split(x)
    e58 = v + K1 * (q - SP1_Q)
    window = (t >= 0.01) & (t <= 0.25)
    rates = np.array([-np.polyfit(t[window], np.log(np.abs(e58[window, j])), 1)[0] for j in range(4)])
    np.testing.assert_allclose(rates, K2, rtol=2e-2)


# ---------------------------------------------------------------- closed loop, all 8 tests
# 2nd-half RMSE, noise 1e-5, the H-inf KF in the loop, default gains K1 = 5, K2 = 20.
# measured max over the 8 tests: positions (x1, x3, x5, x7) 6.2e-6, velocities (x2, x4, x6,
# x8) 1.5e-4, both on setpoint6; the noise floor (setpoint1) is 1.2e-6 / 6.0e-5. Bounds ~3x.
POSITION_BOUND = 2e-5
VELOCITY_BOUND = 5e-4


@pytest.fixture(scope="module")
def flatness_runs():
    return {ref: simulate(ref, controller="flatness", noise_std=1e-5, duration_s=10.0, figures=False)
            for ref in SETPOINTS}


@pytest.mark.slow
@pytest.mark.parametrize("ref", SETPOINTS)
def test_closed_loop_converges_on_every_setpoint(flatness_runs, ref):
    m = flatness_runs[ref].metrics()
    r2 = np.array(list(m["rmse_second_half"].values()))
    assert m["finite"]
    assert r2[[0, 2, 4, 6]].max() < POSITION_BOUND, r2
    assert r2[[1, 3, 5, 7]].max() < VELOCITY_BOUND, r2
    assert m["counters"]["controller_nonfinite_outputs"] == 0
    assert m["counters"]["controller_updates"] == 10000


def test_build_closed_loop_swaps_the_controller_keeping_the_filter():
    loop = build_closed_loop("setpoint2", controller="flatness", log=False)
    assert isinstance(loop.controller, FlatnessController)
    assert loop.estimator.get_name() == "hinf_kalman_filter"
    with pytest.raises(ScenarioError, match="controller 'flatness': unknown option.*law"):
        build_closed_loop(controller="flatness", controller_options={"law": "paper"}, log=False)
