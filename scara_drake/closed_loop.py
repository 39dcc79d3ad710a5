"""One builder for every closed-loop diagram: plant + sensor + filter + controller + reference.

Scripts, tests and the CLI all call :func:`build_closed_loop`; it returns the diagram with
handles to the subsystems.

Plant integration (measured, see docs/DEVELOPERS.md "Integration"): the plant is a
continuous MultibodyPlant integrated by fixed-step RK3 at h = Ts/2 by default. The torque
is piecewise constant between controller updates, so the integrator never needs to
step across a discontinuity; at h = 0.5 ms its error against a 1e-12-accurate reference
is ~1e-10 rad over 10 s, and it is faster than Drake's default error-controlled RK3.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator, SimulatorConfig
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from scara_drake.model import ScaraModel
from scara_drake.parameters import ScaraParameters
from scara_drake.plant import add_scara_plant, apply_parameters
from scara_drake.reference import resolve
from scara_drake.state import drake_from_paper
from scara_drake.systems.hinf_kalman_filter import HinfKalmanFilter
from scara_drake.systems.reference_source import ReferenceSource
from scara_drake.systems.sensor import PositionSensor

CONTROLLERS = ("hinf", "flatness", "computed-torque", "lqr", "pd")


def make_controller(name: str, model: ScaraModel, Ts: float, options: dict | None = None):
    """The controller LeafSystem called ``name``; all share the ports x_hat, x_ref, a_ref -> u, V."""
    options = dict(options or {})
    if name == "hinf":
        from scara_drake.systems.hinf_controller import NonlinearHinfController

        return NonlinearHinfController(model, Ts=Ts, **options)
    if name == "flatness":
        from scara_drake.systems.flatness_controller import FlatnessController

        return FlatnessController(model, Ts=Ts, **options)
    if name in ("computed-torque", "lqr", "pd"):
        from scara_drake.systems import baselines

        cls = {"computed-torque": baselines.ComputedTorqueController, "lqr": baselines.LqrController,
               "pd": baselines.PdGravityController}[name]
        return cls(model, Ts=Ts, **options)
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")


@dataclass
class ClosedLoop:
    """A built closed-loop diagram and handles to what scripts need."""

    diagram: Diagram
    plant: object
    scene_graph: object
    controller: object
    estimator: object
    sensor: object
    reference_source: object
    trajectory: object
    model: ScaraModel
    true_params: ScaraParameters
    Ts: float
    x0: np.ndarray
    loggers: dict = field(default_factory=dict)
    meshcat: object = None
    visualizer: object = None
    integrator: str = "runge_kutta3:fixed"
    integrator_step: float | None = None
    integrator_accuracy: float = 1e-6
    faults: list = field(default_factory=list)
    actuators: object = None
    joint_limits: object = None

    def counters(self, context) -> dict:
        """Every run-time counter of the diagram's systems, from a root context."""
        out = {}
        for prefix, system in (("controller", self.controller), ("kf", self.estimator),
                               ("", self.actuators), ("", self.joint_limits)):
            if system is None or not hasattr(system, "counters"):
                continue
            values = system.counters(system.GetMyContextFromRoot(context))
            out.update({f"{prefix}_{k}" if prefix else k: v for k, v in values.items()})
        return out

    def create_context(self, x0=None, x_hat0=None):
        """A root context with the true robot's parameters and the initial state set."""
        context = self.diagram.CreateDefaultContext()
        plant_context = self.plant.GetMyMutableContextFromRoot(context)
        apply_parameters(self.plant, plant_context, self.true_params)
        x0 = self.x0 if x0 is None else np.asarray(x0, float)
        self.plant.SetPositionsAndVelocities(plant_context, drake_from_paper(x0))
        est_context = self.estimator.GetMyMutableContextFromRoot(context)
        x_hat0 = x0 if x_hat0 is None else np.asarray(x_hat0, float)
        est_context.get_mutable_discrete_state(0).SetFromVector(x_hat0)
        return context

    def create_simulator(self, context=None) -> Simulator:
        """A Simulator with the integrator chosen for this plant (see the module docstring)."""
        simulator = Simulator(self.diagram, context if context is not None else self.create_context())
        ApplySimulatorConfig(self.simulator_config(), simulator)
        simulator.Initialize()
        return simulator

    def simulator_config(self) -> SimulatorConfig:
        """The integrator settings: ``integrator`` is a Drake integration scheme name with
        an optional ``:fixed`` suffix for fixed-step mode (default ``runge_kutta3:fixed``,
        step ``integrator_step``, default Ts/2)."""
        scheme, _, mode = self.integrator.partition(":")
        return SimulatorConfig(
            integration_scheme=scheme,
            max_step_size=self.integrator_step or self.Ts / 2,
            accuracy=self.integrator_accuracy,
            use_error_control=(mode != "fixed"),
            publish_every_time_step=False)


