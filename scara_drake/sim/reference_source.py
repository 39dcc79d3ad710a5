"""The reference as a Drake source: ``x_ref`` (8, [q; v]) and ``a_ref`` (4).

:class:`ReferenceSource` is a Diagram whose outputs come from Drake C++ primitives: a
``TrajectorySource`` when the reference is a Drake ``PiecewisePolynomial`` (a CSV, a
task-space plan, a user's polynomial), else :class:`ReferenceTable`, one Python system that
reads the analytic reference from a table of its samples. Either emits [q, qd, qdd] (12);
two MatrixGains make x_ref and a_ref of it, so each sampling period costs at most one Python
callback (the table lookup), and none for a polynomial.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import MatrixGain, TrajectorySource

from scara_drake.base.release import weak_callbacks

_BLOCK = 4096  # samples per table block: 4 s at 1 kHz, 0.4 MB


@weak_callbacks  # no cycle through C++ that the collector cannot free (release.py)
class ReferenceTable(LeafSystem):
    """Output ``reference`` (12: q, qd, qdd) of ``trajectory`` at time t.

    At the sampling instants t_k = k Ts the values come from a table of ``_BLOCK`` samples
    evaluated at once (vectorized ``trajectory.evaluate``), one block kept at a time, so
    memory stays bounded whatever the duration; any other instant is evaluated directly.
    """

    def __init__(self, trajectory, Ts: float = 1e-3):
        super().__init__()
        self.set_name("reference_table")
        self.trajectory = trajectory
        self.Ts = float(Ts)
        self._block = (None, None)
        self.DeclareVectorOutputPort("reference", BasicVector(12), self._calc,
                                     prerequisites_of_calc={self.time_ticket()})

    def values(self, t: float) -> np.ndarray:
        """[q, qd, qdd] at time t."""
        k = round(t / self.Ts)
        if abs(t - k * self.Ts) > 1e-9 * max(1.0, abs(t)) or k < 0:
            return np.concatenate(self.trajectory.evaluate(float(t)))
        block, offset = divmod(k, _BLOCK)
        if self._block[0] != block:
            times = (block * _BLOCK + np.arange(_BLOCK)) * self.Ts
            q, qd, qdd = self.trajectory.evaluate(times)
            self._block = (block, np.hstack([q, qd, qdd]))
        return self._block[1][offset]

    def _calc(self, context, output):
        output.SetFromVector(self.values(context.get_time()))


def _split_gains():
    """(12 -> x_ref = [q; qd], 12 -> a_ref) selection matrices."""
    to_x = np.zeros((8, 12))
    to_x[:, :8] = np.eye(8)
    to_a = np.zeros((4, 12))
    to_a[:, 8:12] = np.eye(4)
    return to_x, to_a


class ReferenceSource(Diagram):
    """Outputs ``x_ref`` (8, Drake's [q; v]: setpoints and their derivatives, section 6.1),
    ``a_ref`` (4, joint accelerations) and ``reference`` (12: q, qd, qdd) of a
    :class:`~scara_drake.robot.reference.Trajectory`, held at rest outside its time span."""

    def __init__(self, trajectory, Ts: float = 1e-3):
        super().__init__()
        self.trajectory = trajectory
        builder = DiagramBuilder()
        polynomial = trajectory.piecewise_polynomial()
        if polynomial is not None:  # C++ all the way: derivatives zero beyond the span
            source = builder.AddNamedSystem("trajectory_source", TrajectorySource(
                polynomial, output_derivative_order=2, zero_derivatives_beyond_limits=True))
        else:
            source = builder.AddSystem(ReferenceTable(trajectory, Ts))
        to_x, to_a = _split_gains()
        x_ref = builder.AddNamedSystem("x_ref", MatrixGain(to_x))
        a_ref = builder.AddNamedSystem("a_ref", MatrixGain(to_a))
        builder.Connect(source.get_output_port(), x_ref.get_input_port())
        builder.Connect(source.get_output_port(), a_ref.get_input_port())
        builder.ExportOutput(x_ref.get_output_port(), "x_ref")
        builder.ExportOutput(a_ref.get_output_port(), "a_ref")
        builder.ExportOutput(source.get_output_port(), "reference")
        builder.BuildInto(self)
        self.set_name("reference")
