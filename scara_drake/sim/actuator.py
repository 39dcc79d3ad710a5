"""An actuator stage between the controller and the plant, for injected torque limits."""

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from scara_drake.sim.faults import torque_limits


class ActuatorLimiter(LeafSystem):
    """u = clip(u_cmd, -limit(t), limit(t)) per joint; the limits are the URDF effort limits
    lowered by ``torque-limit`` faults (:mod:`scara_drake.sim.faults`). The controller does not
    know: it keeps commanding, the filter keeps being told the commanded torque.

    Input ``u_cmd`` (4); output ``u`` (4, direct feedthrough, no state). A periodic update at
    ``Ts`` counts, per joint, the periods in which the command was clipped (``counters``).
    """

    def __init__(self, nominal_limits, faults=(), Ts: float = 1e-3):
        super().__init__()
        self.set_name("actuators")
        self.nominal = np.asarray(nominal_limits, dtype=float)
        self.faults = [f for f in faults if f.kind == "torque-limit"]
        self._u_cmd = self.DeclareVectorInputPort("u_cmd", 4)
        self.DeclareVectorOutputPort("u", BasicVector(4), self._calc,
                                     prerequisites_of_calc={self.time_ticket(), self._u_cmd.ticket()})
        self._count = self.DeclareDiscreteState(4)
        self.DeclarePeriodicDiscreteUpdateEvent(Ts, 0.0, self._update)

    def _limits(self, t):
        return torque_limits(t, self.faults, self.nominal)

    def _calc(self, context, output):
        limit = self._limits(context.get_time())
        output.SetFromVector(np.clip(self._u_cmd.Eval(context), -limit, limit))

    def _update(self, context, discrete_state):
        u = self._u_cmd.Eval(context)
        count = context.get_discrete_state(self._count).get_value() + (np.abs(u) > self._limits(context.get_time()))
        discrete_state.get_mutable_vector(self._count).SetFromVector(count)

    def counters(self, context) -> dict:
        values = context.get_discrete_state(self._count).get_value()
        return {f"actuator{j + 1}_limited_updates": int(v) for j, v in enumerate(values)}
