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
* input ``disturbance`` (4, optional: unconnected it is zero): external generalized forces on
  the robot in the same units, for a user's own disturbance system (the scenario's own
  ``disturbance`` field is added inside the station);
* output ``u_applied`` (4): the torques the actuators apply (the command clamped to the effort
  limits, lowered by torque-limit faults, delayed by ``robot.actuation_delay_s``): what a
  drive's current measurement reports, and what the filter is told;
* output ``y`` (4): the measured joint positions (noise, bias, resolution and sensor faults
  included);
* output ``x`` (8): the true state in Drake's [q; v], for logging and analysis (the name of
  0.3, where it was in the paper's order); ``plant_state`` (8) is the same port under the
  plant's name;
* output ``query_object``: SceneGraph's, for visualizers added outside; ``body_poses``: the
  plant's, every body's pose in the world;
* for each model the scenario's ``directives`` add (a table, a fixture, a gripper): output
  ``<name>_state`` when it has states (a free body: 13) and input ``<name>_actuation`` when
  it has actuators.

The scenario's ``directives`` (Drake model directives) are processed into the plant before
it is finalized (:func:`scara_drake.robot.plant.add_directives`), as ``MakeHardwareStation`` does;
the SCARA keeps its own model instance, so ``x``, the sensor, the joint stops and the forces
act on the SCARA's positions and velocities alone (:func:`scara_drake.robot.plant.scara_instance`).

The simulated robot is the scenario's (``Scenario.true_params``: payload, scaled masses,
friction; plus its Coulomb friction, disturbances and actuation delay,
:mod:`scara_drake.sim.perturbations`) and its initial positions are the plant's default
positions, so any context the diagram creates, ``Simulator(diagram)`` included, simulates
that robot from that state. Payload events change the plant's context at their times;
``ClosedLoop.advance_to`` applies them (``station.payload_schedule``).

