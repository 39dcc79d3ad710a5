"""Build the closed loop by hand: swap the controller, add your own LeafSystem and loggers.

``scara_drake.sim.closed_loop.build_closed_loop()`` wires the standard loop (station -> H-inf
Kalman filter -> controller -> station, reference -> controller). This script does the same
wiring with Drake's DiagramBuilder around the station, as with manipulation's hardware
station, so that any part can be changed:

* ``add_scara_station(builder, scenario)`` adds the robot (plant from the URDF, joint stops,
  position sensor) and exports its ports ``u`` -> ``y``, ``x``, ``plant_state``;
* the controller is any registry name (``--controller``, ``scara_drake.control.registry``): every
  controller has the ports x_hat, x_ref (Drake's [q; v]), a_ref -> u (and V, its Lyapunov
  function, where it has one);
* ``ToolPoseSensor``, a LeafSystem defined here, turns a state into the tool pose
  (x, y, z, yaw) with :mod:`scara_drake.robot.kinematics`; one instance watches the robot, one
  the reference;
* ``LogVectorOutput`` loggers record both tool poses and the torques.

It prints the tool point's tracking error. ``examples/test_my_leaf_system.py`` unit-tests
``ToolPoseSensor`` against Drake's plant.

Run: ``python examples/custom_diagram.py [--controller computed-torque] [--reference setpoint4] [--duration 2]``
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput

from scara_drake.base.state import POSITION_INDICES
from scara_drake.control import registry
from scara_drake.robot.kinematics import ScaraKinematics
from scara_drake.robot.model import ScaraModel
from scara_drake.robot.reference import resolve
from scara_drake.sim.closed_loop import make_estimator
from scara_drake.sim.reference_source import ReferenceSource
from scara_drake.sim.scenario import Scenario
from scara_drake.sim.station import add_scara_station


class ToolPoseSensor(LeafSystem):
    """Input ``state`` (8, [q; v]: a plant state, the filter's estimate, the reference), output
    ``tool_pose`` (4: x, y, z [m], yaw [rad]) of the tool point. Stateless, direct feedthrough:
    the output is a function of the input only.
    """

    def __init__(self, kinematics: ScaraKinematics):
        super().__init__()
        self.kinematics = kinematics
        self._state = self.DeclareVectorInputPort("state", 8)
        self.DeclareVectorOutputPort("tool_pose", BasicVector(4), self._calc)

    def _calc(self, context, output):
        p, yaw = self.kinematics.forward(self._state.Eval(context)[:4])
        output.SetFromVector([p[0], p[1], p[2], float(yaw)])


def build(controller: str = "computed-torque", reference="setpoint4", noise_std: float = 1e-5):
    """The closed loop with ``controller``, two ToolPoseSensors and three loggers."""
    scenario = Scenario(reference=reference, controller=controller, noise_std=noise_std).validate()
    Ts = scenario.Ts
    trajectory = resolve(reference)
    builder = DiagramBuilder()
    station = add_scara_station(builder, scenario, q0=trajectory.x0[POSITION_INDICES])  # the robot starts there
    model = ScaraModel(station.nominal_params)
    kinematics = ScaraKinematics.from_plant(station.plant)

    estimator = builder.AddSystem(make_estimator(scenario, model, trajectory.x0))
    ctrl = builder.AddSystem(registry.create(controller, model, Ts))  # <- swap the controller here
    source = builder.AddSystem(ReferenceSource(trajectory))
    builder.Connect(station.GetOutputPort("y"), estimator.GetInputPort("y"))
    builder.Connect(ctrl.GetOutputPort("u"), estimator.GetInputPort("u"))
    builder.Connect(estimator.GetOutputPort("x_hat"), ctrl.GetInputPort("x_hat"))
    builder.Connect(source.GetOutputPort("x_ref"), ctrl.GetInputPort("x_ref"))
    builder.Connect(source.GetOutputPort("a_ref"), ctrl.GetInputPort("a_ref"))
    builder.Connect(ctrl.GetOutputPort("u"), station.GetInputPort("u"))

    # your own systems and loggers
    tool = builder.AddNamedSystem("tool_pose", ToolPoseSensor(kinematics))
    tool_ref = builder.AddNamedSystem("tool_pose_ref", ToolPoseSensor(kinematics))
    builder.Connect(station.GetOutputPort("plant_state"), tool.GetInputPort("state"))
    builder.Connect(source.GetOutputPort("x_ref"), tool_ref.GetInputPort("state"))
    loggers = {"tool": LogVectorOutput(tool.GetOutputPort("tool_pose"), builder, Ts),
               "tool_ref": LogVectorOutput(tool_ref.GetOutputPort("tool_pose"), builder, Ts),
               "u": LogVectorOutput(ctrl.GetOutputPort("u"), builder, Ts)}
    diagram = builder.Build()
    diagram.set_name(f"custom_{controller}")
    return diagram, loggers


def run(controller="computed-torque", reference="setpoint4", duration=2.0, noise_std=1e-5) -> dict:
    """Simulate and return the tool point's tracking errors [m] and the largest torques."""
    diagram, loggers = build(controller, reference, noise_std=noise_std)
    simulator = Simulator(diagram)  # the defaults are the scenario's robot, at the reference's start
    simulator.AdvanceTo(duration)
    context = simulator.get_context()
    tool = loggers["tool"].FindLog(context).data().T
    tool_ref = loggers["tool_ref"].FindLog(context).data().T
    err = np.linalg.norm(tool[:, :3] - tool_ref[:, :3], axis=1)
    half = len(err) // 2
    return {"max_error_m": float(err.max()), "rms_error_2nd_half_m": float(np.sqrt(np.mean(err[half:] ** 2))),
            "max_abs_u": np.abs(loggers["u"].FindLog(context).data()).max(axis=1), "samples": len(err)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--controller", default="computed-torque", choices=registry.names())
    parser.add_argument("--reference", default="setpoint4", help="setpoint1..setpoint8 or a CSV file")
    parser.add_argument("--duration", type=float, default=2.0, help="simulated seconds (default 2)")
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error(f"--duration {args.duration}: must be > 0")
    out = run(args.controller, args.reference, args.duration)
    print(f"{args.controller} on {args.reference}, {args.duration:g} s: tool point error max "
          f"{out['max_error_m'] * 1e3:.3f} mm, RMS over the 2nd half {out['rms_error_2nd_half_m'] * 1e3:.4f} mm "
          f"({out['samples']} samples); max |u| = {np.array2string(out['max_abs_u'], precision=2)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
