"""Drake's own InverseDynamicsController on the H-infinity Kalman filter's estimate: no adapter.

Every state port of the package is Drake's [q; v] (the filter's ``x_hat``, the reference's
``x_ref``, the station's ``x``), so a pydrake controller plugs in as it would into any Drake
diagram. The only system added is a ``ZeroOrderHold`` at the sampling period: Drake's
controller is continuous (its torque follows its input at once) and the filter reads the
torque it is given, so a hold makes it the digital controller it would be on a robot and
breaks the algebraic loop.

Run: ``python examples/drake_idc.py [--reference setpoint3] [--duration 4] [--ki 0]``
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import InverseDynamicsController
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput, ZeroOrderHold

from scara_drake.robot.model import ScaraModel
from scara_drake.robot.plant import make_plant
from scara_drake.robot.reference import resolve
from scara_drake.sim.closed_loop import make_estimator
from scara_drake.sim.reference_source import ReferenceSource
from scara_drake.sim.scenario import Scenario
from scara_drake.sim.station import add_scara_station


def build(reference: str = "setpoint3", kp: float = 100.0, kd: float = 20.0, ki: float = 0.0,
          noise_std: float = 1e-5):
    """station -> H-inf KF -> Drake's InverseDynamicsController -> hold -> station."""
    scenario = Scenario(reference=reference, noise_std=noise_std).validate()
    trajectory = resolve(reference)
    builder = DiagramBuilder()
    station = add_scara_station(builder, scenario, q0=trajectory.x0[0::2])
    model = ScaraModel(station.nominal_params)
    estimator = builder.AddSystem(make_estimator(scenario, model, trajectory.x0))
    source = builder.AddSystem(ReferenceSource(trajectory))
    robot = make_plant()  # the controller's model: the nominal URDF
    idc = builder.AddSystem(InverseDynamicsController(robot, np.full(4, kp), np.full(4, ki), np.full(4, kd), True))
    hold = builder.AddSystem(ZeroOrderHold(scenario.Ts, 4))

    builder.Connect(station.GetOutputPort("y"), estimator.GetInputPort("y"))
    builder.Connect(station.GetOutputPort("u_applied"), estimator.GetInputPort("u"))
    builder.Connect(estimator.GetOutputPort("x_hat"), idc.get_input_port_estimated_state())   # [q; v] -> [q; v]
    builder.Connect(source.GetOutputPort("x_ref"), idc.get_input_port_desired_state())        # [q; v] -> [q; v]
    builder.Connect(source.GetOutputPort("a_ref"), idc.get_input_port_desired_acceleration())
    builder.Connect(idc.get_output_port_control(), hold.get_input_port())
    builder.Connect(hold.get_output_port(), station.GetInputPort("u"))
    logs = {"x": LogVectorOutput(station.GetOutputPort("x"), builder, scenario.Ts),
            "x_ref": LogVectorOutput(source.GetOutputPort("x_ref"), builder, scenario.Ts)}
    return builder.Build(), logs, robot


def run(reference: str = "setpoint3", duration: float = 4.0, ki: float = 0.0) -> dict:
    diagram, logs, _ = build(reference, ki=ki)
    simulator = Simulator(diagram)
    simulator.AdvanceTo(duration)
    context = simulator.get_context()
    x, x_ref = (logs[k].FindLog(context).data().T for k in ("x", "x_ref"))
    e = (x - x_ref)[:, :4]
    half = len(e) // 2
    return {"rmse_2nd_half": np.sqrt(np.mean(e[half:] ** 2, axis=0)), "max_error": np.abs(e).max(axis=0)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference", default="setpoint3")
    parser.add_argument("--duration", type=float, default=4.0)
    parser.add_argument("--ki", type=float, default=0.0)
    args = parser.parse_args(argv)
    out = run(args.reference, args.duration, args.ki)
    print("joint position RMSE over the second half [rad, rad, m, rad]:", np.array2string(out["rmse_2nd_half"],
                                                                                         precision=3))
    return 0


if __name__ == "__main__":
    sys.exit(main())