Forces into the plant: the applied torque goes to its actuation port (the plant's own clamp
is off: the actuator stage clamps the command, so that forces summed into the plant's
actuation are not clamped with it); ``disturbance`` is the model instance's actuation port,
which the plant adds; the joint stops, the Coulomb friction and the scenario's disturbances
are summed into ``applied_generalized_force``.
"""

from __future__ import annotations

import numpy as np
from pydrake.geometry import MeshcatVisualizer
from pydrake.multibody.tree import ModelInstanceIndex, default_model_instance, world_model_instance
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import MatrixGain

from scara_drake.robot.model import ScaraModel
from scara_drake.robot.parameters import ScaraParameters
from scara_drake.robot.plant import add_scara_plant, scara_instance
from scara_drake.sim.faults import parse_faults
from scara_drake.sim.joint_limits import JointLimitForces
from scara_drake.sim.perturbations import (
    PayloadSchedule,
    add_actuators,
    add_coulomb_friction,
    add_disturbance_source,
    sum_ports,
)
from scara_drake.sim.sensor import PositionSensor


class ScaraStation(Diagram):
    """The station of a scenario as a Drake Diagram (see the module); handles to its parts
    are attributes: ``plant``, ``scene_graph``, ``sensor``, ``joint_limits``, ``actuators``
    (the torque-limit stage, None without such faults), ``visualizer``, ``nominal_params``,
    ``true_params`` (at t = 0; the directives' models are not in them), ``payload_schedule``,
    ``q0``, ``scara_instance`` and ``models`` (the names of the directives' models); and
    accessors in Drake's spelling: :meth:`get_plant`, :meth:`get_scene_graph`,
    :meth:`get_sensor`, :meth:`get_scara_model_instance`."""

    def __init__(self, scenario, *, q0=None, meshcat=None, nominal_params=None, horizon_s=None):
        super().__init__()
        nominal = nominal_params if nominal_params is not None else ScaraParameters.from_urdf(scenario.robot.urdf)
        true_params = scenario.true_params(nominal)
        faults = parse_faults(scenario.faults)
        if q0 is None:  # the loop's rule (imported here: closed_loop builds on this module)
            from scara_drake.sim.loop_reference import initial_state

            q0 = initial_state(scenario)[0::2]
        q0 = np.asarray(q0, dtype=float).reshape(4)
        robot = scenario.robot

        inner = DiagramBuilder()
        plant, scene_graph = add_scara_plant(inner, robot.urdf, time_step=scenario.plant_time_step,
                                             params=true_params if robot.perturbed else None, clamp_effort=False,
                                             directives=scenario.directives)
        # the SCARA's own instance: the directives' models have their own positions and ports
        instance = scara_instance(plant)
        state = plant.get_state_output_port(instance)
        plant.SetDefaultPositions(instance, q0)
        sensor = inner.AddSystem(PositionSensor(noise_std=scenario.noise_std, seed=scenario.seed, Ts=scenario.Ts,
                                                faults=faults, bias=scenario.sensor.bias,
                                                resolution=scenario.sensor.resolution))
        inner.Connect(state, sensor.GetInputPort("plant_state"))

        command, applied, actuators = add_actuators(inner, nominal.effort_limit, faults, robot.actuation_delay_s,
                                                    scenario.Ts)
        inner.ExportInput(command, "u")
        rows = [plant.get_joint_actuator(a).input_start() for a in plant.GetJointActuatorIndices(instance)]
        inner.Connect(_embedded(inner, applied, rows, plant.num_actuators(), "actuation_of_scara"),
                      plant.get_actuation_input_port())
        inner.ExportOutput(applied, "u_applied")
        inner.ExportInput(plant.get_actuation_input_port(instance), "disturbance")

        forces, limits = [], None
        if scenario.joint_limits and scenario.plant_time_step == 0:  # a discrete plant enforces them itself
            limits = inner.AddSystem(JointLimitForces(ScaraModel(nominal)))
            inner.Connect(state, limits.GetInputPort("plant_state"))
            forces.append(limits.GetOutputPort("generalized_force"))
        friction = add_coulomb_friction(inner, plant, robot.coulomb, robot.coulomb_speed, state=state)
        if friction is not None:
            forces.append(friction)
        horizon = horizon_s if horizon_s is not None else (scenario.duration_s or 3600.0)
        external = add_disturbance_source(inner, scenario.disturbance, scenario.seed, scenario.Ts, horizon)
        if external is not None:
            forces.append(external)
        total = sum_ports(inner, forces, "generalized_forces")
        if total is not None:
            rows = [plant.get_joint(j).velocity_start() for j in plant.GetJointIndices(instance)
                    if plant.get_joint(j).num_velocities() > 0]
            inner.Connect(_embedded(inner, total, rows, plant.num_velocities(), "forces_on_scara"),
                          plant.get_applied_generalized_force_input_port())
        visualizer = None
        if meshcat is not None:
            visualizer = MeshcatVisualizer.AddToBuilder(inner, scene_graph, meshcat)

        inner.ExportOutput(sensor.GetOutputPort("y"), "y")
        inner.ExportOutput(state, "x")
        inner.ExportOutput(state, "plant_state")
        inner.ExportOutput(scene_graph.get_query_output_port(), "query_object")
        inner.ExportOutput(plant.get_body_poses_output_port(), "body_poses")
        models = []
        for i in range(plant.num_model_instances()):  # the directives' models, by their names
            other = ModelInstanceIndex(i)
            name = plant.GetModelInstanceName(other)
            if other in (instance, default_model_instance(), world_model_instance()):
                continue
            models.append(name)
            if plant.num_positions(other) + plant.num_velocities(other) > 0:
                inner.ExportOutput(plant.get_state_output_port(other), f"{name}_state")
            if plant.num_actuated_dofs(other) > 0:
                inner.ExportInput(plant.get_actuation_input_port(other), f"{name}_actuation")
        inner.BuildInto(self)
        self.set_name("scara_station")
        self.plant, self.scene_graph, self.sensor = plant, scene_graph, sensor
        self.scara_instance, self.models = instance, models
        self.joint_limits, self.actuators, self.visualizer = limits, actuators, visualizer
        self.nominal_params, self.true_params, self.q0 = nominal, true_params, q0
        base = scenario.replace(robot=robot.replace(payload_kg=0.0, payload_radius_m=0.0)).true_params(nominal)
        self.payload_schedule = PayloadSchedule(base, robot.payload_kg, robot.payload_radius_m,
                                                robot.payload_events)

    @property
    def diagram(self):  # the station is its own diagram (scripts of 0.3 read station.diagram)
        return self

    # Drake's spelling of the handles (the attributes above are the same objects)
    def get_plant(self):
        """The MultibodyPlant: the SCARA and the scenario's directives' models."""
        return self.plant

    def get_scene_graph(self):
        return self.scene_graph

    def get_sensor(self):
        return self.sensor

    def get_scara_model_instance(self):
        """The SCARA's ModelInstanceIndex in :meth:`get_plant` (its state is the port ``x``)."""
        return self.scara_instance


def _embedded(builder, port, rows, size: int, name: str):
    """``port`` (4: the SCARA's joints) as the plant-wide vector of ``size`` it is part of, at
    ``rows`` (zeros elsewhere: the directives' models): the port itself when the SCARA is all
    the plant has."""
    if size == len(rows) and list(rows) == list(range(size)):
        return port
    gain = np.zeros((size, len(rows)))
    gain[list(rows), range(len(rows))] = 1.0
    embed = builder.AddNamedSystem(name, MatrixGain(gain))
    builder.Connect(port, embed.get_input_port())
    return embed.get_output_port()


#: the name of 0.3
Station = ScaraStation


def add_scara_station(builder, scenario, *, q0=None, meshcat=None, nominal_params=None) -> ScaraStation:
    """Add the station of ``scenario`` (a validated :class:`~scara_drake.sim.scenario.Scenario`)
    to ``builder`` and return it.

    Args:
        q0: initial joint positions (paper order); the robot starts there at rest. Default:
            where :func:`~scara_drake.sim.closed_loop.build_closed_loop` starts the scenario
            (:func:`~scara_drake.sim.loop_reference.initial_state`: ``scenario.initial_q``, else the
            start of its reference).
        meshcat: a ``pydrake.geometry.Meshcat`` to draw the robot in (inside the station).
        nominal_params: the URDF's parameters, if already read (saves a parse).
    """
    return builder.AddSystem(ScaraStation(scenario, q0=q0, meshcat=meshcat, nominal_params=nominal_params))
