"""A gentle start for a stiff loop: the reference the controller is given begins where the
robot is and joins the true reference along the free response of a critically damped pair.

A loop of bandwidth wn meets an initial offset e0 (the robot at rest at x0, the reference at
x_ref(0)) with torques that grow as wn^2 e0: at 20 rad/s four times those of the 10 rad/s
loop, into the actuators' limits. Shaping hands the controller x_ref + E instead, with

    E(t) = (e0 + (e0' + w e0) t) exp(-w t),   E'' + 2 w E' + w^2 E = 0,   E(0) = e0, E'(0) = e0'

per joint (w = ``start_wn``), and the feedforward a_ref + E''. The controller sees no initial
error, the robot converges as the w loop would, and everything after the start (the
reference's own motion, disturbances, model errors) meets the controller's full bandwidth.
The loggers keep the true reference: the shaped start is part of the error the metrics see.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import Demultiplexer, LinearSystem

from scara_drake.base.errors import ConfigError


class StartShaping(Diagram):
    """Input ``reference`` (12: q, qd, qdd, a ReferenceSource's); outputs ``x_ref`` (8, [q; v])
    and ``a_ref`` (4) plus the free response E of the offset (e0 positions, e0' velocities:
    the robot's start minus the reference's) at ``start_wn``: one discrete ``LinearSystem`` of
    period ``Ts`` (C++) with the pair's state [E; E'] (the exact discretization expm(A Ts), the
    same evolution) and its input fed through, [q + E, qd + E', qdd + E''] held over each
    period (the controllers sample it at the periods), split by a ``Demultiplexer``. One
    state, as each costs every sample (a TrajectorySource of the response as a cubic Hermite
    spline took ~30 MiB of polynomial segments per run; a pair of LinearSystems, one for x_ref
    and one for a_ref, two discrete updates a period: 3 % of the default loop's time)."""

    def __init__(self, e0, de0, start_wn: float, Ts: float = 1e-3, name: str = "start_shaping"):
        super().__init__()
        if not (np.isfinite(start_wn) and start_wn > 0):
            raise ConfigError(f"start_wn = {start_wn!r}: the shaping bandwidth must be finite and > 0 rad/s")
        e0, de0 = np.asarray(e0, float).reshape(4), np.asarray(de0, float).reshape(4)
        if not (np.all(np.isfinite(e0)) and np.all(np.isfinite(de0))):
            raise ConfigError(f"start offset {e0.tolist()}, {de0.tolist()}: must be finite")
        self.start_wn, self.e0, self.de0 = float(start_wn), e0, de0
        w, eye, zero = self.start_wn, np.eye(4), np.zeros((4, 4))
        A = np.block([[zero, eye], [-w * w * eye, -2.0 * w * eye]])  # E'' + 2 w E' + w^2 E = 0
        # expm(A Ts) of the critically damped pair in closed form (exp(-w Ts) [[1 + w Ts, Ts],
        # [-w^2 Ts, 1 - w Ts]] per joint; scipy's expm agrees to 4e-16, tests/test_robust_estimator.py)
        decay, wt = np.exp(-w * Ts), w * Ts
        Ad = decay * np.block([[(1.0 + wt) * eye, Ts * eye], [-w * wt * eye, (1.0 - wt) * eye]])
        x0 = np.concatenate([e0, de0])
        C = np.vstack([np.eye(8), A[4:]])  # [E; E'; E'']
        builder = DiagramBuilder()
        pair = builder.AddNamedSystem("shaped_reference", LinearSystem(Ad, np.zeros((8, 12)), C, np.eye(12), Ts))
        pair.configure_default_state(x0)
        split = builder.AddNamedSystem("shaped_split", Demultiplexer([8, 4]))
        builder.Connect(pair.get_output_port(), split.get_input_port())
        builder.ExportInput(pair.get_input_port(), "reference")
        builder.ExportOutput(split.get_output_port(0), "x_ref")
        builder.ExportOutput(split.get_output_port(1), "a_ref")
        builder.BuildInto(self)
        self.set_name(name)
