"""One closed-loop experiment as data: a :class:`Run` (a scenario) in, a result dictionary out.

``reproduce`` and ``montecarlo`` describe their runs as scenarios, hash each scenario's YAML
for the cache, and send them through :mod:`scara_drake.studies.executor`; :func:`run_one` is the
function a worker process (or a Dask worker) executes. A run's scenario travels as its YAML
text, so what a worker simulates is exactly what the cache key hashes and what
``scenario.yaml`` beside a result reruns.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from scara_drake import __version__
from scara_drake.base.errors import ConfigError
from scara_drake.robot.plant import default_urdf_path
from scara_drake.sim.faults import check_within
from scara_drake.sim.scenario import Scenario, load_scenario
from scara_drake.sim.simulate import SimulationResult, simulate

#: the modules whose code decides a run's numbers (tables, plots, the CLI and the executor do not):
#: whole layers where every module does (a controller or an estimator added there is hashed
#: without being listed), else by name
_RESULT_CODE = ("base/state.py", "kernels/dynamics.py", "kernels/newton_kleinman.py", "kernels/hinf_filter.py",
                "kernels/laws.py", "robot/*.py", "planning/*.py", "control/*.py", "estimation/*.py",
                "sim/scenario.py", "sim/faults.py", "sim/perturbations.py", "sim/station.py", "sim/sensor.py",
                "sim/actuator.py", "sim/joint_limits.py", "sim/reference_source.py", "sim/start_shaping.py",
                "sim/teleop_reference.py", "sim/loop_reference.py", "sim/closed_loop.py", "sim/simulate.py",
                "sim/metrics.py", "sim/attenuation.py", "sim/health.py", "studies/experiments.py",
                "data/*.json", "data/*.yaml", "models/*")

_FINGERPRINT: dict = {}


def code_fingerprint() -> str:
    """A hash of the source that produces results: a changed controller invalidates cached
    runs, a changed table layout does not. Computed once per process."""
    if "code" not in _FINGERPRINT:
        root = Path(__file__).resolve().parents[1]
        h = hashlib.sha256()
        for pattern in _RESULT_CODE:
            for path in sorted(root.glob(pattern)):
                h.update(path.relative_to(root).as_posix().encode())
                h.update(path.read_bytes())
        _FINGERPRINT["code"] = h.hexdigest()[:16]
    return _FINGERPRINT["code"]


@dataclass(frozen=True)
class Run:
    """One experiment: a scenario (its YAML text) and how much of its time series to keep.

    ``label`` names the run in progress lines and tables; ``decimate`` keeps every n-th
    sample of the series (the metrics are computed on every sample first)."""

    scenario_yaml: str
    label: str = ""
    decimate: int = 5

    @classmethod
    def of(cls, scenario: Scenario, label: str = "", decimate: int = 5) -> "Run":
        if not (isinstance(decimate, int) and decimate >= 1):
            raise ConfigError(f"decimate = {decimate!r}: must be an integer >= 1")
        return cls(scenario.validate().to_yaml(), label or scenario.description or scenario.reference_name, decimate)

    @property
    def scenario(self) -> Scenario:
        return load_scenario(data=self.scenario_yaml)

    def to_dict(self) -> dict:
        return {"scenario_yaml": self.scenario_yaml, "label": self.label, "decimate": self.decimate}

    def key(self) -> str:
        """sha256 of the scenario's YAML, the decimation, the package version, the result code
        and the *contents* of every file the run reads (:func:`input_files`: its URDF, reference
        CSV or waypoint file, resolved as the run resolves them): an edited file is a new key,
        never an old result."""
        files = {name: file_digest(path) for name, path in input_files(self.scenario_yaml).items()}
        payload = json.dumps({"scenario": self.scenario_yaml, "decimate": self.decimate, "version": __version__,
                              "files": files, "code": code_fingerprint()}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:24]


class _FastLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """libyaml's safe loader, reading a local tag (a directive's ``!Rpy``) as the plain value."""


_FastLoader.add_multi_constructor("!", lambda loader, suffix, node: (
    loader.construct_mapping(node, deep=True) if isinstance(node, yaml.MappingNode)
    else loader.construct_sequence(node, deep=True) if isinstance(node, yaml.SequenceNode)
    else loader.construct_scalar(node)))


def input_files(scenario_yaml: str) -> dict[str, Path]:
    """The files a run of this scenario reads, by field (``robot.urdf``, ``reference``,
    ``reference.waypoints_file``, the directives' model files), resolved as the run resolves
    them (relative to the working folder); the packaged URDF when the scenario names none."""
    doc = yaml.load(scenario_yaml, Loader=_FastLoader) or {}
    robot = doc.get("robot") if isinstance(doc.get("robot"), dict) else {}
    urdf = robot.get("urdf")
    files = {"robot.urdf": Path(urdf).absolute() if isinstance(urdf, str) and urdf else default_urdf_path()}
    reference = doc.get("reference")
    if isinstance(reference, dict):
        waypoints = reference.get("waypoints_file")
        if isinstance(waypoints, str) and waypoints:
            files["reference.waypoints_file"] = Path(waypoints).absolute()
    elif isinstance(reference, str) and (reference.lower().endswith(".csv") or Path(reference).is_file()):
        files["reference"] = Path(reference).absolute()
    directives = doc.get("directives") if isinstance(doc.get("directives"), list) else []
    for i, directive in enumerate(directives):
        for key in ("add_model", "add_directives"):
            entry = directive.get(key) if isinstance(directive, dict) else None
            path = _model_path(entry.get("file")) if isinstance(entry, dict) else None
            if path is not None:
                files[f"directives[{i}].{key}.file"] = path
    return files


def _model_path(file) -> Path | None:
    """The file a directive's ``file`` names (a path, ``file://``, ``package://scara_drake/``);
    None for Drake's own packages (their files come with Drake's version)."""
    if not isinstance(file, str) or not file:
        return None
    if file.startswith("file://"):
        return Path(file[len("file://"):])
    if file.startswith("package://scara_drake/"):
        return Path(__file__).resolve().parents[1] / file[len("package://scara_drake/"):]
    return None if "://" in file else Path(file).absolute()


_DIGESTS: dict = {}


def file_digest(path: Path) -> str:
    """sha256 of a file's bytes (remembered per path, size and modification time in this
    process: a 10,000-run sweep reads each file once); ``missing`` for no regular file."""
    try:
        info = path.stat()
    except OSError:
        return "missing"
    if not path.is_file():
        return "missing"
    stamp = (str(path.resolve()), info.st_size, info.st_mtime_ns)
    if stamp not in _DIGESTS:
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        _DIGESTS[stamp] = h.hexdigest()
    return _DIGESTS[stamp]


def preflight(scenario: Scenario) -> None:
    """Everything :func:`~scara_drake.sim.simulate.simulate` checks before it simulates, done in
    this process: the reference, the URDF, the controller and its options, the Riccati and
    filter feasibility at the initial state. A sweep calls it before it starts its workers, so
    a scenario that cannot run is one message, not N failed runs."""
    from scara_drake.sim.closed_loop import build_closed_loop

    loop = build_closed_loop(scenario, log=False)
    duration = loop.scenario.duration_s or loop.trajectory.duration or 10.0
    if loop.scenario.Ts > duration:
        raise ConfigError(f"scenario field Ts = {loop.scenario.Ts} s is longer than the duration {duration} s")
    check_within(loop.scenario.faults, duration)
    if hasattr(loop.controller, "check_feasible"):
        loop.controller.check_feasible(loop.x0)
    if hasattr(loop.estimator, "check_theta"):
        loop.estimator.check_theta(loop.x0)


def describe(scenario: Scenario) -> dict:
    """The fields tables and summaries select runs by (JSON-able)."""
    scale = dict(scenario.robot.scale)
    return {"controller": scenario.controller, "reference": scenario.reference_name, "seed": scenario.seed,
            "noise_std": scenario.noise_std, "duration_s": scenario.duration_s,
            "m2_change": round(scale.get("m2", 1.0) - 1.0, 12), "scale": scale,
            "payload_kg": scenario.robot.payload_kg, "faults": list(scenario.faults)}


def run_one(run: dict) -> dict:
    """Run one experiment (a :meth:`Run.to_dict`); returns the spec, the metrics and the
    decimated time series (lists, JSON-able apart from the arrays under ``series``)."""
    run = Run(**run)
    scenario = run.scenario
    result = simulate(scenario, figures=False)
    d = run.decimate
    return {
        "spec": {"label": run.label, "scenario_yaml": run.scenario_yaml, "decimate": d, "events": list(result.events),
                 **describe(scenario)},
        "metrics": result.metrics(),
        "series": {k: getattr(result, k)[::d] for k in ("t", "x", "x_hat", "x_ref", "u", "V")},
    }


def series_to_result(data: dict) -> SimulationResult:
    """A :class:`~scara_drake.sim.simulate.SimulationResult` view of a stored run, for the plots."""
    s = data["series"]
    spec = data["spec"]
    return SimulationResult(t=np.asarray(s["t"]), x=np.asarray(s["x"]), x_hat=np.asarray(s["x_hat"]),
                            x_ref=np.asarray(s["x_ref"]), u=np.asarray(s["u"]), V=np.asarray(s["V"]),
                            config={"controller": spec["controller"], "reference": spec["reference"]},
                            events=tuple(spec.get("events", ())))
