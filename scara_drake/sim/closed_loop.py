"""One builder for every closed-loop diagram: station + H-inf KF + controller + reference.

Scripts, tests and the CLI all call :func:`build_closed_loop` with a
:class:`~scara_drake.sim.scenario.Scenario`; it returns the diagram with handles to the
subsystems. The pieces are the Drake way of composing a loop, so a script can also wire its
own::

    builder = DiagramBuilder()
    station = add_scara_station(builder, scenario)              # plant, stops, sensor
    estimator = builder.AddSystem(HinfKalmanFilter(model, ...))  # y, u -> x_hat
    controller = builder.AddSystem(registry.create("hinf", model, Ts))

and :func:`connect_loop` wires them as this module does.

The scenario's robot and initial state are the diagram's defaults (the plant is built from
the URDF with the scenario's perturbation, its default positions are the initial state and
the filter starts there), so ``Simulator(loop.diagram)`` simulates what the scenario says.

Plant integration (measured, see docs/DEVELOPERS.md "Integration"): the plant is a
continuous MultibodyPlant integrated by RK3 with error control (accuracy 1e-6, steps up to
1.5 ms, which the 1 ms samples end) by default (``Scenario.simulator_config``). The torque is
piecewise constant between controller updates, so the integrator never steps across a
discontinuity; over the eight setpoint tests its positions stay within 8.6e-9 rad of the
fixed-step RK3 at 0.5 ms and within 7.9e-9 rad of a 1e-12-accurate RK5 reference.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass, field
from operator import attrgetter

import numpy as np
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import Demultiplexer, LogVectorOutput, Multiplexer

from scara_drake.base.errors import ScenarioError
from scara_drake.control import registry
from scara_drake.estimation.hinf_kalman_filter import ESTIMATE_PARTS, HinfKalmanFilter
from scara_drake.robot.model import ScaraModel
from scara_drake.robot.parameters import ScaraParameters
from scara_drake.robot.reference import Trajectory
from scara_drake.sim.loop_reference import REST_TOLERANCE, initial_state, plan_task, reference_trajectory  # noqa: F401 - the loop's public names
from scara_drake.sim.reference_source import ReferenceSource
from scara_drake.sim.scenario import Scenario, resolve_scenario
from scara_drake.sim.start_shaping import StartShaping
from scara_drake.sim.station import Station, add_scara_station

#: a reference whose initial velocities are below this [rad/s, m/s] starts at rest

#: the ports a controller must have to be wired by :func:`connect_loop` (x_hat, x_ref in
#: Drake's [q; v]); an output ``V`` (1, its Lyapunov function) is logged when it has one
CONTROLLER_INPUTS = {"x_hat": 8, "x_ref": 8, "a_ref": 4}
CONTROLLER_OUTPUTS = {"u": 4}


@dataclass
class ClosedLoop:
    """A built closed-loop diagram and handles to what scripts need."""

    diagram: Diagram
    scenario: Scenario
    station: Station
    controller: object
    estimator: object
    reference_source: object
    trajectory: Trajectory
    model: ScaraModel
    x0: np.ndarray
    loggers: dict = field(default_factory=dict)
    meshcat: object = None
    #: why the scenario cannot rerun this loop ("": it can): a controller instance the
    #: registry did not create (:func:`record_controller`)
    unrecorded: str = ""

    # the station's parts, for scripts that reach into the plant (read-only, as the station's)
    plant = property(attrgetter("station.plant"))
    scene_graph = property(attrgetter("station.scene_graph"))
    sensor = property(attrgetter("station.sensor"))
    visualizer = property(attrgetter("station.visualizer"))
    true_params = property(attrgetter("station.true_params"))  # the real robot's ScaraParameters

    @property
    def Ts(self) -> float:  # noqa: N802 - the paper's symbol
        return self.scenario.Ts

    @property
    def controller_label(self) -> str:
        """The controller's registry name, or the instance's name when the registry did not make it."""
        return self.controller.get_name() if self.unrecorded else self.scenario.controller

    def scenario_yaml(self, duration_s: float | None = None) -> str:
        """The scenario.yaml of a run of this loop: the scenario as it ran (with ``duration_s``),
        every file it read by its absolute path (so the file reruns it from any folder); a loop
        the file cannot rerun starts with comment lines that say so and why (and its controller
        is ``unrecorded``, which is refused)."""
        scenario = self.scenario if duration_s is None else self.scenario.replace(duration_s=duration_s)
        text = scenario.with_absolute_paths().to_yaml()
        if not self.unrecorded:
            return text
        lines = textwrap.wrap(f"This file records a run it cannot rerun: {self.unrecorded}. Its controller field "
                              f"is {registry.UNRECORDED!r}, which no scenario runs: to rerun, register the controller "
                              "(scara_drake.control.registry.register) and name it there.", 88)
        return "".join(f"# {line}\n" for line in lines) + text

    def counters(self, context) -> dict:
        """Every run-time counter of the diagram's systems, from a root context."""
        out = {}
        for prefix, system in (("controller", self.controller), ("kf", self.estimator),
                               ("", self.station.actuators), ("", self.station.joint_limits)):
            if system is None or not hasattr(system, "counters"):
                continue
            values = system.counters(system.GetMyContextFromRoot(context))
            out.update({f"{prefix}_{k}" if prefix else k: v for k, v in values.items()})
        return out

    def create_context(self):
        """A root context: the diagram's defaults are the scenario's robot and initial state
        (a payload event at t = 0 is applied)."""
        context = self.diagram.CreateDefaultContext()
        schedule = self.station.payload_schedule
        if any(t <= 0.0 for t in schedule.times):
            schedule.apply(self.plant, self.plant.GetMyMutableContextFromRoot(context), 0.0)
        return context

    def create_simulator(self, context=None) -> Simulator:
        """A Simulator with the scenario's integrator settings, initialized."""
        simulator = Simulator(self.diagram, context if context is not None else self.create_context())
        ApplySimulatorConfig(self.scenario.simulator_config, simulator)
        simulator.Initialize()
        return simulator

    def advance_to(self, simulator, t: float) -> None:
        """``simulator.AdvanceTo(t)``, stopping at each payload event on the way to write the
        new payload into the plant's context (``robot.payload_events``; a system of the diagram
        cannot change the plant's parameters, so the one who advances the simulator does)."""
        schedule = self.station.payload_schedule
        context = simulator.get_mutable_context()
        for t_event in schedule.times:
            if context.get_time() < t_event <= t:
                simulator.AdvanceTo(t_event)
                schedule.apply(self.plant, self.plant.GetMyMutableContextFromRoot(context), t_event)
        simulator.AdvanceTo(t)


