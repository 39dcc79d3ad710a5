"""Scenarios: everything that determines one closed-loop run, in one typed configuration.

A :class:`Scenario` is read and written with Drake's own YAML
(``pydrake.common.yaml.yaml_load_typed`` / ``yaml_dump_typed``) and holds Drake's
``SimulatorConfig``, as RussTedrake/manipulation's ``Scenario`` and Drake's
``examples/hardware_sim`` do. ``simulate``, ``reproduce``, ``montecarlo``, the CLI and
scripts all take one, so each setting is spelled once, with one default::

    reference: setpoint3            # a setpoint name or a CSV file (t,q1,q2,q3,q4)
    duration_s: 5.0
    controller: hinf                # a registry name (scara-drake simulate --help)
    controller_options: {rho: 4.0}
    noise_std: 1.0e-5
    robot: {payload_kg: 2.0, scale: {m2: 1.6}}

A file may hold several named scenarios (``load_scenario(filename, scenario_name=...)``,
or ``FILE.yaml:NAME`` on the command line); the packaged ones are in
``scara_drake/data/scenarios.yaml`` (``scara-drake scenarios`` lists them).

Paths: a relative path in a scenario *file* (``reference: ref.csv``, ``robot.urdf``,
``reference.waypoints_file``) is relative to that file's folder, and :func:`load_scenario`
makes it absolute; one given from Python or on the command line is relative to the working
folder. The ``scenario.yaml`` a run writes names every file by its absolute path.

Scenarios are frozen: change one with :meth:`Scenario.replace`. (Drake's loader assigns
fields one by one, so the classes allow it only while :func:`load_scenario` runs.)
"""

# no "from __future__ import annotations": Drake's YAML loader reads the field types at run time

import copy
import dataclasses
import functools
import math
import stat
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.multibody.parsing import ModelDirective
from pydrake.systems.analysis import GetIntegrationSchemes, SimulatorConfig

from scara_drake.base.errors import ScaraError, ScenarioError
from scara_drake.base.numbers import (
    MAX_CYCLES,
    MAX_DURATION_S,
    MAX_LOG_EVERY,
    MAX_MAGNITUDE,
    MAX_PAYLOAD_KG,
    MAX_SCALE,
    MAX_SEED,
    SCALE_KEYS,
    TS_RANGE,
    is_integer_in,
)
from scara_drake.base.yamlshape import MAX_YAML_BYTES, check_shape, dump_plain, load_tagged, load_yaml, shown
from scara_drake.control import registry
from scara_drake.robot.parameters import ScaraParameters
from scara_drake.sim.faults import parse_faults

_PACKAGED = Path(__file__).resolve().parents[1] / "data" / "scenarios.yaml"

#: what reads the state for the controller (EstimatorConfig.kind)
ESTIMATOR_KINDS = ("hinf-kf", "true-state")
#: what the filter may estimate beside the state (EstimatorConfig.disturbance)
DISTURBANCE_MODELS = ("none", "parameters", "forces", "parameters+forces")
#: the filter's model of the disturbance forces (EstimatorConfig.force_model)
FORCE_MODELS = ("random-walk", "adaptive")
#: how the filter knows the measurement noise (EstimatorConfig.noise)
NOISE_MODES = ("stated", "estimated")
#: the innovation gate's scale (EstimatorConfig.gate_mode)
GATE_MODES = ("fixed", "adaptive")
#: the fields of a scenario that name files (:meth:`Scenario.with_absolute_paths`)
PATH_FIELDS = ("robot.urdf", "reference", "directives")
#: the fields of a ModelDirective that name a file
DIRECTIVE_FILES = ("add_model", "add_directives")

#: Drake's integrators (pydrake.systems.analysis.GetIntegrationSchemes() on 1.51.1)
INTEGRATION_SCHEMES = tuple(GetIntegrationSchemes())
#: the paced rates simulator_config.target_realtime_rate may ask (0: unpaced): a 5 s run at the
#: slowest takes 50 s of wall time
REALTIME_RATE = (0.1, 1000.0)

_THAW = threading.local()


@contextmanager
def _thawed():
    """Let Drake's YAML loader assign the fields of frozen scenario classes."""
    _THAW.depth = getattr(_THAW, "depth", 0) + 1
    try:
        yield
    finally:
        _THAW.depth -= 1


