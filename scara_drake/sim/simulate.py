"""Run one closed-loop simulation of a scenario and write its results.

``simulate(scenario)`` is what ``scara-drake simulate`` calls; scripts use it directly::

    result = simulate("setpoint3", noise_std=0.0, out="out/s3")   # a packaged scenario
    result = simulate(load_scenario("my.yaml"))                    # a user's scenario
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scara_drake.base import interrupts
from scara_drake.base.errors import ScenarioError
from scara_drake.base.io import atomic_savez, atomic_write_json, atomic_write_text, check_output_dir, results_folder
from scara_drake.base.release import release_diagram
from scara_drake.base.state import paper_from_drake
from scara_drake.robot.model import ScaraModel
from scara_drake.sim.closed_loop import build_closed_loop
from scara_drake.sim.faults import check_within
from scara_drake.sim.health import assess
from scara_drake.sim.joint_limits import limit_counts
from scara_drake.sim.metrics import compute_metrics

#: the names a run writes into its folder (io.results_folder drops the old run's with it)
SIMULATE_OUTPUTS = ("result.npz", "metrics.json", "scenario.yaml", "replay.html", "states_x*_x*_x*_x*.*", "inputs.*",
                    "errors.*", "lyapunov.*")


@dataclass
class SimulationResult:
    """Samples at t_k = k m Ts, k = 0..N/m - 1 (m: the scenario's ``log_every``, default 1),
    all in the paper's state order.

    ``x``, ``x_hat`` and ``x_ref`` are the values at t_k (the estimate the controller
    used at t_k); ``u[k]`` is the torque held on [t_k, t_k + Ts) and ``V[k]`` the Lyapunov
    function computed with it. The metrics are computed on these samples; the counters count
    every period (``periods`` of them).
    """

    t: np.ndarray
    x: np.ndarray
    x_hat: np.ndarray
    x_ref: np.ndarray
    u: np.ndarray
    V: np.ndarray
    counters: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    wall_time_s: float = 0.0
    scenario_yaml: str = ""
    events: tuple = ()  # the reference's step times (Trajectory.events)
    attenuation: dict | None = None  # eq. (100) on this run (H-infinity controllers): attenuation.py
    periods: int = 0  # sampling periods simulated (0: len(t); more with the scenario's log_every)
    _metrics: dict | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def has_lyapunov(self) -> bool:
        """The controller has a ``V`` output (without one, ``V`` is NaN and not drawn)."""
        return bool(np.isfinite(self.V).any())

    def metrics(self) -> dict:
        """The run's metrics (metrics.json), computed on the first call and copied on the
        others: the samples are the run's record, and a 120 s run's metrics take ~20 MiB of
        temporaries (``simulate`` with ``out`` writes them, the CLI then prints them)."""
        if self._metrics is None:
            self._metrics = self._compute_metrics()
        return copy.deepcopy(self._metrics)

    def _compute_metrics(self) -> dict:
        m = compute_metrics(self.t, self.x, self.x_hat, self.x_ref, self.u, self.events)
        m["counters"] = dict(self.counters)
        Ts = float(self.config.get("Ts", 1e-3))
        m["saturation_time_s"] = self.counters.get("controller_saturated_updates", 0) * Ts
        m["time_at_joint_limits_s"] = {f"q{j}": self.counters.get(f"joint{j}_at_limit_updates", 0) * Ts
                                       for j in range(1, 5)}
        m["wall_time_s"] = self.wall_time_s
        duration = float(self.t[-1] - self.t[0] + (self.t[1] - self.t[0])) if len(self.t) > 1 else 0.0
        m["realtime_factor"] = duration / self.wall_time_s if self.wall_time_s > 0 else None
        series = (self.x, self.x_hat, self.u) + ((self.V,) if self.has_lyapunov else ())
        m["finite"] = bool(all(np.all(np.isfinite(a)) for a in series))
        health = assess(self.counters, self.periods or len(self.t))
        m["measurements"] = health.pop("measurements")
        m["degraded"], m["degraded_reasons"] = health["degraded"], health["reasons"]
        m["attenuation"] = self.attenuation
        m["config"] = dict(self.config)
        return m

    def save(self, out_dir, figures: bool = True) -> dict:
        """Write result.npz, metrics.json, scenario.yaml (what reruns this run exactly) and
        (optionally) the figures; returns the paths."""
        out_dir = Path(out_dir)
        with results_folder(out_dir, SIMULATE_OUTPUTS):  # replaced whole (io.py), or by the caller's
            paths = {
                "result": atomic_savez(out_dir / "result.npz", t=self.t, x=self.x, x_hat=self.x_hat,
                                       x_ref=self.x_ref, u=self.u, V=self.V),
                "metrics": atomic_write_json(out_dir / "metrics.json", self.metrics()),
            }
            if self.scenario_yaml:
                paths["scenario"] = atomic_write_text(out_dir / "scenario.yaml", self.scenario_yaml)
            if figures:
                from scara_drake.sim.plots import plot_result  # matplotlib only for runs that draw (~12 MiB)

                paths["figures"] = plot_result(self, out_dir)
        return paths


def simulate(scenario=None, *, controller=None, reference=None, meshcat=None, out=None, figures: bool = True,
             progress=None, **overrides) -> SimulationResult:
    """Simulate the closed loop of ``scenario`` built by :func:`build_closed_loop` and collect
    the samples.

    Args:
        scenario: a Scenario, a packaged name (``"setpoint3"``), ``"FILE.yaml[:NAME]"`` or
            None (``Scenario()``); ``overrides`` replace its fields (``duration_s=2``).
        controller, reference: as in :func:`build_closed_loop` (a registry name or a
            controller instance; a trajectory).
        meshcat: a ``pydrake.geometry.Meshcat``; the run is recorded and, with ``out``,
            written as a self-contained ``replay.html``.
        out: folder for result.npz, metrics.json, scenario.yaml, figures (and replay.html);
            checked before the simulation starts.
        progress: optional callable ``progress(t, duration)`` called about every 0.5 s
            of simulated time.
    """
    if out is not None:
        check_output_dir(out)  # fail before simulating, not after (created when the results are written)
    loop = build_closed_loop(scenario, controller=controller, reference=reference, meshcat=meshcat,
                             **overrides)
    sc = loop.scenario
    duration = sc.duration_s or loop.trajectory.duration or 10.0
    if sc.Ts > duration:
        raise ScenarioError(f"scenario field Ts = {sc.Ts} s is longer than the duration {duration} s")
    check_within(sc.faults, duration)
    if hasattr(loop.controller, "check_feasible"):
        loop.controller.check_feasible(loop.x0)
    if hasattr(loop.estimator, "check_theta"):
        loop.estimator.check_theta(loop.x0)

    simulator = loop.create_simulator()
    context = simulator.get_mutable_context()
    n = int(round(duration / sc.Ts))
    if meshcat is not None:
        from scara_drake.sim.replay import frame_robot, publish_replay

        frame_robot(meshcat, loop)  # Meshcat's default camera leaves the robot a tenth of the view
        loop.visualizer.StartRecording()
    start = time.perf_counter()
    logs = _Drain(loop, context, n, sc.log_every)
    chunk = 0.5
    t = 0.0
    while t < n * sc.Ts - 1e-12:
        t = min(t + chunk, n * sc.Ts)
        try:
            loop.advance_to(simulator, t)
        except RuntimeError as err:  # Drake's integrator gives up mid-run (a step below its minimum...)
            text = " ".join(str(err).split())
            if not any(word in text.lower() for word in ("integrat", "step size", "converge", "error control")):
                raise
            c = sc.simulator_config
            raise ScenarioError(f"the simulation stopped at t = {context.get_time():.6g} s: {text[:300]} "
                                f"(scenario field simulator_config: {c.integration_scheme}, accuracy {c.accuracy:g}, "
                                f"max_step_size {c.max_step_size:g})") from None
        logs.drain()  # Drake's logs are emptied as we go: memory is what is kept, not the run
        interrupts.check()  # a Ctrl-C or SIGTERM lost in a C++ callback (interrupts.py)
        if progress is not None:
            progress(t, n * sc.Ts)
    wall = time.perf_counter() - start
    kept = logs.result()
    if meshcat is not None:  # the recording, with the reference's ghost and the tool's trail
        publish_replay(meshcat, loop, kept["t"], kept["x"], kept["x_ref"])
    counters = loop.counters(context)
    if loop.station.joint_limits is not None:
        counters.update(logs.at_limit)
    bound = (_attenuation(loop, kept["t"], kept["x"], kept["x_ref"], kept["u"], kept["V"])
             if sc.log_every == 1 else None)  # eq. (100) needs every sample
    config = {**sc.to_dict(), "controller": loop.controller_label, "reference": loop.trajectory.name,
              "duration_s": n * sc.Ts}
    if loop.unrecorded:
        config["not_rerunnable"] = loop.unrecorded
    result = SimulationResult(
        **kept, counters=counters, wall_time_s=wall, config=config, periods=n,
        scenario_yaml=loop.scenario_yaml(n * sc.Ts), events=loop.trajectory.events(), attenuation=bound)
    if meshcat is None and (controller is None or isinstance(controller, str)):
        # (a live Meshcat session's diagram stays drawable; a caller's controller stays the caller's)
        release_diagram(loop.diagram, simulator, context)  # what pydrake's cycles would keep (release.py)
        del loop, simulator, context, logs
    if out is not None:
        with results_folder(out, SIMULATE_OUTPUTS):
            result.save(out, figures=figures)
            if meshcat is not None:
                atomic_write_text(Path(out) / "replay.html", meshcat.StaticHtml())
    return result




class _Drain:
    """Moves the loggers' samples into preallocated arrays, keeping every ``every``-th, and
    empties Drake's logs: a run's memory is what it keeps (a 1 h run at ``log_every`` 10:
    ~90 MB), not the whole run twice over.

    Log sample i is taken at t_i = i Ts, after the plant has moved over the period: x, x_hat
    and x_ref there are the values at t_i, and u and V are those computed at t_(i-1) (held
    on [t_(i-1), t_i)): u and V go to index i - 1. The samples on a joint stop are counted on
    every sample before any is dropped."""

    SERIES = ("x", "x_hat", "x_ref", "u", "V")
    STATES = ("x", "x_hat", "x_ref")  # logged in [q; v], kept in the paper's order

    def __init__(self, loop, context, n: int, every: int):
        self.loop, self.context, self.n, self.every = loop, context, n, every
        keep = (n + every - 1) // every
        self.out = {"t": np.empty(keep), "x": np.empty((keep, 8)), "x_hat": np.empty((keep, 8)),
                    "x_ref": np.empty((keep, 8)), "u": np.empty((keep, 4)), "V": np.empty(keep)}
        self.seen = 0  # log samples drained so far
        self.at_limit = {}  # limit_counts, summed over the drains
        params = loop.station.nominal_params
        self.lower, self.upper = params.q_lower, params.q_upper

    def drain(self) -> None:
        log = self.loop.loggers["all"].FindMutableLog(self.context)
        times = log.sample_times()
        i = np.arange(self.seen, self.seen + len(times))
        stacked = log.data().T
        data = {name: stacked[:, self.loop.loggers[name].rows] for name in self.SERIES if name in self.loop.loggers}
        for name in self.STATES:
            data[name] = paper_from_drake(data[name])
        if "V" not in data:  # a controller without a Lyapunov function
            data["V"] = np.full((len(times), 1), np.nan)
        states = (i < self.n) & (i % self.every == 0)
        j = i[states] // self.every
        self.out["t"][j] = times[states]
        for name in ("x", "x_hat", "x_ref"):
            self.out[name][j] = data[name][states]
        inputs = (i >= 1) & (i - 1 < self.n) & ((i - 1) % self.every == 0)
        j = (i[inputs] - 1) // self.every
        self.out["u"][j] = data["u"][inputs]
        self.out["V"][j] = data["V"][inputs, 0]
        for key, count in limit_counts(data["x"][i < self.n][:, 0::2], self.lower, self.upper).items():
            self.at_limit[key] = self.at_limit.get(key, 0) + count
        self.seen += len(times)
        log.Clear()

    def result(self) -> dict:
        if self.seen < self.n + 1:
            raise RuntimeError(f"expected {self.n + 1} logged samples, got {self.seen}")
        return self.out


def _attenuation(loop, t, x, x_ref, u, V):
    """Eq. (100) on the run, for a controller with the H-infinity weights on every state (None
    otherwise): the disturbance is the true robot's mismatch with the controller's nominal
    model plus the sensor's noise."""
    c = loop.controller
    Q, rho = getattr(c, "Q", None), getattr(c, "rho", None)
    if Q is None or rho is None or np.shape(Q) != (8, 8):
        return None
    from scara_drake.sim.attenuation import attenuation

    noise = loop.sensor.noise_samples(len(t)) if hasattr(loop.sensor, "noise_samples") else None
    return attenuation(t, x, x_ref, u, V, Q, rho, loop.model, ScaraModel(loop.station.true_params), noise)
