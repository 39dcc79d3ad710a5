"""Drake's own ``InverseDynamicsController`` with the package's controller ports: the anchor
row of the robustness suite (issue #22), and what a pydrake user would try first.

    u = M(q) (kp e + ki integral(e) + kd e' [+ q_d'']) + C(q, q') + G(q) + d~(q'),
    e = q_d - q

on Drake's MultibodyPlant of the nominal URDF (the model the other controllers have). Drake's
controller is continuous in time; here it is sampled as a digital controller is: its state
input through a ``ZeroOrderHold`` at Ts, its torque through another, so it acts on samples and
holds its torque over each period like the package's controllers.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.controllers import InverseDynamicsController
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import PassThrough, ZeroOrderHold

from scara_drake.base.errors import ConfigError
from scara_drake.base.state import drake_from_paper, join, split
from scara_drake.control.held_torque import central_jacobian
from scara_drake.robot.plant import make_plant


class DrakeInverseDynamics(Diagram):
    """Drake's ``InverseDynamicsController`` behind the ports x_hat (8, [q; v]), x_ref (8,
    [q; v]) and a_ref (4, used with ``reference_acceleration``) -> u (4), sampled at Ts.

    Args:
        model: the :class:`~scara_drake.robot.model.ScaraModel` (its parameters give the plant).
        kp, kd, ki: the gains (a scalar or one per joint) [1/s^2, 1/s, 1/s^3].
        reference_acceleration: add q_d'' (Drake's ``has_reference_acceleration``); the
            issue's anchor row has it off.
        urdf: the URDF of the controller's plant (default: the model's, the packaged one).
    """

    #: options whose default is None but whose value is a word (the registry checks the others)
    TEXT_OPTIONS = ("urdf",)

    def __init__(self, model, *, Ts: float = 1e-3, kp=100.0, kd=20.0, ki=0.0, reference_acceleration: bool = False,
                 urdf=None, name: str = "drake_inverse_dynamics"):
        super().__init__()
        gains = {}
        for key, value in (("kp", kp), ("kd", kd), ("ki", ki)):
            g = np.broadcast_to(np.asarray(value, dtype=float), (4,)).copy()
            if not np.all(np.isfinite(g)) or np.any(g < 0):
                raise ConfigError(f"{key} = {value!r}: the gains must be finite and >= 0")
            gains[key] = g
        if not (np.isfinite(Ts) and Ts > 0):
            raise ConfigError(f"Ts = {Ts!r}: the sampling period must be finite and > 0")
        self.Ts, self.gains, self.model = float(Ts), gains, model
        self.plant = make_plant(urdf, params=model.params)
        builder = DiagramBuilder()
        idc = builder.AddNamedSystem("inverse_dynamics_controller", InverseDynamicsController(
            self.plant, gains["kp"], gains["ki"], gains["kd"], bool(reference_acceleration)))
        state = builder.AddNamedSystem("sample_state", ZeroOrderHold(self.Ts, 8))
        torque = builder.AddNamedSystem("hold_torque", ZeroOrderHold(self.Ts, 4))
        builder.Connect(state.get_output_port(), idc.get_input_port_estimated_state())
        builder.Connect(idc.get_output_port_control(), torque.get_input_port())
        builder.ExportInput(state.get_input_port(), "x_hat")
        builder.ExportInput(idc.get_input_port_desired_state(), "x_ref")
        if reference_acceleration:
            builder.ExportInput(idc.get_input_port_desired_acceleration(), "a_ref")
        else:  # the port exists, as on every controller, and is not used
            builder.ExportInput(builder.AddNamedSystem("a_ref_unused", PassThrough(4)).get_input_port(), "a_ref")
        builder.ExportOutput(torque.get_output_port(), "u")
        builder.BuildInto(self)
        self.set_name(name)
        self._idc = idc

    def closed_loop_jacobian(self, x, h: float = 1e-6) -> np.ndarray:
        """d/dx of the continuous closed loop x' = f(x) + g(x) u(x, x_ref) about the rest point
        x_ref = (q, 0) of ``x`` (paper order, as ``tuning.joint_modes`` reads it), Drake's
        controller evaluated unsampled on the model, by central differences."""
        x = np.asarray(x, dtype=float)
        x_ref = join(split(x)[0], np.zeros(4))
        context = self._idc.CreateDefaultContext()
        self._idc.get_input_port_desired_state().FixValue(context, drake_from_paper(x_ref))

        def rhs(xi):
            self._idc.get_input_port_estimated_state().FixValue(context, drake_from_paper(xi))
            return self.model.xdot(xi, self._idc.get_output_port_control().Eval(context))

        return central_jacobian(rhs, x_ref, h)