def _check_controller(controller) -> None:
    if not isinstance(controller, LeafSystem) and not isinstance(controller, Diagram):
        raise ScenarioError(f"controller {controller!r}: a registry name or a Drake System")
    for ports, get, kind in ((CONTROLLER_INPUTS, controller.GetInputPort, "input"),
                             (CONTROLLER_OUTPUTS, controller.GetOutputPort, "output")):
        for name, size in ports.items():
            if not (controller.HasInputPort(name) if kind == "input" else controller.HasOutputPort(name)):
                raise ScenarioError(f"controller {controller.get_name()!r} has no {kind} port {name!r}; a "
                                    f"controller needs inputs {dict(CONTROLLER_INPUTS)} and outputs "
                                    f"{dict(CONTROLLER_OUTPUTS)}")
            if get(name).size() != size:
                raise ScenarioError(f"controller {controller.get_name()!r}: port {name!r} has size "
                                    f"{get(name).size()}, needs {size}")


def estimate_ports(builder, estimator) -> dict:
    """The estimator's ``x_hat``, ``theta_hat`` and ``d_hat`` outputs, as ports to connect: for
    a HinfKalmanFilter the outputs of a C++ Demultiplexer of its whole sample (``posterior``)
    or of its stacked ``estimate``, one Python call per sample for all three; else the
    estimator's own ports."""
    if estimator.HasOutputPort("posterior") and hasattr(estimator, "posterior_parts"):
        parts = estimator.posterior_parts()
        port = estimator.GetOutputPort("posterior")
    elif estimator.HasOutputPort("estimate"):
        parts, port = ESTIMATE_PARTS, estimator.GetOutputPort("estimate")
    else:
        return {name: estimator.GetOutputPort(name) for name in ESTIMATE_PARTS if estimator.HasOutputPort(name)}
    split = builder.AddNamedSystem(f"{estimator.get_name()}_split", Demultiplexer(list(parts.values())))
    builder.Connect(port, split.get_input_port())
    return {name: split.get_output_port(i) for i, name in enumerate(parts) if name in ESTIMATE_PARTS}


