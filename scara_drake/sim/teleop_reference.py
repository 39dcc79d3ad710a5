"""A reference that follows a live target (a Meshcat slider, a joystick...) through a
critically damped second-order filter; the teleoperation session's reference source."""

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from scara_drake.base.errors import ConfigError


def critically_damped_transition(omega: float, h: float) -> np.ndarray:
    """Exact one-step map of e'' = -omega^2 e - 2 omega e' over h: [e, e'](t+h) = A [e, e'](t).

    A = exp(-omega h) [[1 + omega h, h], [-omega^2 h, 1 - omega h]] (double eigenvalue -omega).
    """
    w, decay = float(omega), np.exp(-omega * h)
    return decay * np.array([[1.0 + w * h, h], [-w * w * h, 1.0 - w * h]])


class TeleopReference(LeafSystem):
    """A reference that follows a live target through a critically damped filter.

    Output ports (as :class:`~scara_drake.sim.reference_source.ReferenceSource`):
    ``x_ref`` (8, [q; v]: filtered positions and their velocities), ``a_ref`` (4,
    their accelerations) and ``q_target`` (4, the sampled target). No input ports: the
    target comes from ``target()``, a callable returning 4 joint positions (e.g. a
    :class:`SliderTarget`), called once per period Ts inside the update: the one impure
    part (it reads the outside world), so keep it cheap. State: the filter ``[q, q']``
    and the target held over the current period; one periodic update at Ts, offset 0 (the
    controllers' own schedule), so a new target acts one period after it is read.

    Args:
        target: callable, no arguments, returning the joint target (paper order).
        q0: initial positions (the filter starts at rest there, with target q0).
        Ts: sampling period [s].
        omega: filter bandwidth [rad/s]; a step of size d peaks at speed 0.37 d omega and
            at acceleration d omega^2 (at its start).
        q_lower, q_upper: the target is clipped to these (default: no clipping).
    """

    def __init__(self, target, q0, Ts: float = 1e-3, omega: float = 4.0, q_lower=None, q_upper=None):
        super().__init__()
        if not (np.isfinite(Ts) and Ts > 0):
            raise ConfigError(f"Ts = {Ts!r}: the sampling period must be > 0")
        if not (np.isfinite(omega) and omega > 0):
            raise ConfigError(f"omega = {omega!r}: the filter bandwidth must be finite and > 0")
        q0 = np.asarray(q0, dtype=float).reshape(4)
        self.set_name("teleop_reference")
        self.target = target
        self.Ts = float(Ts)
        self.omega = float(omega)
        self.q_lower = np.full(4, -np.inf) if q_lower is None else np.asarray(q_lower, float)
        self.q_upper = np.full(4, np.inf) if q_upper is None else np.asarray(q_upper, float)
        self._A = critically_damped_transition(self.omega, self.Ts)
        self._filter = self.DeclareDiscreteState(np.concatenate([q0, np.zeros(4)]))  # [q, q']
        self._target = self.DeclareDiscreteState(q0)
        self.DeclarePeriodicDiscreteUpdateEvent(self.Ts, 0.0, self._update)
        self.DeclareVectorOutputPort("x_ref", BasicVector(8), self._calc_x_ref,
                                     prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort("a_ref", BasicVector(4), self._calc_a_ref,
                                     prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort("q_target", BasicVector(4), self._calc_q_target,
                                     prerequisites_of_calc={self.xd_ticket()})

    def clip(self, q):
        return np.clip(np.asarray(q, dtype=float).reshape(4), self.q_lower, self.q_upper)

    def _update(self, context, discrete_state):
        s = context.get_discrete_state(self._filter).get_value()
        r = context.get_discrete_state(self._target).get_value()
        e, v = s[:4] - r, s[4:]
        A = self._A
        discrete_state.get_mutable_vector(self._filter).SetFromVector(
            np.concatenate([r + A[0, 0] * e + A[0, 1] * v, A[1, 0] * e + A[1, 1] * v]))
        discrete_state.get_mutable_vector(self._target).SetFromVector(self.clip(self.target()))

    def _calc_x_ref(self, context, output):
        output.SetFromVector(context.get_discrete_state(self._filter).get_value())  # [q; q'] already

    def _calc_a_ref(self, context, output):
        s = context.get_discrete_state(self._filter).get_value()
        r = context.get_discrete_state(self._target).get_value()
        output.SetFromVector(self.omega**2 * (r - s[:4]) - 2.0 * self.omega * s[4:])

    def _calc_q_target(self, context, output):
        output.SetFromVector(context.get_discrete_state(self._target).get_value())

    def reset(self, context, q, qd=None, target=None) -> None:
        """Set the filter to ``(q, qd)`` and the held target (default q) in ``context``, the
        root context (of a diagram containing this system, or of this system alone)."""
        context = self.GetMyMutableContextFromRoot(context)
        q = np.asarray(q, dtype=float).reshape(4)
        qd = np.zeros(4) if qd is None else np.asarray(qd, dtype=float).reshape(4)
        context.get_mutable_discrete_state(self._filter).SetFromVector(np.concatenate([q, qd]))
        context.get_mutable_discrete_state(self._target).SetFromVector(self.clip(q if target is None else target))
