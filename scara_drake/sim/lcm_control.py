"""The controller's side of the LCM link: :func:`control` (``scara-drake control``) runs a
loop built with ``build_closed_loop(scenario, hardware="lcm")`` status by status against a
robot's driver (:mod:`scara_drake.sim.lcm_interface` has the messages and the interface Diagram;
the module docstring there says how the loop is paced). It sits above the closed loop and
simulate, which it uses; the interface below them, which the closed loop uses.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scara_drake.base import interrupts
from scara_drake.base.errors import ScaraError
from scara_drake.base.state import paper_from_drake
from scara_drake.sim.lcm_interface import (
    COMMAND_CHANNEL,
    HOLD,
    NUM_JOINTS,
    RELEASE,
    STOPPING,
    TWO_DRIVERS,
    WAITING,
    H,
    describe_state,
    encode_command,
    open_lcm,
    pause_gc,
    resume_gc,
)
from scara_drake.sim.lcmtypes import DEFAULT_URL


class DriverLost(ScaraError):
    """The driver stopped sending statuses (or never sent one)."""


@dataclass
class Timing:
    """What the link measured over a run (:func:`control`)."""

    periods: int = 0
    round_trip_us: list = field(default_factory=list)  # one per command the driver acknowledged
    compute_us: list = field(default_factory=list)  # status arrival -> command published, per status
    status_gaps: int = 0  # statuses the controller never saw
    first: np.ndarray | None = None  # the first and last status of the run
    last: np.ndarray | None = None
    hold_periods: int = 0  # statuses of the run that reported a hold
    start_reanswers: int = 0  # statuses of the waiting robot answered again with instant 0's command
    stop_reason: str = "completed"
    wall_s: float = 0.0

    def summary(self) -> dict:
        def stats(values):
            if not len(values):
                return {"count": 0, "median": None, "p99": None, "max": None}
            a = np.asarray(values, float) * 1e-3
            return {"count": int(a.size), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
                    "max": float(a.max())}

        delta = {}
        for name in ("missed_periods", "hold_events", "commands_refused", "commands_received"):
            delta[name] = (int(self.last[H[name]] - self.first[H[name]])
                           if self.first is not None and self.last is not None else 0)
        # the driver counts every running period without its answer in time, the periods of
        # the statuses this controller never saw included (status_gaps, told apart)
        missed = delta["missed_periods"]
        return {
            "periods": self.periods,
            "round_trip_ms": stats(self.round_trip_us),
            "controller_compute_ms": stats(self.compute_us),
            "missed_periods": missed,
            "missed_fraction": missed / self.periods if self.periods else None,
            "status_gaps": self.status_gaps,
            "driver_hold_events": delta["hold_events"],
            "hold_periods": self.hold_periods,
            "start_reanswers": self.start_reanswers,
            "commands_refused": delta["commands_refused"],
            "commands_received": delta["commands_received"],
            "final_driver_state": describe_state(self.last[H["state"]]) if self.last is not None else None,
            "stop_reason": self.stop_reason,
            "wall_s": self.wall_s,
        }


class _Logs:
    """The loop's logger drained into growing chunks (a run of unknown length: it may stop
    early), with simulate()'s convention: u and V of sample i go to index i - 1."""

    def __init__(self, loop, context):
        self.loop, self.context = loop, context
        self.chunks = []

    def drain(self) -> None:
        log = self.loop.loggers["all"].FindMutableLog(self.context)
        if log.num_samples():
            self.chunks.append((log.sample_times().copy(), log.data().T.copy()))
        log.Clear()

    def result(self, n: int) -> dict:
        """The first ``n`` samples (n periods run)."""
        self.drain()
        times = np.concatenate([c[0] for c in self.chunks])
        data = np.concatenate([c[1] for c in self.chunks])
        if len(times) < n + 1:
            n = max(len(times) - 1, 0)
        rows = {name: self.loop.loggers[name].rows for name in ("x", "x_hat", "x_ref", "u", "V")
                if name in self.loop.loggers}
        # the logs are [q; v], as the ports carry them; the result keeps the paper's order
        out = {"t": times[:n], **{name: paper_from_drake(data[:n, rows[name]]) for name in ("x", "x_hat", "x_ref")},
               "u": data[1:n + 1, rows["u"]]}
        out["V"] = data[1:n + 1, rows["V"]][:, 0] if "V" in rows else np.full(len(out["u"]), np.nan)
        return out