class _Frozen:
    """Frozen after construction, except while :func:`_thawed` (dataclasses.replace works)."""

    def __post_init__(self):
        object.__setattr__(self, "_sealed", True)

    def __setattr__(self, name, value):
        if self.__dict__.get("_sealed") and not getattr(_THAW, "depth", 0):
            raise dataclasses.FrozenInstanceError(f"cannot assign to field {name!r}: use .replace()")
        object.__setattr__(self, name, value)

    def __delattr__(self, name):
        raise dataclasses.FrozenInstanceError(f"cannot delete field {name!r}")

    def replace(self, **changes):
        """A copy with ``changes`` (field names) applied. A dict given for a nested
        configuration (``robot={"payload_kg": 2.0}``) changes only the fields it names."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ScenarioError(f"{type(self).__name__} has no field(s) {', '.join(unknown)}")
        for name, value in changes.items():
            current = getattr(self, name)
            if isinstance(value, dict) and isinstance(current, _Frozen):
                changes[name] = current.replace(**value)
        return dataclasses.replace(self, **changes)


@dataclass(eq=True)
class PayloadEvent(_Frozen):
    """At ``t_s`` the true robot's payload becomes ``payload_kg`` (a pick: more, a place: less),
    written into the plant's context (:class:`scara_drake.sim.perturbations.PayloadSchedule`).

    Attributes:
        t_s: when [s].
        payload_kg: the payload on the tool from then on [kg] (the robot's ``payload_radius_m``).
    """

    t_s: float = 0.0
    payload_kg: float = 0.0


@dataclass(eq=True)
class RobotConfig(_Frozen):
    """The simulated (true) robot; the controllers and the filter keep the nominal model.

    Attributes:
        urdf: the robot's URDF (None: the packaged ``scara_drake/models/scara.urdf``); it is
            also the nominal model the controllers use.
        payload_kg: a payload on the tool, centred on the wrist axis [kg].
        payload_radius_m: its radius as a solid disk (0: a point mass) [m].
        scale: factors on single parameters of the true robot, the keys of
            ``ScaraParameters.scaled`` (``m1``..``m4``, ``I1``..``I4``, ``b1``..``b4``, ``m``, ``b``).
        coulomb: Coulomb friction of the true robot per joint [N m, N m, N, N m], which no
            model of the package contains: -c_i sat(v_i / coulomb_speed), a ramp through v = 0
            (continuous, so the integrator needs no event), the full c_i beyond it.
        coulomb_speed: the ramp's half width [rad/s, m/s].
        payload_events: the payload changes during the run (:class:`PayloadEvent`, in time
            order), e.g. ``[{t_s: 2.5, payload_kg: 2.0}]``: a 2 kg part picked up at 2.5 s.
        actuation_delay_s: the actuators apply the command this late [s] (a multiple of
            Ts / 10); the station's ``u_applied`` is the delayed torque.
    """

    urdf: str | None = None
    payload_kg: float = 0.0
    payload_radius_m: float = 0.0
    scale: dict[str, float] = field(default_factory=dict)
    coulomb: list[float] = field(default_factory=lambda: [0.0] * 4)
    coulomb_speed: float = 0.05
    payload_events: list[PayloadEvent] = field(default_factory=list)
    actuation_delay_s: float = 0.0

    def __post_init__(self):  # from Python: mappings become events, sequences lists (what YAML knows)
        object.__setattr__(self, "payload_events", [PayloadEvent(**e) if isinstance(e, dict) else e
                                                    for e in self.payload_events])
        object.__setattr__(self, "coulomb", _as_list(self.coulomb))
        super().__post_init__()

    @property
    def perturbed(self) -> bool:
        return bool(self.payload_kg or any(v != 1.0 for v in self.scale.values()))


#: the kinds of a scenario's external disturbance (DisturbanceConfig.kind)
DISTURBANCE_KINDS = ("sine", "step", "noise")


@dataclass(eq=True)
class DisturbanceConfig(_Frozen):
    """One external generalized force on the true robot, added to the station's
    ``disturbance`` port [N m, N m, N, N m] (:mod:`scara_drake.sim.perturbations`).

    Attributes:
        kind: ``sine`` (amplitude sin(2 pi frequency_hz t + phase_rad)), ``step`` (amplitude
            from t_s on) or ``noise`` (zero-mean Gaussian of standard deviation ``std``,
            band-limited to ``bandwidth_hz`` by a first-order filter, seeded by the scenario's
            seed).
        joint: 1..4.
        amplitude: of a sine or a step [N m or N].
        frequency_hz, phase_rad: of a sine.
        t_s: the onset of a step [s].
        std, bandwidth_hz: of noise.
    """

    kind: str = "sine"
    joint: int = 1
    amplitude: float = 0.0
    frequency_hz: float = 1.0
    phase_rad: float = 0.0
    t_s: float = 0.0
    std: float = 0.0
    bandwidth_hz: float = 10.0


@dataclass(eq=True)
class SensorConfig(_Frozen):
    """The position sensor's errors beside its noise (``noise_std``).

    Attributes:
        bias: a constant offset per joint [rad, rad, m, rad]: no filter can see it from the
            positions alone, so the tracking error equals it.
        resolution: the encoder's quantization step per joint (0: none) [rad, rad, m, rad].
    """

    bias: list[float] = field(default_factory=lambda: [0.0] * 4)
    resolution: list[float] = field(default_factory=lambda: [0.0] * 4)

    def __post_init__(self):
        object.__setattr__(self, "bias", _as_list(self.bias))
        object.__setattr__(self, "resolution", _as_list(self.resolution))
        super().__post_init__()


def _as_list(values):
    """A tuple or a numpy array given from Python as the list of floats YAML knows (anything
    else unchanged, for the validation to name)."""
    if isinstance(values, tuple) or hasattr(values, "tolist"):
        return [float(v) for v in values]
    return values


@dataclass(eq=True)
class EstimatorConfig(_Frozen):
    """The H-infinity Kalman filter (eq. 103-104) that estimates the state from y.

    Attributes:
        kind: ``hinf-kf`` (the filter) or ``true-state``: the controller reads the true state
            (no filter; a benchmark of controllers apart from their estimator, e.g. the
            ``drake-idc`` anchor); None: the controller's default (the registry).
        disturbance: what the filter estimates beside the state: ``none`` (the paper's
            8-state filter), ``parameters`` (p1..p5, b1..b4 through the regressor: masses,
            payload, friction), ``forces`` (generalized disturbance forces, random walks) or
            ``parameters+forces``; None: the controller's default (the registry: ``hinf``
            estimates the parameters, the others none).
        theta: the H-infinity parameter theta of eq. (103) (0: the standard Kalman filter).
        R: measurement noise variance [rad^2, m^2] (None: noise_std^2, at least 1e-10).
        gate: innovation gate in standard deviations of the innovation.
        resync_after: a channel gated this many samples in a row is accepted again.
        payload_prior_kg: the prior standard deviation of an unknown payload on the tool [kg]:
            the parameter estimate's prior covariance gains payload_prior_kg^2 v v^T along
            v = d theta / d m_payload, so that the gravity the quill feels moves the masses
            the arms carry with it (``parameters`` only; 0: independent priors).
        force_model: the forces' model (``forces`` only): ``random-walk`` (a fixed intensity)
            or ``adaptive`` (an integrated random walk whose intensity follows the
            innovations: quiet on the nominal robot, fast when a force appears); None: the
            controller's default (the registry).
        noise: ``stated`` (R is the noise variance) or ``estimated`` (online, from the
            measurements' third differences; R is only its prior); None: the controller's
            default.
        parameter_prior: the parameters' prior standard deviation, relative to their nominal
            values (``parameters`` only).
        parameter_walk: their random walk per step, relative to their spread.
        significance: the garrote of the parameters the controller is given, in standard
            deviations of their estimate (0: the estimate itself).
        gate_mode: ``fixed`` (the gate is ``gate`` standard deviations of S) or ``adaptive``
            (of S plus the innovation power S does not explain: a disturbance that grows
            sample by sample widens the gate, a spike does not); None: the controller's default.
    """

    kind: str | None = None
    disturbance: str | None = None
    theta: float = 0.01
    R: float | None = None
    gate: float = 10.0
    resync_after: int = 5
    payload_prior_kg: float = 0.0
    force_model: str | None = None
    noise: str | None = None
    gate_mode: str | None = None
    parameter_prior: float = 0.2
    parameter_walk: float = 3e-4
    significance: float = 3.0


@dataclass(eq=True)
class TaskReference(_Frozen):
    """A tool path in Cartesian space, turned into a joint reference by the closed-form IK
    and Drake's Toppra within ``margin`` x the URDF's velocity and effort limits
    (:mod:`scara_drake.planning.task_space`). In YAML: ``reference: {waypoints_file: path.csv}``, or
    ``reference: {}`` for the standard cycle.

    Attributes:
        waypoints_file: a CSV of tool waypoints with header ``x,y,z,yaw`` (m, rad; optional
            columns ``move`` = linear|joint and ``dwell_s``); None: the standard SCARA cycle
            (up ``height_m``, across ``distance_m``, down, a ``dwell_s`` hold, and back).
        distance_m, height_m, dwell_s: the standard cycle's stroke, lift and place dwell.
        margin: the fraction of the velocity and effort limits the plan may use (the rest is
            the feedback's headroom).
        payload_kg: the payload declared to the planner (None: the robot's ``payload_kg``).
        elbow: the arm's branch for the whole path: auto, up or down.
        cycles: drive the (closed) path this many times in a row; cycle.json reports each
            cycle (the first carries the estimator's learning of an unknown payload).
    """

    waypoints_file: str | None = None
    distance_m: float = 0.305
    height_m: float = 0.025
    dwell_s: float = 0.05
    margin: float = 0.8
    payload_kg: float | None = None
    elbow: str = "auto"
    cycles: int = 1

    @property
    def name(self) -> str:
        return Path(self.waypoints_file).stem if self.waypoints_file else "standard_cycle"


def _default_simulator_config() -> SimulatorConfig:
    # RK3 with error control (docs/DEVELOPERS.md "Integration": within 1e-8 rad of the
    # fixed-step RK3 at 0.5 ms over the eight setpoint tests, ~1.4x faster). The torque is
    # constant between samples, so a step never crosses a discontinuity and the sampling
    # events end the steps; the cap is above Ts because a cap equal to Ts lands every third
    # step one rounding error short of the sample, and a near-zero step follows.
    return SimulatorConfig(integration_scheme="runge_kutta3", max_step_size=1.5e-3, accuracy=1e-6,
                           use_error_control=True, publish_every_time_step=False)


@dataclass(eq=True)
class Scenario(_Frozen):
    """One closed-loop run: reference, controller, estimator, sensor, robot and integrator.

    Files (the reference CSV, ``robot.urdf``, ``reference.waypoints_file``): a relative path
    read from a scenario file is relative to the file's folder (:func:`load_scenario` makes it
    absolute); one given from Python or a command line, to the working folder. A run's
    ``scenario.yaml`` names them by absolute paths (:meth:`with_absolute_paths`).

    Attributes:
        description: one line, for listings.
        reference: a packaged setpoint test (``setpoint1`` .. ``setpoint8``), a CSV file
            with header ``t,q1,q2,q3,q4`` (s; rad, rad, m, rad), or a :class:`TaskReference`
            (a mapping: tool waypoints or the standard cycle, planned in task space).
        duration_s: seconds to simulate (None: the reference's own duration, else 10 s).
        controller: a registry name (:mod:`scara_drake.control.registry`). The scenario.yaml of a run
            with a controller System instance the registry did not create says
            ``unrecorded`` (with comment lines saying why), which is refused: nothing records
            how to build that controller.
        controller_options: keyword arguments of the controller (they update the registry
            entry's defaults), e.g. ``{rho: 4.0}``.
        estimator: the H-infinity Kalman filter.
        noise_std: standard deviation of the position measurement noise [rad or m].
        seed: noise seed; sample k of the noise is a pure function of (seed, k).
        Ts: sampling period of sensor, filter and controller [s].
        log_every: keep every n-th sample in the results (1: all; 10 makes a 1 h run fit in
            ~90 MB); the metrics are computed on the kept samples, the counters on every period,
            and the attenuation of eq. (100), which needs every sample, only at 1.
        faults: injected faults (:mod:`scara_drake.sim.faults`), e.g. ``sensor-nan:joint=2:t=3``.
        robot: the simulated robot (payload, perturbed parameters, Coulomb friction, payload
            events, actuation delay, URDF).
        directives: Drake model directives (``pydrake.multibody.parsing.ModelDirective``, in
            Drake's YAML: ``add_model: {name, file}``, ``add_weld: {parent, child, X_PC}``,
            ``add_frame``...) of other models in the robot's world, a table, a fixture or a
            payload, processed into the station's plant before it is finalized
            (:func:`scara_drake.robot.plant.add_directives`); the SCARA is the model ``scara``
            (its tool: ``scara::tool``). A ``file`` is a ``package://`` URI (Drake's
            packages, ``package://scara_drake/...``), a ``file://`` URI or a path (relative
            to the scenario file). Its models are the simulated world's: the controllers and
            the filter keep the nominal SCARA, so a body welded to the tool is a payload they
            do not know. Weld them (or expect their states on the station's
            ``<model>_state`` ports: ``x`` is the SCARA's alone).
        disturbance: external generalized forces on the true robot (:class:`DisturbanceConfig`),
            added to the station's ``disturbance`` port.
        sensor: the sensor's bias and resolution (:class:`SensorConfig`).
        initial_q: initial joint positions, at rest (None: the reference's own start).
        start_wn: the offset between the robot's start and the reference's is handed to the
            controller as the free response of a critically damped pair at this bandwidth
            [rad/s], so a stiff loop starts as gently as a 10 rad/s one and keeps its
            stiffness for what comes later (0: none; None: the controller's default, the
            registry's).
        joint_limits: enforce the URDF's joint limits on a continuous plant.
        plant_time_step: > 0 makes the plant a discrete MultibodyPlant (SAP) instead.
        simulator_config: Drake's integrator settings (default RK3, error-controlled to
            1e-6, steps up to 1.5 ms: the samples end them at Ts = 1 ms).
    """

    description: str = ""
    reference: TaskReference | str = "setpoint1"
    duration_s: float | None = None
    controller: str = "hinf"
    controller_options: dict[str, list[float] | float | bool | int | str] = field(default_factory=dict)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    noise_std: float = 1e-5
    seed: int = 0
    Ts: float = 1e-3
    log_every: int = 1
    faults: list[str] = field(default_factory=list)
    robot: RobotConfig = field(default_factory=RobotConfig)
    directives: list[ModelDirective] = field(default_factory=list)
    disturbance: list[DisturbanceConfig] = field(default_factory=list)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    initial_q: list[float] | None = None
    start_wn: float | None = None
    joint_limits: bool = True
    plant_time_step: float = 0.0
    simulator_config: SimulatorConfig = field(default_factory=_default_simulator_config)

    def __post_init__(self):
        # sequences given from Python (tuples, numpy arrays) become the lists YAML knows
        options = {k: [float(x) for x in v] if isinstance(v, (tuple, list)) or hasattr(v, "tolist") and
                   getattr(v, "ndim", 0) else v for k, v in self.controller_options.items()}
        object.__setattr__(self, "controller_options", options)
        object.__setattr__(self, "disturbance", [DisturbanceConfig(**d) if isinstance(d, dict) else d
                                                 for d in self.disturbance])
        super().__post_init__()

    def __eq__(self, other):
        # by the YAML: Drake's SimulatorConfig binding has no equality of its own
        return isinstance(other, Scenario) and self.to_yaml() == other.to_yaml()

    __hash__ = None

    # ------------------------------------------------------------------ checks
    def validate(self) -> "Scenario":
        """Raise ScenarioError naming the field and the rule for any value that cannot run;
        returns self."""

        def bad(name, value, rule):
            raise ScenarioError(f"scenario field {name} = {value!r}: {rule}")

        if isinstance(self.reference, TaskReference):
            t = self.reference
            for name, value, lo, hi in (("distance_m", t.distance_m, 1e-3, 2.0), ("height_m", t.height_m, 0.0, 1.0),
                                        ("dwell_s", t.dwell_s, 0.0, 3600.0), ("margin", t.margin, 1e-3, 1.0)):
                if not (_finite(value) and lo <= value <= hi) or (name in ("distance_m", "margin") and value <= 0):
                    bad(f"reference.{name}", value, f"must be within [{lo:g}, {hi:g}]")
            if t.payload_kg is not None and not (_finite(t.payload_kg) and 0 <= t.payload_kg <= MAX_PAYLOAD_KG):
                bad("reference.payload_kg", t.payload_kg, f"must be within [0, {MAX_PAYLOAD_KG:g}] kg")
            if t.elbow not in ("auto", "up", "down"):
                bad("reference.elbow", t.elbow, "choose one of auto, up, down")
            if not is_integer_in(t.cycles, 1, MAX_CYCLES):
                bad("reference.cycles", t.cycles, f"must be an integer in [1, {MAX_CYCLES}]")
        elif not isinstance(self.reference, str) or not self.reference.strip():
            bad("reference", self.reference, "a setpoint name (setpoint1..setpoint8), a CSV file or a task mapping")
        if self.duration_s is not None and not (_finite(self.duration_s) and 0 < self.duration_s <= MAX_DURATION_S):
            bad("duration_s", self.duration_s, f"must be > 0 and <= {MAX_DURATION_S:g} s")
        registry.get(self.controller)
        for key, value in self.controller_options.items():  # a YAML file's numbers, as the flags' (numbers.py)
            for v in value if isinstance(value, list) else [value]:
                if isinstance(v, str) and registry.number_text(v) is None:
                    continue  # a word (law: paper); YAML 1.1 reads 1.0e300 (no sign) as a string
                if not isinstance(v, bool) and not (_finite(v) and abs(float(v)) <= MAX_MAGNITUDE):
                    bad(f"controller_options.{key}", value, f"numbers must be finite and within +-{MAX_MAGNITUDE:g}")
        if not (_finite(self.Ts) and TS_RANGE[0] <= self.Ts <= TS_RANGE[1]):
            bad("Ts", self.Ts, f"the sampling period must be within [{TS_RANGE[0]:g}, {TS_RANGE[1]:g}] s")
        if self.duration_s is not None and self.Ts > self.duration_s:
            bad("Ts", self.Ts, f"must not exceed duration_s = {self.duration_s:g} s")
        if not is_integer_in(self.log_every, 1, MAX_LOG_EVERY):
            bad("log_every", self.log_every, f"must be an integer in [1, {MAX_LOG_EVERY}] (keep every n-th sample)")
        if not (_finite(self.noise_std) and 0 <= self.noise_std <= 1.0):
            bad("noise_std", self.noise_std, "must be finite, >= 0 and <= 1 (rad or m)")
        if not is_integer_in(self.seed, 0, MAX_SEED):
            bad("seed", self.seed, f"must be an integer in [0, {MAX_SEED}]")
        e = self.estimator
        if e.kind is not None and e.kind not in ESTIMATOR_KINDS:
            bad("estimator.kind", e.kind, f"choose one of {', '.join(ESTIMATOR_KINDS)}")
        if e.disturbance is not None and e.disturbance not in DISTURBANCE_MODELS:
            bad("estimator.disturbance", e.disturbance, f"choose one of {', '.join(DISTURBANCE_MODELS)}")
        for key, upper in (("parameter_prior", 10.0), ("parameter_walk", 1.0), ("significance", 100.0)):
            value = getattr(e, key)
            if not (_finite(value) and 0 <= value <= upper):
                bad(f"estimator.{key}", value, f"must be within [0, {upper:g}]")
        for key, choices in (("force_model", FORCE_MODELS), ("noise", NOISE_MODES), ("gate_mode", GATE_MODES)):
            value = getattr(e, key)
            if value is not None and value not in choices:
                bad(f"estimator.{key}", value, f"choose one of {', '.join(choices)}")
        if self.start_wn is not None and not (_finite(self.start_wn) and 0 <= self.start_wn <= 1e3):
            bad("start_wn", self.start_wn, "must be within [0, 1000] rad/s (0: no shaping of the start)")
        if not (_finite(e.theta) and e.theta >= 0):
            bad("estimator.theta", e.theta, "must be finite and >= 0")
        if e.R is not None and not (_finite(e.R) and e.R > 0):
            bad("estimator.R", e.R, "the measurement variance must be finite and > 0")
        if not (_finite(e.gate) and e.gate > 0):
            bad("estimator.gate", e.gate, "the innovation gate (standard deviations) must be finite and > 0")
        if not is_integer_in(e.resync_after, 1):
            bad("estimator.resync_after", e.resync_after, "must be an integer >= 1")
        if not (_finite(e.payload_prior_kg) and 0 <= e.payload_prior_kg <= MAX_PAYLOAD_KG):
            bad("estimator.payload_prior_kg", e.payload_prior_kg, f"must be within [0, {MAX_PAYLOAD_KG:g}] kg")
        r = self.robot
        if not (_finite(r.payload_kg) and 0 <= r.payload_kg <= MAX_PAYLOAD_KG):
            bad("robot.payload_kg", r.payload_kg, f"must be within [0, {MAX_PAYLOAD_KG:g}] kg")
        if not (_finite(r.payload_radius_m) and 0 <= r.payload_radius_m <= 1.0):
            bad("robot.payload_radius_m", r.payload_radius_m, "must be within [0, 1] m")
        for key, factor in r.scale.items():
            if key not in SCALE_KEYS:
                bad(f"robot.scale.{key}", factor, f"unknown parameter; scale one of {', '.join(SCALE_KEYS)} "
                    "(geometry and gravity are the URDF's)")
            if not (_finite(factor) and 0 < factor <= MAX_SCALE):
                bad(f"robot.scale.{key}", factor, f"the factor must be > 0 and <= {MAX_SCALE:g}")
        self._validate_perturbations(bad)
        if self.initial_q is not None and (len(self.initial_q) != 4 or not all(map(_finite, self.initial_q))
                                           or max(abs(float(q)) for q in self.initial_q) > 1e3):
            bad("initial_q", self.initial_q, "four finite joint positions (rad, rad, m, rad), each within +-1000")
        if not (_finite(self.plant_time_step) and 0 <= self.plant_time_step <= TS_RANGE[1]):
            bad("plant_time_step", self.plant_time_step, f"must be >= 0 (0 = continuous) and <= {TS_RANGE[1]:g} s")
        c = self.simulator_config
        if not (_finite(c.max_step_size) and 0 < c.max_step_size <= TS_RANGE[1]):
            bad("simulator_config.max_step_size", c.max_step_size, f"must be > 0 and <= {TS_RANGE[1]:g} s")
        if not (_finite(c.accuracy) and c.accuracy > 0):
            bad("simulator_config.accuracy", c.accuracy, "must be finite and > 0")
        _check_simulator_config(c, bad)
        parse_faults(self.faults)
        kinds = [f.name for f in ModelDirective.__fields__]
        for i, directive in enumerate(self.directives):
            if not isinstance(directive, ModelDirective):
                bad(f"directives[{i}]", directive, f"a Drake model directive: a mapping of one of {', '.join(kinds)}")
            given = [k for k in kinds if getattr(directive, k) is not None]
            if len(given) != 1:
                bad(f"directives[{i}]", ", ".join(given) or "(nothing)",
                    f"each entry is one directive: one of {', '.join(kinds)}")
            entry = getattr(directive, given[0])
            if given[0] in DIRECTIVE_FILES and not entry.file:
                bad(f"directives[{i}].{given[0]}.file", entry.file,
                    "name the model's file (package://, file:// or a path)")
        return self

    def _validate_perturbations(self, bad) -> None:
        """The fields that perturb the true robot beyond its parameters (issue #22)."""
        r = self.robot

        def four(name, values, lo, hi, unit):
            if not isinstance(values, list) or len(values) != 4 or not all(
                    _finite(v) and lo <= float(v) <= hi for v in values):
                bad(name, values, f"four finite values within [{lo:g}, {hi:g}] {unit}, one per joint")

        four("robot.coulomb", r.coulomb, 0.0, 1e4, "[N m, N m, N, N m]")
        if not (_finite(r.coulomb_speed) and 1e-4 <= r.coulomb_speed <= 10.0):
            bad("robot.coulomb_speed", r.coulomb_speed, "the ramp's half width must be within [1e-4, 10] rad/s or m/s")
        last = -1.0
        for i, event in enumerate(r.payload_events):
            name = f"robot.payload_events[{i}]"
            if not isinstance(event, PayloadEvent):
                bad(name, event, "a mapping {t_s: seconds, payload_kg: kg}")
            if not (_finite(event.t_s) and 0 <= event.t_s <= MAX_DURATION_S):
                bad(f"{name}.t_s", event.t_s, f"must be within [0, {MAX_DURATION_S:g}] s")
            if not event.t_s > last:
                bad(f"{name}.t_s", event.t_s, "payload events must be in strictly increasing time order")
            last = event.t_s
            if not (_finite(event.payload_kg) and 0 <= event.payload_kg <= MAX_PAYLOAD_KG):
                bad(f"{name}.payload_kg", event.payload_kg, f"must be within [0, {MAX_PAYLOAD_KG:g}] kg")
        if not (_finite(r.actuation_delay_s) and 0 <= r.actuation_delay_s <= 1.0):
            bad("robot.actuation_delay_s", r.actuation_delay_s, "must be within [0, 1] s")
        if r.actuation_delay_s > 0 and delay_steps(r.actuation_delay_s, self.Ts) is None:
            bad("robot.actuation_delay_s", r.actuation_delay_s, f"must be a multiple of Ts / 10 = {self.Ts / 10:g} s")
        for i, d in enumerate(self.disturbance):
            name = f"disturbance[{i}]"
            if not isinstance(d, DisturbanceConfig):
                bad(name, d, "a mapping {kind: sine|step|noise, joint: 1..4, ...}")
            if d.kind not in DISTURBANCE_KINDS:
                bad(f"{name}.kind", d.kind, f"choose one of {', '.join(DISTURBANCE_KINDS)}")
            if not is_integer_in(d.joint, 1, 4):
                bad(f"{name}.joint", d.joint, "must be an integer in [1, 4]")
            for key, lo, hi, unit in (("amplitude", -1e4, 1e4, "N m or N"), ("frequency_hz", 0.0, 1e3, "Hz"),
                                      ("phase_rad", -1e3, 1e3, "rad"), ("t_s", 0.0, MAX_DURATION_S, "s"),
                                      ("std", 0.0, 1e4, "N m or N"), ("bandwidth_hz", 0.0, 0.5 / self.Ts, "Hz")):
                value = getattr(d, key)
                if not (_finite(value) and lo <= value <= hi) or (key in ("frequency_hz", "bandwidth_hz")
                                                                    and value <= 0):
                    opening = "(" if key in ("frequency_hz", "bandwidth_hz") else "["
                    bad(f"{name}.{key}", value, f"must be within {opening}{lo:g}, {hi:g}] {unit}")
        s = self.sensor
        four("sensor.bias", s.bias, -1.0, 1.0, "[rad, rad, m, rad]")
        four("sensor.resolution", s.resolution, 0.0, 0.1, "[rad, rad, m, rad]")

    # ------------------------------------------------------------------ derived values
    @property
    def reference_name(self) -> str:
        """The reference as a name: the setpoint or CSV file, or the task path's name."""
        return self.reference.name if isinstance(self.reference, TaskReference) else self.reference

    def true_params(self, nominal=None):
        """The simulated robot's :class:`~scara_drake.robot.parameters.ScaraParameters`: the URDF's
        (or ``nominal``), scaled by ``robot.scale``, with ``robot.payload_kg``."""
        params = nominal if nominal is not None else ScaraParameters.from_urdf(self.robot.urdf)
        try:
            if self.robot.scale:
                params = params.scaled(**self.robot.scale)
            if self.robot.payload_kg or self.robot.payload_radius_m:
                params = params.with_payload(self.robot.payload_kg, self.robot.payload_radius_m)
        except ScaraError as err:
            raise ScenarioError(f"scenario field robot: {err}") from None
        return params

    def with_absolute_paths(self, base=None, fields=PATH_FIELDS) -> "Scenario":
        """This scenario with the files it names (``fields`` of :data:`PATH_FIELDS`) by their
        absolute, resolved paths, a relative one taken from the folder ``base`` (default: the
        working folder). A reference that names no file (``setpoint3``) and the packaged URDF
        (None) stay as they are."""
        base = Path.cwd() if base is None else Path(base)
        changes = {}
        if "robot.urdf" in fields and isinstance(self.robot.urdf, str) and self.robot.urdf:
            changes["robot"] = self.robot.replace(urdf=absolute_path(self.robot.urdf, base))
        reference = self.reference
        if "reference" in fields:
            if isinstance(reference, TaskReference) and isinstance(reference.waypoints_file, str) \
                    and reference.waypoints_file:
                changes["reference"] = reference.replace(waypoints_file=absolute_path(reference.waypoints_file, base))
            elif isinstance(reference, str) and names_a_file(reference, base):
                changes["reference"] = absolute_path(reference, base)
        if "directives" in fields and any(_plain_path(getattr(d, k)) for d in self.directives
                                          for k in DIRECTIVE_FILES):
            directives = []
            for directive in self.directives:
                directive = copy.deepcopy(directive)
                for key in DIRECTIVE_FILES:
                    entry = getattr(directive, key)
                    if _plain_path(entry):
                        entry.file = absolute_path(entry.file, base)
                directives.append(directive)
            changes["directives"] = directives
        return self.replace(**changes) if changes else self

    def to_yaml(self) -> str:
        """The scenario as Drake YAML (what :func:`load_scenario` reads back)."""
        return yaml_dump_typed(self)

    def to_dict(self) -> dict:
        """The scenario as plain data (the YAML, parsed; a directive's tagged rotation is a
        :class:`~scara_drake.base.yamlshape.Tagged` mapping)."""
        return load_tagged(self.to_yaml()) or {}

    def to_plain_yaml(self) -> str:
        """The scenario as plain YAML, what a user would write (``reference: setpoint3``, no
        ``!!str``): :func:`load_scenario` reads it back to the same scenario. The one tag
        left is Drake's own in a model directive's rotation (``!Rpy {deg: [...]}``), which its
        schema needs."""
        return dump_plain(self.to_dict())


def _check_simulator_config(c, bad) -> None:
    """The SimulatorConfig values Drake takes silently or fails on mid-run (issue #27)."""
    if not 1e-12 <= c.accuracy <= 1.0:
        bad("simulator_config.accuracy", c.accuracy, "must be within [1e-12, 1] (finer cannot be met in "
            "double precision: the integrator gives up mid-run)")
    if c.integration_scheme not in INTEGRATION_SCHEMES:
        bad("simulator_config.integration_scheme", c.integration_scheme,
            f"choose one of {', '.join(INTEGRATION_SCHEMES)}")
    rate = c.target_realtime_rate
    if not (_finite(rate) and (rate == 0 or REALTIME_RATE[0] <= rate <= REALTIME_RATE[1])):
        bad("simulator_config.target_realtime_rate", rate,
            f"must be 0 (as fast as possible) or within [{REALTIME_RATE[0]:g}, {REALTIME_RATE[1]:g}] x real time")
    if not (_finite(c.start_time) and c.start_time == 0):
        bad("simulator_config.start_time", c.start_time, "must be 0 (a run starts at t = 0)")


def absolute_path(text: str, base: Path) -> str:
    """``text`` as an absolute, resolved path, a relative one taken from the folder ``base``."""
    path = Path(text)
    return str((path if path.is_absolute() else Path(base) / path).resolve())


def _plain_path(entry) -> bool:
    """A directive's add_model / add_directives names its file by a path (not a URI)."""
    return entry is not None and isinstance(entry.file, str) and bool(entry.file) and "://" not in entry.file


def names_a_file(reference: str, base: Path) -> bool:
    """A reference string names a CSV file, as :func:`scara_drake.robot.reference.resolve` decides
    (a ``.csv`` name, or an existing file), looked up from the folder ``base``."""
    return reference.lower().endswith(".csv") or (Path(base) / reference).is_file()


def delay_steps(delay_s: float, Ts: float):
    """(update period, steps) of a delay line for ``delay_s``: the period Ts / k for the
    smallest k in 1..10 that makes the delay a whole number of periods; None if none does."""
    for k in range(1, 11):
        steps = delay_s / (Ts / k)
        if abs(steps - round(steps)) <= 1e-9 * max(1.0, steps):
            return Ts / k, int(round(steps))
    return None


def _finite(value) -> bool:
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError, OverflowError):
        return False


# ---------------------------------------------------------------------- loading
def _read(filename) -> str:
    """The text of a scenario file: a regular file (a pipe or a device would block or never
    end) of at most :data:`~scara_drake.base.yamlshape.MAX_YAML_BYTES`, UTF-8."""
    path = Path(filename)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise ScenarioError(f"scenario file not found: {path}") from None
    except OSError as err:
        raise ScenarioError(f"scenario file {path}: {err.strerror or err}") from None
    if not stat.S_ISREG(info.st_mode):
        kind = "a directory" if stat.S_ISDIR(info.st_mode) else "not a regular file (a pipe, a device or a socket)"
        raise ScenarioError(f"scenario file {path} is {kind}")
    if info.st_size > MAX_YAML_BYTES:
        raise ScenarioError(f"scenario file {path}: {info.st_size} bytes, more than the {MAX_YAML_BYTES} bytes "
                            "a scenario file may have")
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_YAML_BYTES + 1)
    except OSError as err:
        raise ScenarioError(f"scenario file {path}: {err.strerror or err}") from None
    if len(data) > MAX_YAML_BYTES:
        raise ScenarioError(f"scenario file {path}: more than the {MAX_YAML_BYTES} bytes a scenario file may have")
    try:
        return data.decode("utf-8-sig")  # a spreadsheet's BOM is not an error
    except UnicodeDecodeError as err:
        raise ScenarioError(f"scenario file {path} is not UTF-8 text: {err.reason}") from None


def _check_types(doc, schema, prefix: str = "", where: str = "scenario") -> None:
    """Name the field of a value of the wrong shape (Drake's loader does not say which):
    :func:`scara_drake.base.yamlshape.check_shape` on the annotations of ``schema``."""
    check_shape(doc, schema, where, prefix.rstrip("."))


def _parse(text, where: str):
    """The YAML data of a scenario text (bounded, duplicate keys refused: yamlshape.load_yaml)."""
    return load_yaml(text, where)


def scenario_names_in(text: str, where: str = "scenario") -> list[str] | None:
    """The named scenarios of a YAML document holding several (None: it is one scenario)."""
    return _names_in(_parse(text, where), where)


def _names_in(doc, where: str) -> list[str] | None:
    if doc is None:
        return None
    if not isinstance(doc, dict):
        raise ScenarioError(f"{where}: a scenario is a YAML mapping, got {type(doc).__name__}")
    fields = {f.name for f in dataclasses.fields(Scenario)}
    if set(doc) <= fields:
        return None
    # named scenarios: every value a mapping, or some values mappings and no key a scenario
    # field (an entry that is not a mapping is then that entry's error, not the file's)
    mappings = [isinstance(v, dict) for v in doc.values()]
    if all(mappings) or (any(mappings) and not set(doc) & fields):
        names = list(doc)
        for name in names:
            if not isinstance(name, str):
                raise ScenarioError(f"{where}: a scenario's name must be a string, not {shown(name)}")
        return names
    unknown = sorted(str(k) for k in set(doc) - fields)
    raise ScenarioError(f"{where}: unknown scenario field(s) {', '.join(shown(k)[1:-1] for k in unknown)}")


def load_scenario(filename=None, data: str | None = None, scenario_name: str | None = None,
                  defaults: Scenario | None = None) -> Scenario:
    """A validated :class:`Scenario` from a YAML file or string.

    ``scenario_name`` picks one scenario of a file that holds several (a mapping of names to
    scenarios); a file of one scenario needs none. Fields not given keep ``defaults``
    (default: ``Scenario()``). Raises ScenarioError naming the file, the field and the rule.
    The text is parsed within caps and its shape checked against the dataclasses first
    (:mod:`scara_drake.base.yamlshape`), so Drake's loader only ever sees a document it accepts.
    """
    if filename is not None and data is not None:
        raise ScenarioError("load_scenario: give filename or data, not both")
    if data is not None and not isinstance(data, str):
        raise ScenarioError(f"load_scenario: data must be YAML text (a str), got {type(data).__name__} {shown(data)}")
    if scenario_name is not None and not isinstance(scenario_name, str):
        raise ScenarioError(f"load_scenario: scenario_name must be a str, got {shown(scenario_name)}")
    if defaults is not None and not isinstance(defaults, Scenario):
        raise ScenarioError(f"load_scenario: defaults must be a Scenario, got {type(defaults).__name__}")
    if filename is not None and scenario_name is None and defaults is None and not Path(str(filename)).is_file():
        text = str(filename)
        head, sep, tail = text.rpartition(":")
        if (sep and Path(head).suffix.lower() in (".yaml", ".yml")) or (
                Path(text).suffix.lower() not in (".yaml", ".yml") and text in packaged_scenarios()):
            return resolve_scenario(text)
    where = f"scenario file {filename}" if filename is not None else "scenario"
    text = _read(filename) if filename is not None else (data or "")
    doc = _parse(text, where)
    names = _names_in(doc, where)
    if scenario_name is not None and names is None:
        raise ScenarioError(f"{where} holds one unnamed scenario, not {scenario_name!r}")
    if scenario_name is None and names is not None:
        if len(names) != 1:
            raise ScenarioError(f"{where} holds {len(names)} scenarios ({', '.join(names)}): choose one "
                                "with FILE.yaml:NAME")
        scenario_name = names[0]
    if scenario_name is not None and scenario_name not in names:
        raise ScenarioError(f"{where} has no scenario {scenario_name!r}; it holds {', '.join(names)}")
    body = (doc or {})[scenario_name] if scenario_name is not None else (doc or {})
    shape_where = "scenario" if scenario_name is None and filename is None else (
        where + (f":{scenario_name}" if scenario_name else ""))
    _check_types(body, Scenario, where=shape_where)
    base = defaults if defaults is not None else Scenario()
    try:
        with _thawed():
            scenario = yaml_load_typed(schema=Scenario, data=text or "{}", child_name=scenario_name,
                                       defaults=base)
    except (RuntimeError, ValueError, TypeError) as err:
        message = str(err).strip().splitlines()[0][:300] if str(err).strip() else type(err).__name__
        raise ScenarioError(f"{where}" + (f":{scenario_name}" if scenario_name else "") + f": {message}") from None
    if filename is not None:  # the file's relative paths are relative to its folder, not the working one
        fields = [name for name in PATH_FIELDS if _sets(body, name)]
        scenario = scenario.with_absolute_paths(Path(filename).absolute().parent, fields)
    return scenario.validate()


def _sets(body, name: str) -> bool:
    """The scenario document ``body`` gives the dotted field ``name``."""
    for key in name.split("."):
        if not isinstance(body, dict) or key not in body:
            return False
        body = body[key]
    return True


@functools.lru_cache(maxsize=1)
def _packaged() -> dict:
    text = _read(_PACKAGED)
    return {name: load_scenario(data=yaml.safe_dump({name: doc}), scenario_name=name)
            for name, doc in yaml.safe_load(text).items()}


def packaged_scenarios() -> dict[str, Scenario]:
    """The scenarios shipped with the package (name -> Scenario), in file order; read once per
    process (scenarios are frozen, so they are shared)."""
    return dict(_packaged())


def resolve_scenario(spec) -> Scenario:
    """A Scenario from a Scenario, a packaged name (``setpoint3``), ``FILE.yaml`` or
    ``FILE.yaml:NAME``."""
    if isinstance(spec, Scenario):
        return spec.validate()
    text = str(spec)
    path, sep, name = text.rpartition(":")
    if sep and Path(path).suffix.lower() in (".yaml", ".yml"):
        return load_scenario(filename=path, scenario_name=name)
    if Path(text).suffix.lower() in (".yaml", ".yml"):
        return load_scenario(filename=text)
    packaged = packaged_scenarios()
    if text in packaged:
        return packaged[text]
    raise ScenarioError(f"unknown scenario {text!r}: not a packaged scenario ({', '.join(packaged)}) "
                        "nor a YAML file")