def connect_loop(builder, station, estimator, controller, reference_source) -> dict:
    """Wire station -> estimator -> controller -> station, with the reference. The filter is
    told the torque the actuators applied; the estimated parameters and disturbance forces go
    to the controller when the filter estimates them and the controller takes them. Returns
    the ports the estimate was connected from (:func:`estimate_ports`)."""
    builder.Connect(station.GetOutputPort("y"), estimator.GetInputPort("y"))
    builder.Connect(station.GetOutputPort("u_applied"), estimator.GetInputPort("u"))
    ports = estimate_ports(builder, estimator)
    builder.Connect(ports["x_hat"], controller.GetInputPort("x_hat"))
    for name, used in (("theta_hat", getattr(estimator, "parameters", False)),
                       ("d_hat", getattr(estimator, "forces", False))):
        if used and controller.HasInputPort(name):
            builder.Connect(ports[name], controller.GetInputPort(name))
    builder.Connect(reference_source.GetOutputPort("x_ref"), controller.GetInputPort("x_ref"))
    builder.Connect(reference_source.GetOutputPort("a_ref"), controller.GetInputPort("a_ref"))
    builder.Connect(controller.GetOutputPort("u"), station.GetInputPort("u"))
    return ports


#: the series logged at Ts, in the order of the one logger's rows (x, x_hat, x_ref in [q; v],
#: as the ports carry them; V only from a controller that has it)
LOG_SERIES = {"x": 8, "x_hat": 8, "x_ref": 8, "u": 4, "V": 1}


class SeriesLogger:
    """One series of the loop's logger (one VectorLogSink of every series stacked by a C++
    Multiplexer: one publish event per sample instead of five), used as a VectorLogSink:
    ``FindLog(context)`` gives ``sample_times()`` and ``data()`` (this series' rows)."""

    def __init__(self, sink, rows: slice):
        self.sink, self.rows = sink, rows

    def FindLog(self, context):  # noqa: N802 - a VectorLogSink's spelling
        return _SeriesLog(self.sink.FindLog(context), self.rows)


class _SeriesLog:
    def __init__(self, log, rows):
        self._log, self._rows = log, rows

    def sample_times(self):
        return self._log.sample_times()

    def data(self):
        return self._log.data()[self._rows]

    def num_samples(self):
        return self._log.num_samples()


def add_loggers(builder, Ts: float, ports: dict) -> dict:
    """One logger at Ts of ``ports`` (name -> output port, the names and sizes of LOG_SERIES;
    ``V`` may be absent), stacked by a Multiplexer; returns name -> :class:`SeriesLogger`, and
    ``"all"`` -> the VectorLogSink."""
    series = {name: size for name, size in LOG_SERIES.items() if name in ports}
    mux = builder.AddNamedSystem("log_stack", Multiplexer(list(series.values())))
    for i, name in enumerate(series):
        builder.Connect(ports[name], mux.get_input_port(i))
    sink = LogVectorOutput(mux.get_output_port(), builder, Ts)
    sink.set_name("log")
    loggers, row = {"all": sink}, 0
    for name, size in series.items():
        loggers[name] = SeriesLogger(sink, slice(row, row + size))
        row += size
    return loggers


#: samples a channel must repeat bit for bit to count as a frozen sensor (with noise declared)
FREEZE_AFTER = 20


#: the estimator fields whose None means "the controller's default" (the registry), with the
#: default of a controller that names none
ESTIMATOR_DEFAULTS = {"kind": "hinf-kf", "disturbance": "none", "force_model": "random-walk", "noise": "stated",
                      "gate_mode": "fixed"}