class LcmRun:
    """One run of ``loop`` (built with ``hardware="lcm"``) against its driver, status by status
    (the module's docstring). :meth:`run` is the real-time loop: it blocks on the LCM until
    each status arrives and hands it to :meth:`advance`; ``simulator``, ``logs``, ``timing``
    and ``periods`` fill as it goes, so what ran is there after a Ctrl-C too. :meth:`begin`
    and :meth:`advance` are its parts, for a test that runs the driver in the same process.

    It stops at the duration, when the driver reports it is stopping, when no status arrives
    for ``driver_timeout_s`` (``timing.stop_reason`` says which), or on Ctrl-C
    (KeyboardInterrupt propagates). Its last command releases the driver (it holds at once)."""

    def __init__(self, loop, duration_s: float, *, driver_timeout_s: float = 0.04, drain_every: int = 500,
                 log=None):
        from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

        self.loop, self.driver_timeout_s, self.drain_every, self.log = loop, driver_timeout_s, drain_every, log
        self.iface = loop.station
        self.Ts, self.offset = self.iface.Ts, self.iface.publish_offset
        self.period_us = round(self.Ts * 1e6)
        self.n_total = int(round(duration_s / self.Ts))
        self.listener = self.iface.listener
        self.context = loop.create_context()
        self.simulator = Simulator(loop.diagram, self.context)
        ApplySimulatorConfig(loop.scenario.simulator_config, self.simulator)
        self.simulator.set_target_realtime_rate(0.0)  # the statuses pace the loop
        self.logs = _Logs(loop, self.context)
        self.timing = Timing()
        self.periods = 0
        self.status = None
        self._u0 = None
        self._robot_started = True
        self._seen_answer = -math.inf

    def _say(self, text: str) -> None:
        if self.log is not None:
            self.log(text)

    def begin(self, status=None) -> None:
        """Start at ``status`` (default: the newest the subscriber received): instant 0 of the run."""
        self.status = self.iface.take_status(self.context) if status is None else status
        if self.status[H["utime"]] < 0:
            raise DriverLost("no status received yet")
        self._u0 = self.status[H["utime"]]
        self._robot_started = not int(self.status[H["state"]]) & WAITING
        self._seen_answer = self._u0 - 1
        self.timing.first = self.timing.last = self.status
        self.simulator.Initialize()  # the logger's sample 0; the updates at 0 follow
        self.simulator.AdvanceTo(self.offset)  # ... and the command that answers the status

    def advance(self, status=None) -> bool:
        """Run the diagram to the instant of ``status`` (default: the newest the subscriber
        received; made the subscriber's state) and to the command's publication just after.
        False when the run is over: its duration reached, or the driver stopping."""
        if status is None:
            status = self.iface.take_status(self.context)
        if not self._robot_started:
            if int(status[H["state"]]) & WAITING:
                # the robot has not started: its clock stands at 0 and this status shows the
                # state of instant 0 again. Answer it with instant 0's command, as a re-based
                # instant 0, and do not step: the driver starts on an answer at most half its
                # watchdog old, and a controller whose first answer came late (its first
                # computation is its slowest) would otherwise run periods ahead of the robot
                self._u0 = status[H["utime"]]
                self._reanswer()
                return True
            # the first status of the running robot is its instant 1 (one step after the
            # status its start answered): that fixes this run's grid to the robot's clock
            self._robot_started = True
            self._u0 = status[H["utime"]] - self.period_us
        steps = (status[H["utime"]] - self._u0) / self.period_us
        k = int(round(steps))
        if abs(steps - k) > 1e-6 or k <= self.periods:
            return True  # not a new instant of this run's grid (another driver?): wait for the next
        timing = self.timing
        timing.status_gaps += k - self.periods - 1
        k = min(k, self.n_total)
        # to the command's publication, whose time is Drake's own sum (offset + k period): the
        # step that reaches it publishes it, after the updates at k Ts
        self.simulator.AdvanceTo(self.offset + k * self.Ts)
        self.periods = timing.periods = k
        self.status = timing.last = status
        answered = status[H["answered_utime"]]
        if answered > self._seen_answer:
            self._seen_answer = answered
            timing.round_trip_us.append(status[H["round_trip_us"]])
        state = int(status[H["state"]])
        if state & HOLD:
            timing.hold_periods += 1
        if self.listener.behind >= TWO_DRIVERS:
            timing.stop_reason = "two_drivers"
            self._say(f"two drivers publish on {self.listener.channel} of {self.iface.lcm.get_lcm_url()} (statuses of "
                      "two clocks): stopping; run one driver per URL")
            return False
        if k % self.drain_every == 0:
            self.logs.drain()
        if state & STOPPING:
            timing.stop_reason = "driver_stopped"
            self._say(f"the driver stopped at t = {k * self.Ts:.3f} s")
            return False
        return k < self.n_total

    def _reanswer(self) -> None:
        """Publish instant 0's command again, answering the status the subscriber holds now
        (the publisher's forced publish: the encoder reads the held torque and that status)."""
        publisher = self.iface.publisher
        publisher.ForcedPublish(publisher.GetMyContextFromRoot(self.context))
        self.timing.start_reanswers += 1

    def next_status(self, after: float, timeout_s: float):
        """Pump the LCM until the subscriber holds a status later than ``after`` (its vector,
        made the subscriber's state), or None after ``timeout_s``. The subscriber, not the
        listener, decides: LCM keeps one pending message per subscription (DrakeLcm's queue
        capacity), so when several arrive between two pumps each subscription keeps its own
        first, and the listener may hold a status the subscriber never got."""
        deadline = time.perf_counter() + timeout_s
        handled = 1  # look first: it may be there already
        while True:
            if handled:
                status = self.iface.take_status(self.context)
                if status[H["utime"]] > after:
                    return status
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                return None
            handled = self.iface.lcm.HandleSubscriptions(max(1, min(int(remaining * 1000), 10)))

    def _arrival(self, status) -> float:
        return self.listener.arrivals.get(status[H["utime"]], time.perf_counter())

    def run(self, progress=None) -> "LcmRun":
        timing = self.timing
        started = time.perf_counter()
        paused = pause_gc()
        try:
            # the run starts at the next status (the driver may have been waiting a while)
            self.listener.drain()
            current = self.iface.take_status(self.context)[H["utime"]]
            status = self.next_status(current, max(self.driver_timeout_s, 1.0))
            if status is None:
                timing.stop_reason = "driver_lost"
                return self
            self.begin(status)
            timing.compute_us.append((time.perf_counter() - self._arrival(status)) * 1e6)
            going = self.n_total > 0
            while going:
                status = self.next_status(self.status[H["utime"]], self.driver_timeout_s)
                if status is None:
                    timing.stop_reason = "driver_lost"
                    self._say(f"no status from the driver for {self.driver_timeout_s * 1e3:.0f} ms after "
                              f"t = {self.periods * self.Ts:.3f} s: stopping")
                    break
                before = self.periods
                going = self.advance(status)
                if self.periods != before:
                    timing.compute_us.append((time.perf_counter() - self._arrival(status)) * 1e6)
                    if progress is not None and self.periods % self.drain_every == 0:
                        progress(self.periods * self.Ts, self.n_total * self.Ts)
                else:
                    self.status = status  # not of this run's grid: wait for a later one
                interrupts.check()  # a Ctrl-C or SIGTERM lost in a C++ callback (interrupts.py)
        except KeyboardInterrupt:
            timing.stop_reason = "interrupted"
            raise
        finally:
            resume_gc(paused)
            timing.wall_s = time.perf_counter() - started
            self.release(wait=timing.stop_reason != "driver_lost")
        return self

    def release(self, wait: bool = True) -> None:
        """Tell the driver this controller stops: it holds at once, not after its watchdog.
        With ``wait``, the release answers the next status (up to 5 periods): sent right
        after the last command, the two could reach the driver between two of its pumps, and
        LCM would keep only the first."""
        last = self.timing.last
        utime = int(last[H["utime"]]) if last is not None and last[H["utime"]] >= 0 else 0
        try:
            if wait:
                status = self.next_status(utime, 5 * self.Ts)
                if status is not None:
                    utime = int(status[H["utime"]])
            self.iface.lcm.Publish(COMMAND_CHANNEL, encode_command(utime, np.zeros(NUM_JOINTS), RELEASE))
        except Exception:  # noqa: BLE001 - the run's results matter more than this message
            pass


