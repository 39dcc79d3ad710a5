"""Joint limits for a continuous-time plant.

Drake's continuous MultibodyPlant ignores joint position limits (a discrete plant enforces
them, but is first order and ~1e-2 rad off here: docs/DEVELOPERS.md). This system adds a stiff
one-sided spring-damper on every joint beyond its URDF limit, applied through the plant's
``applied_generalized_force`` port.
"""

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem


class JointLimitForces(LeafSystem):
    """tau_i = -k_i (q_i - q_limit) - c_i v_i while q_i is beyond its limit, else 0.

    k_i = m_i omega^2 and c_i = 2 m_i omega (critically damped) with m_i the diagonal of
    M(q) at mid-range and omega = 150 rad/s: stiff enough that the 300 N quill actuator pushes
    at most 300 / k3 ~ 5 mm past its stop, soft enough for the fixed-step RK3 at Ts/2
    (omega h = 0.04). Input ``plant_state`` (8, Drake order); output ``generalized_force`` (4).
    A periodic update counts the periods each joint spends beyond its limit.
    """

    def __init__(self, model, omega: float = 150.0, Ts: float = 1e-3):
        super().__init__()
        self.set_name("joint_limits")
        p = model.params
        self.lower = np.array(p.q_lower, dtype=float)
        self.upper = np.array(p.q_upper, dtype=float)
        m = np.diag(model.mass_matrix(p.q_mid))
        self.k = m * omega**2
        self.c = 2.0 * m * omega
        self._state = self.DeclareVectorInputPort("plant_state", 8)
        self.DeclareVectorOutputPort("generalized_force", BasicVector(4), self._calc,
                                     prerequisites_of_calc={self._state.ticket()})
        self._count = self.DeclareDiscreteState(4)
        self.DeclarePeriodicDiscreteUpdateEvent(Ts, 0.0, self._update)

    def force(self, q, v):
        below = q < self.lower
        above = q > self.upper
        penetration = np.where(below, q - self.lower, 0.0) + np.where(above, q - self.upper, 0.0)
        damping = np.where(below & (v < 0), v, 0.0) + np.where(above & (v > 0), v, 0.0)
        return -self.k * penetration - self.c * damping

    def _calc(self, context, output):
        x = self._state.Eval(context)
        output.SetFromVector(self.force(x[:4], x[4:]))

    def _update(self, context, discrete_state):
        q = self._state.Eval(context)[:4]
        count = context.get_discrete_state(self._count).get_value() + ((q < self.lower) | (q > self.upper))
        discrete_state.get_mutable_vector(self._count).SetFromVector(count)

    def counters(self, context) -> dict:
        values = context.get_discrete_state(self._count).get_value()
        return {f"joint{j + 1}_at_limit_updates": int(v) for j, v in enumerate(values)}
