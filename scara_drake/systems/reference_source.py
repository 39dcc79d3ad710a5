"""A Drake source system that plays a reference trajectory."""

from pydrake.systems.framework import BasicVector, LeafSystem

from scara_drake.state import join


class ReferenceSource(LeafSystem):
    """Outputs ``x_ref`` (8, the paper's state order: setpoints and their derivatives,
    section 6.1) and ``a_ref`` (4, joint accelerations) as functions of time."""

    def __init__(self, trajectory):
        super().__init__()
        self.set_name("reference")
        self.trajectory = trajectory
        self._last = (None, None)  # both ports and every logger ask for the same instant
        self.DeclareVectorOutputPort("x_ref", BasicVector(8), self._calc_x_ref,
                                     prerequisites_of_calc={self.time_ticket()})
        self.DeclareVectorOutputPort("a_ref", BasicVector(4), self._calc_a_ref,
                                     prerequisites_of_calc={self.time_ticket()})

    def _evaluate(self, t):
        if self._last[0] != t:
            self._last = (t, self.trajectory.evaluate(t))
        return self._last[1]

    def _calc_x_ref(self, context, output):
        q, qd, _ = self._evaluate(context.get_time())
        output.SetFromVector(join(q, qd))

    def _calc_a_ref(self, context, output):
        output.SetFromVector(self._evaluate(context.get_time())[2])
