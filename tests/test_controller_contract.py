"""The contract every registered controller keeps, tested once over the registry (issue #12):
named ports, zero-order hold, the non-finite guard, clamping, named counters (the package's
controllers, on the one base HeldTorqueController), and that the one builder wires any of
them (Drake's own InverseDynamicsController included) with its estimator."""

import numpy as np
import pytest
from helpers import A_REF, X_HAT, X_REF, fixed_context, one_update

from scara_drake.base.errors import ScenarioError
from scara_drake.control import registry
from scara_drake.control.held_torque import BASE_COUNTERS, HeldTorqueController
from scara_drake.sim.closed_loop import build_closed_loop

NAMES = registry.names()
#: the package's controllers: the base's contract (hold, guard, clamp, counters) is theirs
HELD = [n for n in NAMES if issubclass(registry.get(n).resolve_factory(), HeldTorqueController)]


@pytest.fixture(params=HELD)
def controller(request, model):
    return registry.create(request.param, model, Ts=1e-3, options={"u0": [1.0, 2.0, 24.0, 0.0]})


def test_the_registry_lists_the_package_controllers():
    assert NAMES[0] == "hinf"  # the default, first in every listing
    assert {"hinf", "hinf-printed", "flatness", "computed-torque", "lqr", "pd"} <= set(HELD)
    assert "drake-idc" in NAMES and "drake-idc" not in HELD  # Drake's own, behind the same ports


def test_ports_hold_and_period(controller):
    assert isinstance(controller, HeldTorqueController)
    inputs = [controller.get_input_port(i) for i in range(controller.num_input_ports())]
    outputs = [controller.get_output_port(i) for i in range(controller.num_output_ports())]
    assert [(p.get_name(), p.size()) for p in inputs] == [("x_hat", 8), ("x_ref", 8), ("a_ref", 4),
                                                          ("theta_hat", 9), ("d_hat", 4)]
    assert [(p.get_name(), p.size()) for p in outputs] == [("u", 4), ("V", 1)]
    # zero-order hold: u and V are states, so there is no direct feedthrough
    assert not controller.HasAnyDirectFeedthrough()
    period = controller.GetUniquePeriodicDiscreteUpdateAttribute()
    assert period.period_sec() == 1e-3 and period.offset_sec() == 0.0
    context = fixed_context(controller)
    np.testing.assert_array_equal(controller.GetOutputPort("u").Eval(context), [1.0, 2.0, 24.0, 0.0])  # u0


def test_one_update_counts_and_names_its_counters(controller):
    u, V, counters = one_update(controller, fixed_context(controller))
    assert set(BASE_COUNTERS) <= set(counters)
    assert counters["updates"] == 1 and counters["nonfinite_outputs"] == 0
    assert np.all(np.isfinite(u)) and np.isfinite(V)
    assert not np.array_equal(u, [1.0, 2.0, 24.0, 0.0])  # the law acted


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nonfinite_estimate_keeps_the_last_finite_torque(controller, bad):
    x_bad = X_HAT.copy()
    x_bad[3] = bad
    u, V, counters = one_update(controller, fixed_context(controller, x_hat=x_bad))
    np.testing.assert_array_equal(u, [1.0, 2.0, 24.0, 0.0])
    assert np.isfinite(V) and counters["nonfinite_outputs"] == 1


def test_torque_is_clamped_to_the_effort_limits(controller, model):
    far = X_REF.copy()
    far[0] += 4.0  # wn^2 e = 400 rad/s^2 on the shoulder: ~900 N m > 150 N m
    far[4] += 0.2
    u, _, counters = one_update(controller, fixed_context(controller, x_hat=far))
    limit = np.array(model.params.effort_limit)
    assert np.all(np.abs(u) <= limit) and np.isclose(np.abs(u) / limit, 1.0).any()
    assert counters["saturated_updates"] == 1