def estimator_setting(scenario: Scenario, key: str, controller=None) -> str:
    """The scenario's ``estimator.<key>``, or its controller's default: the registry's for a
    registry name; for a controller System instance (``controller``) what it reads: the filter
    estimates the parameters only for a controller with an input ``theta_hat``, the forces only
    for one with ``d_hat`` (none of them: the paper's 8-state filter), the other fields
    :data:`ESTIMATOR_DEFAULTS`."""
    value = getattr(scenario.estimator, key)
    if value is not None:
        return value
    if controller is not None:
        if key != "disturbance":
            return ESTIMATOR_DEFAULTS[key]
        reads = [part for part, port in (("parameters", "theta_hat"), ("forces", "d_hat"))
                 if controller.HasInputPort(port)]
        return "+".join(reads) or "none"
    return registry.get(scenario.controller).estimator.get(key, ESTIMATOR_DEFAULTS[key])


def record_controller(scenario: Scenario, controller, nominal: ScaraParameters) -> tuple[Scenario, str]:
    """(the scenario that records a run with the controller System instance ``controller``,
    the reason it cannot be rerun from that record or ""): an instance the registry created
    (:func:`scara_drake.control.registry.create`) for the scenario's URDF and Ts is recorded by its
    name and options; any other gets the controller name ``unrecorded``, which no scenario
    runs (:data:`scara_drake.control.registry.UNRECORDED`), and a description that says so."""
    record = registry.record_of(controller)
    kind = f"{type(controller).__module__}.{type(controller).__qualname__}"
    if record is None:
        reason = (f"its controller was a {kind} System instance ({controller.get_name()!r}) that the registry did "
                  "not create, so nothing records how to build it")
    elif record.params is not None and record.params != nominal:
        reason = (f"its controller, the registry's {record.name!r}, was built on a model other than the "
                  "scenario's URDF")
    elif abs(record.Ts - scenario.Ts) > 1e-15:
        reason = f"its controller, the registry's {record.name!r}, was built for Ts = {record.Ts:g} s, not the " \
                 f"scenario's {scenario.Ts:g} s"
    else:
        return scenario.replace(controller=record.name, controller_options=dict(record.options)), ""
    note = f"a run with a {type(controller).__name__} controller instance: not rerunnable from this file"
    description = f"{scenario.description} ({note})" if scenario.description else note
    return scenario.replace(controller=registry.UNRECORDED, controller_options={}, description=description), reason


def start_wn(scenario: Scenario) -> float:
    """The scenario's ``start_wn``, or its controller's default (the registry; 0: none)."""
    if scenario.start_wn is not None:
        return float(scenario.start_wn)
    return float(registry.get(scenario.controller).start_wn)


def make_estimator(scenario: Scenario, model: ScaraModel, x0) -> HinfKalmanFilter:
    """The H-infinity Kalman filter of ``scenario.estimator``, starting at ``x0``.

    With ``force_model: adaptive`` the forces carry what the model lacks (every unmodelled
    acceleration, through g(x)), so the state's own white process noise is small: (3e-9, 1e-8)
    (rad^2, (rad/s)^2 per second, times Ts per step) for each (position, velocity) pair (the
    paper's 8-state filter: 1e-4 on the velocities), and the prior (1e-10, 1e-8). The pair was
    chosen on a half-decade grid (positions 1e-10..3e-8, velocities 0..1e-6) by the attenuation
    of the loop linearized through the filter (:func:`scara_drake.studies.hinf_norms.check`, 4
    points per reference): 73.8 against the design's rho = 81.18 (73.0 at 12 points), where
    the previous (1e-10, 1e-6) gave 95.3 and velocities at 0 up to 109.8; larger position noise
    weakens the force estimate (m2 +5 %: 1.3e-4 at (3e-8, 1e-7)). A velocity noise of 1e-6 had
    also set the nominal run's floor: ~98 % of its torque noise was K on v_hat (issue #22:
    nominal worst second-half RMSE over seeds 0-31 of setpoint3 and setpoint5 2.06e-6 before,
    1.38e-6 now)"""
    e = scenario.estimator
    disturbance = estimator_setting(scenario, "disturbance")
    force_model = estimator_setting(scenario, "force_model")
    noise = estimator_setting(scenario, "noise")
    # R: the stated variance; estimated online, its prior is a generic encoder's 1e-10 (no
    # user knows the true noise), else the simulation's own noise (at least 1e-10)
    R = e.R if e.R is not None else (1e-10 if noise == "estimated" else max(scenario.noise_std**2, 1e-10))
    quiet = "forces" in disturbance and force_model == "adaptive"
    Q = np.tile([3e-9, 1e-8], 4) * scenario.Ts if quiet else None
    P0 = np.tile([1e-10, 1e-8], 4) if quiet else None
    return HinfKalmanFilter(model, Ts=scenario.Ts, x0=x0, R=R, theta=e.theta, gate=e.gate, Q=Q, P0=P0,
                            resync_after=e.resync_after, parameters="parameters" in disturbance,
                            forces="forces" in disturbance, payload_prior_kg=e.payload_prior_kg,
                            parameter_prior=e.parameter_prior, parameter_walk=e.parameter_walk,
                            significance=e.significance, force_model=force_model,
                            noise=noise, gate_mode=estimator_setting(scenario, "gate_mode"),
                            freeze_after=FREEZE_AFTER if scenario.noise_std > 0 else 0)