def build_closed_loop(*, controller: str = "hinf", reference="setpoint1", urdf=None,
                      true_params: ScaraParameters | None = None, m2_change: float = 0.0,
                      noise_std: float = 0.0, seed: int = 0, Ts: float = 1e-3,
                      controller_options: dict | None = None, kf_options: dict | None = None,
                      x0=None, meshcat=None, log: bool = True, integrator: str = "runge_kutta3:fixed",
                      integrator_step: float | None = None, integrator_accuracy: float = 1e-6,
                      plant_time_step: float = 0.0, reference_source=None, faults=(),
                      joint_limits: bool = True) -> ClosedLoop:
    """Build plant (MultibodyPlant + SceneGraph from the URDF) -> sensor -> H-inf KF ->
    controller -> plant, with the reference source, loggers and, if ``meshcat`` is given,
    a MeshcatVisualizer.

    Args:
        controller: controller name (see :data:`CONTROLLERS`).
        reference: a setpoint name (``"setpoint3"``), a CSV path or a Trajectory.
        urdf: the robot (default: the packaged URDF).
        true_params: parameters of the simulated robot (default: the URDF's); the
            controller and the filter always use the nominal model from the URDF.
        m2_change: the paper's disturbance test: the real m2 is (1 + m2_change) times the
            nominal one (applied on top of ``true_params``).
        noise_std: standard deviation of the position measurement noise [rad, m].
        seed: noise seed.
        Ts: sampling period of sensor, filter and controller [s].
        x0: initial state (paper order); default: the reference's own initial state.
        integrator: Drake integration scheme for a continuous plant, ``:fixed`` for fixed
            steps of ``integrator_step`` (default Ts/2).
        plant_time_step: > 0 makes the plant a discrete MultibodyPlant (SAP) instead.
        faults: injected faults (strings or :class:`~scara_drake.faults.Fault`), see
            :mod:`scara_drake.faults`; torque limits add an ``actuators`` stage.
        joint_limits: enforce the URDF joint limits on the continuous plant with
            :class:`~scara_drake.systems.joint_limits.JointLimitForces` (a discrete plant
            enforces them itself).
        reference_source: a System with output ports ``x_ref`` (8) and ``a_ref`` (4) to use
            instead of a ReferenceSource playing ``reference`` (e.g. the live
            :class:`~scara_drake.teleop.TeleopReference`); ``reference`` then only gives
            the default ``x0`` and ``ClosedLoop.trajectory``.
    """
    if not (np.isfinite(Ts) and Ts > 0):
        raise ValueError(f"Ts = {Ts!r}: the sampling period must be > 0")
    nominal = ScaraParameters.from_urdf(urdf)
    model = ScaraModel(nominal)
    true_params = (true_params or nominal)
    if m2_change:
        if not -1.0 < m2_change:
            raise ValueError(f"m2_change = {m2_change}: the real m2 must stay > 0 (fraction > -1)")
        true_params = true_params.with_m2_change(m2_change)
    trajectory = resolve(reference)
    trajectory.check_limits(nominal)
    if x0 is None:
        x0 = trajectory.x0 if getattr(trajectory, "x0", None) is not None else trajectory.state(0.0)
    x0 = np.asarray(x0, dtype=float)

    from scara_drake.faults import parse_faults

    faults = parse_faults(faults)
    builder = DiagramBuilder()
    plant, scene_graph = add_scara_plant(builder, urdf, time_step=plant_time_step)
    sensor = builder.AddSystem(PositionSensor(noise_std=noise_std, seed=seed, Ts=Ts, faults=faults))
    kf_opts = {"R": max(float(np.max(noise_std)) ** 2, 1e-10)}
    kf_opts.update(kf_options or {})
    estimator = builder.AddSystem(HinfKalmanFilter(model, Ts=Ts, x0=x0, **kf_opts))
    ctrl = builder.AddSystem(make_controller(controller, model, Ts, controller_options))
    source = builder.AddSystem(reference_source if reference_source is not None else ReferenceSource(trajectory))

    builder.Connect(plant.get_state_output_port(), sensor.get_input_port(0))
    builder.Connect(sensor.GetOutputPort("y"), estimator.GetInputPort("y"))
    builder.Connect(ctrl.GetOutputPort("u"), estimator.GetInputPort("u"))
    builder.Connect(estimator.GetOutputPort("x_hat"), ctrl.GetInputPort("x_hat"))
    builder.Connect(source.GetOutputPort("x_ref"), ctrl.GetInputPort("x_ref"))
    builder.Connect(source.GetOutputPort("a_ref"), ctrl.GetInputPort("a_ref"))
    actuators = None
    if any(f.kind == "torque-limit" for f in faults):
        from scara_drake.systems.actuator import ActuatorLimiter

        actuators = builder.AddSystem(ActuatorLimiter(nominal.effort_limit, faults, Ts))
        builder.Connect(ctrl.GetOutputPort("u"), actuators.GetInputPort("u_cmd"))
        builder.Connect(actuators.GetOutputPort("u"), plant.get_actuation_input_port())
    else:
        builder.Connect(ctrl.GetOutputPort("u"), plant.get_actuation_input_port())
    limits = None
    if joint_limits and plant_time_step == 0:
        from scara_drake.systems.joint_limits import JointLimitForces

        limits = builder.AddSystem(JointLimitForces(model, Ts=Ts))
        builder.Connect(plant.get_state_output_port(), limits.GetInputPort("plant_state"))
        builder.Connect(limits.GetOutputPort("generalized_force"), plant.get_applied_generalized_force_input_port())

    loggers = {}
    if log:
        loggers = {
            "x": LogVectorOutput(plant.get_state_output_port(), builder, Ts),
            "x_hat": LogVectorOutput(estimator.GetOutputPort("x_hat"), builder, Ts),
            "x_ref": LogVectorOutput(source.GetOutputPort("x_ref"), builder, Ts),
            "u": LogVectorOutput(ctrl.GetOutputPort("u"), builder, Ts),
            "V": LogVectorOutput(ctrl.GetOutputPort("V"), builder, Ts),
        }
        for name, logger in loggers.items():
            logger.set_name(f"log_{name}")
    visualizer = None
    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer

        visualizer = MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
    diagram = builder.Build()
    diagram.set_name(f"scara_closed_loop_{controller}")
    return ClosedLoop(diagram=diagram, plant=plant, scene_graph=scene_graph, controller=ctrl,
                      estimator=estimator, sensor=sensor, reference_source=source,
                      trajectory=trajectory, model=model, true_params=true_params, Ts=Ts, x0=x0,
                      loggers=loggers, meshcat=meshcat, visualizer=visualizer,
                      integrator=integrator, integrator_step=integrator_step,
                      integrator_accuracy=integrator_accuracy, faults=faults, actuators=actuators,
                      joint_limits=limits)