@pytest.mark.parametrize("name", NAMES)
def test_the_builder_wires_it_with_its_estimator(name):
    loop = build_closed_loop(controller=name, log=False)
    assert type(loop.controller) is registry.get(name).resolve_factory()
    simulator = loop.create_simulator()
    simulator.AdvanceTo(0.0105)  # samples at 0, 1, ..., 10 ms
    counters = loop.counters(simulator.get_context())
    if registry.get(name).estimator.get("kind") == "true-state":
        assert loop.estimator is None and loop.scenario.estimator.kind == "true-state"
        return
    assert loop.estimator.get_name() == "hinf_kalman_filter"
    assert counters["controller_updates"] == 11 and counters["kf_updates"] == 11


@pytest.mark.parametrize("name", NAMES)
def test_unknown_option_is_named(name, model):
    with pytest.raises(ScenarioError, match=f"controller '{name}': unknown option.*no_such_gain"):
        registry.create(name, model, Ts=1e-3, options={"no_such_gain": 1.0})


def test_unknown_controller_lists_the_choices():
    with pytest.raises(ScenarioError, match="unknown controller 'nope'; choose one of hinf, "):
        registry.get("nope")


def test_a_controller_instance_is_accepted(model):
    from scara_drake.control.baselines import PdGravityController

    mine = PdGravityController(model, omega=8.0, name="my_pd")
    loop = build_closed_loop("setpoint1", controller=mine, log=False)
    assert loop.controller is mine
    with pytest.raises(ScenarioError, match="has no input port 'x_hat'"):
        from pydrake.systems.primitives import ConstantVectorSource

        build_closed_loop(controller=ConstantVectorSource(np.zeros(4)), log=False)


def test_the_estimate_serves_every_controller(controller, model, params):
    """theta_hat (the filter's parameter estimate) and d_hat (its disturbance forces) reach every
    controller's law: the torque changes with them, and d_hat is taken off one for one. The
    robot feels u + d, so the reference update holds u0 + d_hat (the H-infinity law linearizes
    at the force the robot felt)."""
    d_hat = np.array([0.5, -0.2, 3.0, 0.01])
    reference = fixed_context(controller)
    controller.set_held_torque(reference, controller.GetOutputPort("u").Eval(reference) + d_hat)
    u_nominal, _, _ = one_update(controller, reference)
    context = fixed_context(controller)
    controller.GetInputPort("d_hat").FixValue(context, d_hat)
    u_d, _, _ = one_update(controller, context)
    np.testing.assert_allclose(u_d, u_nominal - d_hat, rtol=1e-9, atol=1e-9)
    from scara_drake.robot.model import ScaraModel

    # on the reference (e = 0): off it, a gain scheduled on M(theta) moves with theta too, and
    # at 30 rad/s the 0.1-0.2 rad errors of X_HAT would cancel the gravity (measured 0.68 N)
    paper = getattr(controller, "law_name", "") == "paper"  # u = -K e: theta moves only the gain
    x_hat = X_HAT if paper else X_REF
    u_nominal, _, _ = one_update(controller, fixed_context(controller, x_hat=x_hat))
    context = fixed_context(controller, x_hat=x_hat)
    controller.GetInputPort("theta_hat").FixValue(context, ScaraModel(params.with_payload(2.0)).theta_params)
    u_theta, _, _ = one_update(controller, context)
    if paper:
        assert np.abs(u_theta - u_nominal).max() > 1e-3
    else:
        assert abs(u_theta[2] - u_nominal[2]) > 10.0  # 2 kg more on the quill: ~20 N more (gravity)


def test_a_ref_is_an_input_of_every_law(controller):
    """The reference acceleration enters every law with feedforward (the feedback-only LQR and
    PD ignore it): changing it changes u, or the controller is one of those two."""
    u1, _, _ = one_update(controller, fixed_context(controller))
    u2, _, _ = one_update(controller, fixed_context(controller, a_ref=A_REF + 1.0))
    feedback_only = type(controller).__name__ in ("LqrController", "PdGravityController") or \
        getattr(controller, "law_name", "") == "paper"
    assert feedback_only == np.array_equal(u1, u2)
