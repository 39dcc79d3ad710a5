"""The simulated SCARA as one Drake Diagram with named ports: the "hardware" station.

As RussTedrake/manipulation's ``MakeHardwareStation``: :func:`add_scara_station` adds the
robot side of a scenario (the MultibodyPlant from the URDF with SceneGraph, the joint stops,
the actuators and the position sensor, and a Meshcat visualizer if asked) as one subsystem
and exports its ports; estimators and controllers are added outside and wired to them::

    builder = DiagramBuilder()
    station = add_scara_station(builder, scenario)
    ... builder.Connect(controller.GetOutputPort("u"), station.GetInputPort("u"))

Ports of the station diagram:

* input ``u`` (4): the commanded joint torques [N m, N m, N, N m];
* output ``u_applied`` (4): the torques the actuators apply (the command, lowered by
  torque-limit faults): what a drive's current measurement reports, and what the filter is told;
* output ``y`` (4): the measured joint positions (noise and sensor faults included);
* output ``x`` (8): the true state in the paper's order (eq. 11), for logging and analysis;
* output ``plant_state`` (8): the same in Drake's [q; v] order;
* output ``query_object``: SceneGraph's, for visualizers added outside.

The simulated robot is the scenario's (``Scenario.true_params``: payload, scaled masses,
friction) and its initial positions are the plant's default positions, so any context the
diagram creates, ``Simulator(diagram)`` included, simulates that robot from that state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.geometry import MeshcatVisualizer
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import MatrixGain, PassThrough

from scara_drake.faults import parse_faults
from scara_drake.model import ScaraModel
from scara_drake.parameters import ScaraParameters
from scara_drake.plant import add_scara_plant
from scara_drake.state import DRAKE_INDEX_OF_PAPER
from scara_drake.systems.actuator import ActuatorLimiter
from scara_drake.systems.joint_limits import JointLimitForces
from scara_drake.systems.sensor import PositionSensor


@dataclass
class Station:
    """A built station: its Diagram (added to the outer builder) and handles inside it."""

    diagram: object
    plant: object
    scene_graph: object
    sensor: object
    joint_limits: object
    actuators: object
    visualizer: object
    nominal_params: ScaraParameters
    true_params: ScaraParameters
    q0: np.ndarray

    def GetInputPort(self, name):  # noqa: N802 - Drake's spelling, so a Station reads like a System
        return self.diagram.GetInputPort(name)

    def GetOutputPort(self, name):  # noqa: N802
        return self.diagram.GetOutputPort(name)


def add_scara_station(builder, scenario, *, q0=None, meshcat=None, nominal_params=None) -> Station:
    """Add the station of ``scenario`` (a validated :class:`~scara_drake.scenario.Scenario`)
    to ``builder`` and return its handles.

    Args:
        q0: initial joint positions (paper order; default ``scenario.initial_q``, else the
            middle of the joint ranges); the robot starts there at rest.
        meshcat: a ``pydrake.geometry.Meshcat`` to draw the robot in (inside the station).
        nominal_params: the URDF's parameters, if already read (saves a parse).
    """
    nominal = nominal_params if nominal_params is not None else ScaraParameters.from_urdf(scenario.robot.urdf)
    true_params = scenario.true_params(nominal)
    faults = parse_faults(scenario.faults)
    if q0 is None:
        q0 = scenario.initial_q if scenario.initial_q is not None else nominal.q_mid
    q0 = np.asarray(q0, dtype=float).reshape(4)

    inner = DiagramBuilder()
    plant, scene_graph = add_scara_plant(inner, scenario.robot.urdf, time_step=scenario.plant_time_step,
                                         params=true_params if scenario.robot.perturbed else None)
    plant.SetDefaultPositions(q0)
    sensor = inner.AddSystem(PositionSensor(noise_std=scenario.noise_std, seed=scenario.seed, Ts=scenario.Ts,
                                            faults=faults))
    inner.Connect(plant.get_state_output_port(), sensor.GetInputPort("plant_state"))
    to_paper = inner.AddSystem(MatrixGain(np.eye(8)[DRAKE_INDEX_OF_PAPER]))
    to_paper.set_name("paper_order")
    inner.Connect(plant.get_state_output_port(), to_paper.get_input_port())

    command = inner.AddNamedSystem("command", PassThrough(4))
    inner.ExportInput(command.get_input_port(), "u")
    actuators = None
    if any(f.kind == "torque-limit" for f in faults):
        actuators = inner.AddSystem(ActuatorLimiter(nominal.effort_limit, faults, scenario.Ts))
        inner.Connect(command.get_output_port(), actuators.GetInputPort("u_cmd"))
        applied = actuators.GetOutputPort("u")
    else:
        applied = command.get_output_port()
    inner.Connect(applied, plant.get_actuation_input_port())
    inner.ExportOutput(applied, "u_applied")
    limits = None
    if scenario.joint_limits and scenario.plant_time_step == 0:  # a discrete plant enforces them itself
        limits = inner.AddSystem(JointLimitForces(ScaraModel(nominal)))
        inner.Connect(plant.get_state_output_port(), limits.GetInputPort("plant_state"))
        inner.Connect(limits.GetOutputPort("generalized_force"), plant.get_applied_generalized_force_input_port())
    visualizer = None
    if meshcat is not None:
        visualizer = MeshcatVisualizer.AddToBuilder(inner, scene_graph, meshcat)

    inner.ExportOutput(sensor.GetOutputPort("y"), "y")
    inner.ExportOutput(to_paper.get_output_port(), "x")
    inner.ExportOutput(plant.get_state_output_port(), "plant_state")
    inner.ExportOutput(scene_graph.get_query_output_port(), "query_object")
    diagram = inner.Build()
    diagram.set_name("scara_station")
    builder.AddSystem(diagram)
    return Station(diagram=diagram, plant=plant, scene_graph=scene_graph, sensor=sensor, joint_limits=limits,
                   actuators=actuators, visualizer=visualizer, nominal_params=nominal, true_params=true_params,
                   q0=q0)
