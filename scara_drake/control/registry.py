"""The controller registry: one name -> one controller, the same everywhere.

``simulate``, ``reproduce``, ``montecarlo``, ``meshcat``, ``bench`` and ``diagrams`` all look
controllers up here, so a name means the same thing in every command, script and table.
The module is light (standard library and :mod:`scara_drake.base.errors` only): the CLI reads the
names for ``--help`` without importing pydrake; a factory is imported when a controller is
built.

Adding a controller is one file (a :class:`~scara_drake.control.held_torque.HeldTorqueController`
subclass) and one :func:`register` call, here for the package's own controllers or in a
user's script (``examples/toy_controller.py``)::

    register(ControllerEntry("my-pd", "my_package.my_pd:MyPd", "PD on the joints"))
"""

from __future__ import annotations

import importlib
import inspect
import re
from dataclasses import dataclass, field

from scara_drake.base.errors import ConfigError, ScenarioError


@dataclass(frozen=True)
class ControllerEntry:
    """One registered controller.

    Attributes:
        name: the name used by scenarios, the CLI and the tables.
        factory: ``"module:attribute"`` of a callable ``factory(model, *, Ts, **options)``
            returning the controller LeafSystem (or the callable itself).
        description: one line, shown by ``scara-drake simulate --help`` and in tables.
        options: default options passed to the factory (a scenario's
            ``controller_options`` update them).
        estimator: defaults this controller implies for the scenario's ``estimator`` fields.
        diagram: file stem of its drawing in ``diagrams/`` (None: not drawn).
        start_wn: the bandwidth of the shaped start this controller is given by default
            (:mod:`scara_drake.sim.start_shaping`; 0: the reference as it is).
    """

    name: str
    factory: object
    description: str
    options: dict = field(default_factory=dict)
    estimator: dict = field(default_factory=dict)
    diagram: str | None = None
    start_wn: float = 0.0

    def resolve_factory(self):
        if callable(self.factory):
            return self.factory
        module, _, attribute = str(self.factory).partition(":")
        return getattr(importlib.import_module(module), attribute)

    def create(self, model, Ts: float, options: dict | None = None):
        """The controller LeafSystem with this entry's options updated by ``options``."""
        factory = self.resolve_factory()
        # YAML 1.1 reads 1.0e3 (an exponent without a sign) as a string: it is the number
        given = {k: number_text(v) if number_text(v) is not None else v for k, v in (options or {}).items()}
        merged = {**self.options, **given}
        accepted = accepted_options(factory)
        if accepted is not None:
            unknown = sorted(set(merged) - set(accepted))
            if unknown:
                raise ScenarioError(f"controller {self.name!r}: unknown option(s) {', '.join(unknown)}; "
                                    f"it accepts {', '.join(accepted)}")
        defaults = option_defaults(factory)
        for key, value in given.items():  # a word where the controller takes a number reached numpy as text
            if isinstance(value, str) and key in defaults and not isinstance(defaults[key], str) \
                    and key not in getattr(factory, "TEXT_OPTIONS", ()):
                raise ScenarioError(f"controller {self.name!r}: option {key} = {value!r}: must be a number "
                                    "(or a list of numbers)")
        controller = factory(model, Ts=Ts, **merged)
        try:  # what build_closed_loop records for this instance (a pure C++ System takes no attribute)
            setattr(controller, RECORD_ATTRIBUTE, RegistryRecord(self.name, dict(given), float(Ts),
                                                                 getattr(model, "params", None)))
        except AttributeError:
            pass
        return controller


#: the attribute :meth:`ControllerEntry.create` sets on what it creates (:func:`record_of`)
RECORD_ATTRIBUTE = "_scara_registry_record"
#: the name a run's scenario.yaml records for a controller instance the registry did not
#: create: no controller is registered under it, and a scenario naming it is refused
UNRECORDED = "unrecorded"


@dataclass(frozen=True)
class RegistryRecord:
    """How the registry made a controller: its name, the options given (beside the entry's
    defaults), the sampling period and the model's parameters it was built for."""

    name: str
    options: dict
    Ts: float
    params: object = None


def record_of(controller) -> RegistryRecord | None:
    """The :class:`RegistryRecord` of a controller :func:`create` made (None for any other)."""
    record = getattr(controller, RECORD_ATTRIBUTE, None)
    return record if isinstance(record, RegistryRecord) else None


_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?|[-+]?(nan|inf|infinity)", re.I)


def number_text(value) -> float | None:
    """The float a string option spells (``"1.0e300"``, ``"-2"``), None for anything else."""
    if isinstance(value, str) and _NUMBER.fullmatch(value.strip()):
        return float(value)
    return None


def option_defaults(factory) -> dict:
    """The default of each keyword option of a factory (a class: through its bases' ``__init__``)."""
    functions = [c.__init__ for c in factory.__mro__ if "__init__" in vars(c)] if inspect.isclass(factory) \
        else [factory]
    out = {}
    for function in functions:
        try:
            parameters = inspect.signature(function).parameters.values()
        except (TypeError, ValueError):
            break
        for p in parameters:
            if p.default is not p.empty and p.name not in out:
                out[p.name] = p.default
    return out


