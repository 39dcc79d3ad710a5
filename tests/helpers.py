"""Helpers shared by the tests (imported as ``helpers``: pytest puts tests/ on sys.path)."""

import numpy as np
import pytest

from scara_drake.base.state import drake_from_paper

X_HAT = np.array([0.31, 0.2, 0.52, -0.1, 0.11, 0.01, 0.21, 0.3])
X_REF = np.array([0.30, 0.05, 0.50, 0.02, 0.10, -0.01, 0.20, 0.1])
A_REF = np.array([0.1, -0.2, 0.05, 0.3])
SETPOINTS = [f"setpoint{i}" for i in range(1, 9)]


def fixed_context(controller, x_hat=X_HAT, x_ref=X_REF, a_ref=A_REF):
    """The controller's default context with its three inputs fixed (x_hat, x_ref given in
    the paper's order, as the tests write them; the ports take Drake's [q; v])."""
    context = controller.CreateDefaultContext()
    controller.GetInputPort("x_hat").FixValue(context, drake_from_paper(x_hat))
    controller.GetInputPort("x_ref").FixValue(context, drake_from_paper(x_ref))
    controller.GetInputPort("a_ref").FixValue(context, a_ref)
    return context


def after_update(controller, context):
    """A copy of ``context`` after one periodic update."""
    after = context.Clone()
    after.SetDiscreteState(controller.EvalUniquePeriodicDiscreteUpdate(context))
    return after


def one_update(controller, context):
    """(u, V, counters) after one periodic update from ``context``, read through the ports and
    the named counters."""
    after = after_update(controller, context)
    return (controller.GetOutputPort("u").Eval(after).copy(), controller.GetOutputPort("V").Eval(after)[0],
            controller.counters(after))


def scenario_error(text: str, error=None) -> str:
    """The message of the error (``error``, default ScaraError) that ``load_scenario(data=text)``
    raises; the test fails if the text loads."""
    from scara_drake.base.errors import ScaraError
    from scara_drake.sim.scenario import load_scenario

    with pytest.raises(error or ScaraError) as info:
        load_scenario(data=text)
    return str(info.value)
