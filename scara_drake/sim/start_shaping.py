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
import scipy.linalg
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import Adder, Demultiplexer, LinearSystem

from scara_drake.base.errors import ConfigError


class StartShaping(Diagram):
    """Inputs ``x_ref`` (8, [q; v]) and ``a_ref`` (4); outputs the same plus the free response
    E of the offset (e0 positions, e0' velocities: the robot's start minus the reference's)
    at ``start_wn``: C++ systems only. The pair itself is a discrete ``LinearSystem`` of
    period ``Ts`` (state [E; E'], the exact discretization expm(A Ts); output [E; E'; E''],
    held over each period: the controllers sample it at the periods), a Demultiplexer and two
    Adders. (A TrajectorySource of the response sampled as a cubic Hermite spline did the
    same with ~30 MiB of polynomial segments per run at start_wn = 8.)"""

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
        C = np.vstack([np.hstack([eye, zero]), np.hstack([zero, eye]), A[4:]])  # [E; E'; E'']
        pair = LinearSystem(scipy.linalg.expm(A * Ts), np.zeros((8, 0)), C, np.zeros((12, 0)), Ts)
        pair.configure_default_state(np.concatenate([e0, de0]))
        builder = DiagramBuilder()
        source = builder.AddNamedSystem("start_offset", pair)
        split = builder.AddNamedSystem("split_offset", Demultiplexer([8, 4]))
        add_x = builder.AddNamedSystem("shaped_x_ref", Adder(2, 8))
        add_a = builder.AddNamedSystem("shaped_a_ref", Adder(2, 4))
        builder.Connect(source.get_output_port(), split.get_input_port())
        builder.Connect(split.get_output_port(0), add_x.get_input_port(1))
        builder.Connect(split.get_output_port(1), add_a.get_input_port(1))
        builder.ExportInput(add_x.get_input_port(0), "x_ref")
        builder.ExportInput(add_a.get_input_port(0), "a_ref")
        builder.ExportOutput(add_x.get_output_port(), "x_ref")
        builder.ExportOutput(add_a.get_output_port(), "a_ref")
        builder.BuildInto(self)
        self.set_name(name)