def accepted_options(factory) -> list[str] | None:
    """The keyword options a factory takes (a class: its ``__init__`` and, through ``**kwargs``,
    its bases'); None when it takes any (a function with ``**kwargs``, or no signature)."""
    functions = [c.__init__ for c in factory.__mro__ if "__init__" in vars(c)] if inspect.isclass(factory) \
        else [factory]
    names = []
    for function in functions:
        try:
            parameters = inspect.signature(function).parameters.values()
        except (TypeError, ValueError):
            return None
        names += [p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
                  and p.name not in ("self", "model", "Ts") and p.name not in names]
        if not any(p.kind is p.VAR_KEYWORD for p in parameters):
            return names
    return None


_REGISTRY: dict[str, ControllerEntry] = {}


def register(entry: ControllerEntry, replace: bool = False) -> ControllerEntry:
    """Add ``entry``; a second entry of the same name is refused unless ``replace``."""
    if not entry.name or any(c.isspace() for c in entry.name):
        raise ConfigError(f"controller name {entry.name!r}: must be non-empty, without spaces")
    if entry.name == UNRECORDED:
        raise ConfigError(f"controller name {entry.name!r} is reserved: scenario.yaml writes it for a controller "
                          "instance the registry did not create")
    if entry.name in _REGISTRY and not replace:
        raise ConfigError(f"controller {entry.name!r} is already registered (pass replace=True)")
    _REGISTRY[entry.name] = entry
    return entry


def names() -> list[str]:
    """Registered controller names, in registration order."""
    return list(_REGISTRY)


def get(name: str) -> ControllerEntry:
    """The entry called ``name``; ScenarioError naming the choices otherwise."""
    if name == UNRECORDED:
        raise ScenarioError(f"controller {name!r}: the scenario records a run with a controller System instance "
                            "the registry did not create (its scenario.yaml says which, in its first lines); it "
                            "cannot be rerun from the file: register the controller (scara_drake.control.registry."
                            "register) and name it in the scenario's controller field")
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise ScenarioError(f"unknown controller {name!r}; choose one of {', '.join(_REGISTRY)}") from None


def create(name: str, model, Ts: float, options: dict | None = None):
    """The controller LeafSystem registered as ``name``."""
    return get(name).create(model, Ts, options)


def describe() -> str:
    """One line per controller: name and description."""
    width = max(len(n) for n in _REGISTRY)
    return "\n".join(f"{e.name:<{width}}  {e.description}" for e in _REGISTRY.values())


_SYSTEMS = "scara_drake.control"
#: the default's estimator: disturbance forces with an adaptive intensity, the noise estimated
#: online, an adaptive gate (issue #22: robust to what the model does not contain)
ROBUST_ESTIMATOR = {"disturbance": "forces", "force_model": "adaptive", "noise": "estimated", "gate_mode": "adaptive"}
register(ControllerEntry(
    "hinf", f"{_SYSTEMS}.hinf_controller:NonlinearHinfController",
    "nonlinear H-infinity (the Riccati equation of cost (80)) at 30 rad/s, relinearized every Ts, with the "
    "reference's feedforward and the disturbance forces the filter estimates: u = u_ref - d_hat - K e",
    options={"law": "feedforward", "design": "consistent", "bandwidth": 30.0}, estimator=ROBUST_ESTIMATOR,
    start_wn=8.0, diagram="hinf_closed_loop"))
register(ControllerEntry(
    "hinf-parameters", f"{_SYSTEMS}.hinf_controller:NonlinearHinfController",
    "hinf at 10 rad/s on the model the filter estimates (masses, payload, friction through the regressor): "
    "the previous default",
    options={"law": "feedforward", "design": "consistent"}, estimator={"disturbance": "parameters"}))
register(ControllerEntry(
    "hinf-nominal", f"{_SYSTEMS}.hinf_controller:NonlinearHinfController",
    "hinf on the nominal model: the paper's 8-state filter, no parameter estimation",
    options={"law": "feedforward", "design": "consistent"}, estimator={"disturbance": "none"}))
register(ControllerEntry(
    "hinf-printed", f"{_SYSTEMS}.hinf_controller:NonlinearHinfController",
    "the paper as printed: eq. (82) with 2 B R^-1 B^T, fixed R, the law u = -K e (eq. 81), the 8-state filter",
    options={"law": "paper", "design": "printed"}, estimator={"disturbance": "none"}))
register(ControllerEntry(
    "flatness", f"{_SYSTEMS}.flatness_controller:FlatnessController",
    "flatness-based control in successive loops (eq. 107-119, corrected)", diagram="flatness_closed_loop"))
register(ControllerEntry(
    "computed-torque", f"{_SYSTEMS}.baselines:ComputedTorqueController",
    "computed torque u = M (q_d'' - Kd e' - Kp e) + C + G + d~", diagram="computed_torque_closed_loop"))
register(ControllerEntry(
    "drake-idc", f"{_SYSTEMS}.drake_idc:DrakeInverseDynamics",
    "Drake's InverseDynamicsController (kp 100, kd 20, ki 0; sampled at Ts) on the true state: the anchor",
    estimator={"kind": "true-state"}))
register(ControllerEntry(
    "lqr", f"{_SYSTEMS}.baselines:LqrController",
    "fixed-gain LQR at mid-range plus gravity compensation"))
register(ControllerEntry(
    "pd", f"{_SYSTEMS}.baselines:PdGravityController",
    "joint PD plus gravity compensation"))
