"""One closed-loop experiment as data: a :class:`RunSpec` in, a result dictionary out.

``reproduce`` and ``montecarlo`` describe their runs as specs, hash them for the cache, and
send them through :mod:`scara_drake.executor`; :func:`run_spec` is the function a worker
process (or a Dask worker) executes.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field

import numpy as np

#: controller variants used by the experiments: name -> (closed_loop controller, options)
VARIANTS = {
    "hinf": ("hinf", {"law": "paper"}),             # the paper's printed law u = -K e (eq. 81)
    "hinf-ff": ("hinf", {"law": "feedforward"}),    # u = u_ref - K e (the project's default)
    "flatness": ("flatness", {}),
    "computed-torque": ("computed-torque", {}),
    "lqr": ("lqr", {}),
    "pd": ("pd", {}),
}


@dataclass(frozen=True)
class RunSpec:
    """Everything that determines one run (and so its cache key)."""

    variant: str
    reference: str
    duration: float = 10.0
    m2_change: float = 0.0
    noise_std: float = 1e-5
    seed: int = 0
    Ts: float = 1e-3
    true_params: dict = field(default_factory=dict)   # ScaraParameters field overrides
    controller_options: dict = field(default_factory=dict)
    faults: tuple = ()
    decimate: int = 5                                 # keep every n-th sample for figures

    def to_dict(self) -> dict:
        d = asdict(self)
        d["faults"] = list(self.faults)
        return d

    def key(self) -> str:
        """sha256 of the canonical configuration, the package version and the URDF."""
        from scara_drake import __version__
        from scara_drake.parameters import default_urdf_path

        payload = json.dumps({"spec": self.to_dict(), "version": __version__,
                              "urdf": hashlib.sha256(default_urdf_path().read_bytes()).hexdigest(),
                              "code": _code_fingerprint()}, sort_keys=True, default=str)
        return hashlib.sha256(payload.encode()).hexdigest()[:24]


#: the modules whose code decides a run's numbers (tables, plots, the CLI and the executor do not)
_RESULT_CODE = ("model.py", "parameters.py", "plant.py", "state.py", "riccati.py", "reference.py",
                "closed_loop.py", "simulate.py", "metrics.py", "faults.py", "experiments.py", "systems/*.py",
                "data/*", "models/*")


def _code_fingerprint() -> str:
    """A hash of the source that produces results: a changed controller invalidates cached
    runs, a changed table layout does not."""
    from pathlib import Path

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for pattern in _RESULT_CODE:
        for path in sorted(root.glob(pattern)):
            h.update(path.relative_to(root).as_posix().encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def run_spec(spec: dict) -> dict:
    """Run one experiment; returns metrics and decimated time series (lists, JSON-able
    apart from the arrays under ``series``)."""
    from scara_drake.parameters import ScaraParameters
    from scara_drake.simulate import simulate

    spec = RunSpec(**{**spec, "faults": tuple(spec.get("faults", ()))})
    if spec.variant not in VARIANTS:
        raise ValueError(f"unknown variant {spec.variant!r}; choose one of {', '.join(VARIANTS)}")
    controller, options = VARIANTS[spec.variant]
    options = {**options, **spec.controller_options}
    true_params = None
    if spec.true_params:
        nominal = ScaraParameters.from_urdf()
        changes = dict(spec.true_params)
        payload = changes.pop("payload", None)
        true_params = nominal.scaled(**changes) if changes else nominal
        if payload:
            true_params = true_params.with_payload(float(payload))
    kwargs = {}
    if spec.faults:
        kwargs["faults"] = list(spec.faults)
    result = simulate(controller=controller, reference=spec.reference, duration=spec.duration,
                      seed=spec.seed, noise_std=spec.noise_std, m2_change=spec.m2_change, Ts=spec.Ts,
                      controller_options=options or None, true_params=true_params, figures=False, **kwargs)
    d = max(1, int(spec.decimate))
    return {
        "spec": spec.to_dict(),
        "metrics": result.metrics(),
        "series": {k: getattr(result, k)[::d] for k in ("t", "x", "x_hat", "x_ref", "u", "V")},
    }


def series_to_result(data: dict):
    """A :class:`~scara_drake.simulate.SimulationResult` view of a stored run, for the plots."""
    from scara_drake.simulate import SimulationResult

    s = data["series"]
    spec = data["spec"]
    return SimulationResult(t=np.asarray(s["t"]), x=np.asarray(s["x"]), x_hat=np.asarray(s["x_hat"]),
                            x_ref=np.asarray(s["x_ref"]), u=np.asarray(s["u"]), V=np.asarray(s["V"]),
                            config={"controller": spec["variant"], "reference": spec["reference"]})