def build_closed_loop(scenario=None, *, controller=None, reference=None, reference_source=None,
                      meshcat=None, log: bool = True, hardware: str = "sim", lcm_url=None, lcm_wait_s: float = 10.0,
                      **overrides) -> ClosedLoop:
    """Build station (plant, stops, sensor) -> H-inf KF -> controller -> station, with the
    reference source, loggers and, with ``meshcat``, a MeshcatVisualizer.

    Args:
        scenario: a :class:`~scara_drake.sim.scenario.Scenario`, a packaged scenario name
            (``"setpoint3"``), ``"FILE.yaml[:NAME]"``, or None (``Scenario()``).
        controller: None (the scenario's registry name), a registry name, or a controller
            System instance with ports x_hat, x_ref ([q; v]), a_ref -> u, and optionally V
            (its Lyapunov function, logged and drawn when present; built on ``loop.model``,
            e.g. ``registry.create("pd", model, Ts)`` or a user's LeafSystem). The run
            records what ran (:func:`record_controller`): an instance the registry created is
            its registry name (with the name's estimator and shaped start); any other is
            ``unrecorded`` and gets the filter of what it reads (parameters for an input
            ``theta_hat``, forces for ``d_hat``, else the paper's 8-state filter).
        reference: overrides ``scenario.reference``: a name, a CSV path, a
            :class:`~scara_drake.robot.reference.Trajectory` (used as given: e.g. a plan of
            :func:`~scara_drake.sim.loop_reference.plan_task`) or a Drake ``PiecewisePolynomial``
            of the four joint positions. A task-space reference is planned before any system
            is added, once per task and robot in a process.
        reference_source: a System with output ports ``x_ref`` (8) and ``a_ref`` (4) to use
            instead of a ReferenceSource (e.g. the live
            :class:`~scara_drake.sim.teleop_reference.TeleopReference`); the reference
            then only gives the default initial state and ``ClosedLoop.trajectory``.
        log: log x, x_hat, x_ref, u, V at Ts (``loop.loggers``: one VectorLogSink, ``"all"``,
            and a :class:`SeriesLogger` per series).
        hardware: ``"sim"`` (the simulated station) or ``"lcm"``: the station is replaced by a
            :class:`~scara_drake.sim.lcm_interface.ScaraLcmInterface` with the same ports, talking
            to a robot's driver on ``lcm_url`` (a URL, default
            :data:`~scara_drake.sim.lcm_interface.DEFAULT_URL`, or a DrakeLcm); the build waits up
            to ``lcm_wait_s`` for the driver's first status and starts from the positions it
            measures (unless the scenario gives ``initial_q``).
        overrides: Scenario fields to replace (``noise_std=0``, ``duration_s=2``...).
    """
    scenario = resolve_scenario(Scenario() if scenario is None else scenario)
    if isinstance(controller, str):
        overrides["controller"] = controller
        controller = None
    if isinstance(reference, str):  # a name or a CSV file: the scenario records it
        overrides["reference"] = reference
        reference = None
    if overrides:
        scenario = scenario.replace(**overrides).validate()
    nominal = ScaraParameters.from_urdf(scenario.robot.urdf)
    unrecorded = ""
    if controller is not None:  # the record says which controller ran (record_controller)
        _check_controller(controller)
        scenario, unrecorded = record_controller(scenario, controller, nominal)
    # the scenario the run records says what the filter estimated, whatever the defaults become;
    # an instance the registry did not make gets the filter of what it reads, and no shaped
    # start unless the scenario asks
    custom = controller if unrecorded else None
    scenario = scenario.replace(estimator=scenario.estimator.replace(
        **{key: estimator_setting(scenario, key, custom) for key in ESTIMATOR_DEFAULTS}),
        start_wn=start_wn(scenario) if custom is None or scenario.start_wn is not None else 0.0)
    model = ScaraModel(nominal)
    trajectory = reference_trajectory(scenario.reference if reference is None else reference, scenario)
    trajectory.check_limits(nominal)
    x0 = initial_state(scenario, trajectory)

    builder = DiagramBuilder()
    if hardware == "lcm":
        if meshcat is not None:
            raise ScenarioError("meshcat: draws the simulated station only, not hardware='lcm'")
        from scara_drake.sim.lcm_interface import add_lcm_interface

        station, x0, scenario = add_lcm_interface(
            builder, scenario, x0, lcm=None if isinstance(lcm_url, str | None) else lcm_url,
            lcm_url=lcm_url if isinstance(lcm_url, str) else None, nominal_params=nominal, wait_s=lcm_wait_s)
    elif hardware == "sim":
        station = add_scara_station(builder, scenario, q0=x0[0::2], meshcat=meshcat, nominal_params=nominal)
    else:
        raise ScenarioError(f"hardware {hardware!r}: 'sim' (the simulated station) or 'lcm' (a robot's driver)")
    if scenario.estimator.kind == "true-state" and hardware != "sim":
        raise ScenarioError("estimator.kind true-state needs the simulated station's true state, not hardware='lcm'")
    estimator = None if scenario.estimator.kind == "true-state" else builder.AddSystem(
        make_estimator(scenario, model, x0))
    if controller is None:
        controller = registry.create(scenario.controller, model, scenario.Ts, scenario.controller_options)
        _check_controller(controller)
    builder.AddSystem(controller)
    source = builder.AddSystem(reference_source if reference_source is not None
                               else ReferenceSource(trajectory, scenario.Ts))
    logged_reference = source
    if scenario.start_wn > 0 and reference_source is None:
        # the controller is handed the start along the free response at start_wn; the loggers
        # keep the true reference (the shaped start counts in the error)
        x_start = trajectory.state(0.0)
        offset = x0 - np.asarray(x_start, float)
        if np.any(offset != 0.0):
            source = builder.AddSystem(StartShaping(offset[0::2], offset[1::2], scenario.start_wn, scenario.Ts))
            builder.Connect(logged_reference.GetOutputPort("reference"), source.GetInputPort("reference"))
    if estimator is None:  # the controller reads the true state
        estimate = {"x_hat": station.GetOutputPort("x")}
        builder.Connect(estimate["x_hat"], controller.GetInputPort("x_hat"))
        builder.Connect(source.GetOutputPort("x_ref"), controller.GetInputPort("x_ref"))
        builder.Connect(source.GetOutputPort("a_ref"), controller.GetInputPort("a_ref"))
        builder.Connect(controller.GetOutputPort("u"), station.GetInputPort("u"))
    else:
        estimate = connect_loop(builder, station, estimator, controller, source)

    loggers = {}
    if log:
        ports = {"x": station.GetOutputPort("x"), "x_hat": estimate["x_hat"],
                 "x_ref": logged_reference.GetOutputPort("x_ref"),
                 "u": controller.GetOutputPort("u")}
        if controller.HasOutputPort("V") and controller.GetOutputPort("V").size() == 1:
            ports["V"] = controller.GetOutputPort("V")
        loggers = add_loggers(builder, scenario.Ts, ports)
    diagram = builder.Build()
    diagram.set_name(f"scara_closed_loop_{controller.get_name() if unrecorded else scenario.controller}")
    return ClosedLoop(diagram=diagram, scenario=scenario, station=station, controller=controller,
                      estimator=estimator, reference_source=logged_reference, trajectory=trajectory, model=model, x0=x0,
                      loggers=loggers, meshcat=meshcat, unrecorded=unrecorded)