#: the share of a run's periods that may miss their deadline before the run counts as degraded
MISSED_LIMIT = 1e-3


def link_degradation(timing: dict) -> list[str]:
    """What the link did to a run: more than 0.1 % of its periods missed, the driver's holds,
    refused commands (the health check of :mod:`scara_drake.sim.health` sees only the filter and
    the controller)."""
    reasons = []
    if timing["missed_fraction"] is not None and timing["missed_fraction"] > MISSED_LIMIT:
        reasons.append(f"{timing['missed_periods']} of {timing['periods']} periods missed their deadline "
                       f"({100 * timing['missed_fraction']:.2f}% > {100 * MISSED_LIMIT:g}%)")
    if timing["driver_hold_events"]:
        reasons.append(f"the driver held the robot {timing['driver_hold_events']} time(s) "
                       f"({timing['hold_periods']} periods)")
    if timing["commands_refused"]:
        reasons.append(f"the driver refused {timing['commands_refused']} command(s)")
    return reasons


def _nan_to_none(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_nan_to_none(v) for v in value]
    return value


def control(scenario=None, *, lcm_url: str = DEFAULT_URL, lcm=None, controller=None, duration_s=None, out=None,
            wait_s: float = 10.0, driver_timeout_s: float = 0.04, figures: bool = True, progress=None, log=None,
            **overrides):
    """Run a scenario's controller (filter, controller, reference) against a robot's driver
    and write what ``simulate`` writes (result.npz, metrics.json with a ``timing`` section,
    scenario.yaml, figures) into ``out``. Returns (result, metrics); KeyboardInterrupt is
    raised after the results are written."""
    from scara_drake.base.io import atomic_savez, atomic_write_json, atomic_write_text, check_output_dir, results_folder
    from scara_drake.sim.closed_loop import build_closed_loop
    from scara_drake.sim.simulate import SIMULATE_OUTPUTS, SimulationResult

    if out is not None:
        check_output_dir(out)  # fail before the run, not after (written whole when it ends: io.results_folder)
    if lcm is None:
        lcm = open_lcm(lcm_url, in_process=False)
    loop = build_closed_loop(scenario, controller=controller, hardware="lcm", lcm_url=lcm, lcm_wait_s=wait_s,
                             **overrides)
    sc = loop.scenario
    duration = duration_s or sc.duration_s or loop.trajectory.duration or 10.0
    if hasattr(loop.controller, "check_feasible"):
        loop.controller.check_feasible(loop.x0)
    if hasattr(loop.estimator, "check_theta"):
        loop.estimator.check_theta(loop.x0)
    run = LcmRun(loop, duration, driver_timeout_s=driver_timeout_s, log=log)
    n_asked = run.n_total
    interrupted = None
    try:
        run.run(progress=progress)
    except KeyboardInterrupt as err:
        interrupted = err
    simulator, logs, timing, n = run.simulator, run.logs, run.timing, run.periods
    context = simulator.get_context()
    kept = logs.result(n)
    n = len(kept["t"])
    config = {**sc.to_dict(), "controller": loop.controller_label, "reference": loop.trajectory.name,
              "duration_s": n * sc.Ts, "hardware": "lcm", "lcm_url": loop.station.lcm.get_lcm_url()}
    if loop.unrecorded:
        config["not_rerunnable"] = loop.unrecorded
    result = SimulationResult(**kept, counters=loop.counters(context), wall_time_s=timing.wall_s, config=config,
                              periods=n, scenario_yaml=loop.scenario_yaml(max(n, 1) * sc.Ts),
                              events=loop.trajectory.events())
    metrics = result.metrics() if n > 1 else {"config": config}
    metrics["timing"] = {**timing.summary(), "duration_asked_s": n_asked * sc.Ts}
    link = link_degradation(metrics["timing"])
    if link:
        metrics["degraded"] = True
        metrics["degraded_reasons"] = list(metrics.get("degraded_reasons") or []) + link
    metrics = _nan_to_none(metrics)
    if out is not None:
        out = Path(out)
        with results_folder(out, SIMULATE_OUTPUTS):  # replaced whole (io.py), or by the caller's
            atomic_savez(out / "result.npz", t=result.t, x=result.x, x_hat=result.x_hat, x_ref=result.x_ref,
                         u=result.u, V=result.V)
            atomic_write_json(out / "metrics.json", metrics)
            atomic_write_text(out / "scenario.yaml", result.scenario_yaml)
            if figures and n > 1:
                from scara_drake.sim.plots import plot_result

                plot_result(result, out)
    if interrupted is not None:
        interrupted.control_result = (result, metrics)  # for the caller that reports them
        raise interrupted
    return result, metrics
