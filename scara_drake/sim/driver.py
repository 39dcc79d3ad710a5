"""A simulated SCARA behind an LCM driver, in real time: what ``scara-drake driver`` runs.

The robot is the scenario's station (:class:`~scara_drake.sim.station.ScaraStation`: the plant,
its joint stops, actuators, sensor, payload, faults and disturbances). Around it, Drake's
``LcmInterfaceSystem``, an ``LcmSubscriberSystem`` of the commands, a :class:`CommandGate` (the
driver's rules: refusal, freshness, watchdog, safe hold) and an ``LcmPublisherSystem`` of the
status built by :class:`StatusBuilder` (docs/LCM.md: channels, fields, units, rules).

Timing, per period k of Ts (the status rate, 1 kHz by default):

* the status of instant t_k leaves on the wall-clock grid (one period after the previous);
* the driver then waits, reading the LCM, for the command that answers it (it echoes the
  status's ``utime``), for at most :data:`ANSWER_WINDOW` of the period;
* it integrates the period [t_k, t_k+1) with that command, or, when none came in time, with
  the last valid one (a *missed* period), or with its safe hold when the last valid command
  answers a status ``watchdog`` or more older (the watchdog) or released the robot;
* it sleeps until the grid's next instant and publishes the status of t_k+1.

So a command answering the status of t_k acts on [t_k, t_k+1), as in the simulation of one
process (a robot without transport delay: the simulated robot waits, up to the window, for its
controller, and a late command costs tracking, not correctness). A robot's own delay is the
scenario's ``robot.actuation_delay_s``. The Simulator's ``target_realtime_rate`` is not used:
its pacing sleeps without reading the LCM; the loop keeps the grid itself.

Before its first command the robot is braked and its clock stands still at t = 0 (status
state ``waiting``): the scenario's time (its faults, disturbances, payload events, noise
samples) starts at the first valid command at most half the watchdog old. The hold is zero torque
plus viscous damping on the shoulder, elbow and wrist (time constant :data:`HOLD_TIME_S` at
the starting pose) and a brake on the quill (a stiff spring-damper about the height it engaged
at, :data:`BRAKE_OMEGA`, plus the quill's nominal weight), computed each period from the
measured state; a valid command at most half the watchdog old ends it (the hysteresis keeps a
late controller from toggling the hold every period).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem, TriggerType
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem, LcmSubscriberSystem
from pydrake.systems.primitives import ConstantVectorSource

from scara_drake.base import interrupts
from scara_drake.base.errors import ConfigError
from scara_drake.robot.model import ScaraModel
from scara_drake.robot.parameters import ScaraParameters
from scara_drake.sim.lcm_interface import (
    COMMAND_CHANNEL,
    DEFAULT_URL,
    HOLD,
    MISSED,
    NUM_JOINTS,
    REFUSED,
    RELEASE,
    RELEASED,
    SIM,
    SIMULATED,
    STATUS_CHANNEL,
    STATUS_SIZE,
    STOPPING,
    TORQUE,
    U_APPLIED,
    U_COMMANDED,
    WAITING,
    WATCHDOG,
    C,
    CommandSerializer,
    H,
    StatusSerializer,
    X,
    Y,
    check_command,
    decode_command,
    open_lcm,
    pause_gc,
    resume_gc,
)

#: the part of a period a command has to arrive in: the rest is the driver's (its step)
ANSWER_WINDOW = 0.8
#: the hold's damping of the revolute joints: M_ii (at the starting pose) / HOLD_TIME_S
HOLD_TIME_S = 0.05
#: the quill brake's natural frequency with the quill's nominal mass [rad/s] (critically damped)
BRAKE_OMEGA = 100.0
#: the default watchdog: a hold when the last valid command answers a status this old [s]
WATCHDOG_S = 0.010

# the gate's modes
RUNNING, WAITING_MODE, WATCHDOG_HOLD, RELEASED_HOLD = 0, 1, 2, 3
#: what the driver's loop tells its diagram every period (the exported input ``link``)
LINK = ("utime", "answered_utime", "round_trip_us", "commands_received", "commands_refused", "refusal",
        "refused_now", "stopping")
L = {name: i for i, name in enumerate(LINK)}
#: the gate's bookkeeping (its second discrete state, output ``info``)
GATE = ("mode", "last_seq", "valid_utime", "valid_flags", "t1", "t2", "t3", "t4", "brake_q3", "missed_periods",
        "hold_events", "missed_now", "applied_utime")
G = {name: i for i, name in enumerate(GATE)}
VALID_TORQUE = slice(G["t1"], G["t4"] + 1)


class CommandGate(LeafSystem):
    """The driver's rules, once per period (a periodic update at Ts): the torque held over the
    next period (output ``u``, a state: no Python on the integrator's path).

    Inputs: ``command`` (the subscriber's newest command, :class:`CommandSerializer`'s vector),
    ``plant_state`` (8, Drake's order: the drives' own measurement, for the hold), ``link``
    (``LINK``: the utime of the status of this instant, from the loop). Output ``info``:
    ``GATE``.

    A command is refused (never applied; the loop counts it) when :func:`check_command` says
    so; the newest valid one is kept. At instant t_k, with ``age`` = utime(t_k) - the utime the
    kept command answers: a release holds at once; running, age 0 (the answer to this
    instant's status) applies it, 0 < age < watchdog applies it too (a *missed* period: the
    answer came late), age >= watchdog holds (the watchdog); waiting or holding, a command
    with age <= watchdog / 2 (re)starts (the hysteresis keeps a late controller from toggling
    the hold)."""

    def __init__(self, nominal: ScaraParameters, Ts: float, watchdog_s: float = WATCHDOG_S, q0=None):
        super().__init__()
        self.set_name("command_gate")
        self.limit = np.asarray(nominal.effort_limit, float)
        self.limits = self.limit.tolist()
        self.watchdog_us = round(watchdog_s * 1e6)
        self.resume_us = self.watchdog_us // 2
        model = ScaraModel(nominal)
        q0 = nominal.q_mid if q0 is None else np.asarray(q0, float)
        mass = np.diag(model.mass_matrix(q0))
        self.damping = mass / HOLD_TIME_S
        self.quill_mass = float(mass[2])
        self.quill_weight = float(model.gravity(q0)[2])
        self.brake_k = self.quill_mass * BRAKE_OMEGA**2
        self.brake_d = 2.0 * self.quill_mass * BRAKE_OMEGA
        self._command = self.DeclareAbstractInputPort("command", CommandSerializer().CreateDefaultValue())
        self._plant_state = self.DeclareVectorInputPort("plant_state", 8)
        self._link = self.DeclareVectorInputPort("link", len(LINK))
        self._torque = self.DeclareDiscreteState(NUM_JOINTS)
        initial = np.zeros(len(GATE))
        initial[G["mode"]], initial[G["valid_utime"]], initial[G["applied_utime"]] = WAITING_MODE, -1, -1
        self._gate = self.DeclareDiscreteState(initial)
        self.DeclareStateOutputPort("u", self._torque)
        self.DeclareStateOutputPort("info", self._gate)
        self.DeclarePeriodicDiscreteUpdateEvent(Ts, 0.0, self._update)

    def hold_torque(self, x_drake, brake_q3: float) -> np.ndarray:
        q, v = x_drake[:4], x_drake[4:]
        tau = -self.damping * v
        tau[2] = self.quill_weight + self.brake_k * (brake_q3 - q[2]) - self.brake_d * v[2]
        return np.clip(tau, -self.limit, self.limit)

    def _update(self, context, discrete_state):
        g = context.get_discrete_state(self._gate).get_value().tolist()
        utime = self._link.Eval(context)[L["utime"]]
        command = self._command.Eval(context).get_value()
        if command[C["seq"]] != g[G["last_seq"]]:
            command = command.tolist()
            g[G["last_seq"]] = command[C["seq"]]
            if check_command(command, utime, self.limits) == 0:
                g[G["valid_utime"]], g[G["valid_flags"]] = command[C["utime"]], command[C["flags"]]
                g[VALID_TORQUE] = command[TORQUE]
        mode = int(g[G["mode"]])
        have = g[G["valid_utime"]] >= 0
        age = utime - g[G["valid_utime"]] if have else math.inf
        if have and int(g[G["valid_flags"]]) & RELEASE:
            new_mode = RELEASED_HOLD if mode != WAITING_MODE else mode
        elif mode == RUNNING:
            new_mode = RUNNING if age < self.watchdog_us else WATCHDOG_HOLD
        else:  # waiting or holding: a command at most half the watchdog old (re)starts
            new_mode = RUNNING if age <= self.resume_us else mode
        if new_mode != RUNNING and mode == RUNNING:
            g[G["hold_events"]] += 1
        x = None
        if new_mode != RUNNING and mode in (RUNNING, WAITING_MODE):
            x = self._plant_state.Eval(context)
            g[G["brake_q3"]] = float(x[2])
        g[G["mode"]] = new_mode
        if new_mode == RUNNING:
            torque = g[VALID_TORQUE]
            g[G["missed_now"]] = 1.0 if age > 0 else 0.0
            g[G["missed_periods"]] += g[G["missed_now"]]
            g[G["applied_utime"]] = g[G["valid_utime"]]
        else:
            torque = self.hold_torque(self._plant_state.Eval(context) if x is None else x, g[G["brake_q3"]])
            g[G["missed_now"]] = 0.0
            g[G["applied_utime"]] = -1
        discrete_state.get_mutable_vector(self._torque).SetFromVector(torque)
        discrete_state.get_mutable_vector(self._gate).SetFromVector(g)

    def mode(self, context) -> int:
        return int(context.get_discrete_state(self._gate).get_value()[G["mode"]])


class StatusBuilder(LeafSystem):
    """The status of this instant (abstract: the status vector of
    :mod:`scara_drake.sim.lcm_interface`) from the station's ``y``, ``u_applied``, ``x``, the
    gate's ``info`` and held torque, and the loop's ``link``; evaluated only when the status
    is published."""

    def __init__(self, period_us: int):
        super().__init__()
        self.set_name("status_builder")
        self.period_us = int(period_us)
        self._y = self.DeclareVectorInputPort("y", NUM_JOINTS)
        self._applied = self.DeclareVectorInputPort("u_applied", NUM_JOINTS)
        self._x = self.DeclareVectorInputPort("x", 8)
        self._info = self.DeclareVectorInputPort("info", len(GATE))
        self._commanded = self.DeclareVectorInputPort("u_commanded", NUM_JOINTS)
        self._link = self.DeclareVectorInputPort("link", len(LINK))
        model = StatusSerializer().CreateDefaultValue()
        self.DeclareAbstractOutputPort("status", lambda: model.Clone(), self._calc)

    def _calc(self, context, output):
        link, info = self._link.Eval(context), self._info.Eval(context)
        mode = int(info[G["mode"]])
        state = SIMULATED
        if mode != RUNNING:
            state |= HOLD
        state |= {WAITING_MODE: WAITING, WATCHDOG_HOLD: WATCHDOG, RELEASED_HOLD: RELEASED}.get(mode, 0)
        if info[G["missed_now"]]:
            state |= MISSED
        if link[L["refused_now"]]:
            state |= REFUSED
        if link[L["stopping"]]:
            state |= STOPPING
        v = np.empty(STATUS_SIZE)
        v[H["utime"]], v[H["period_us"]], v[H["state"]] = link[L["utime"]], self.period_us, state
        v[H["refusal"]] = link[L["refusal"]]
        v[H["answered_utime"]], v[H["round_trip_us"]] = link[L["answered_utime"]], link[L["round_trip_us"]]
        v[H["commands_received"]], v[H["commands_refused"]] = link[L["commands_received"]], link[L["commands_refused"]]
        v[H["missed_periods"]], v[H["hold_events"]] = info[G["missed_periods"]], info[G["hold_events"]]
        v[Y], v[U_COMMANDED], v[U_APPLIED] = self._y.Eval(context), self._commanded.Eval(context), \
            self._applied.Eval(context)
        v[SIM] = 1.0
        v[X] = self._x.Eval(context)
        output.get_mutable_value().SetFromVector(v)


@dataclass
class DriverReport:
    """What a driver run did (``Driver.report()``)."""

    periods: int
    commanded_periods: int
    missed_periods: int
    hold_events: int
    commands_received: int
    commands_refused: int
    overruns: int
    round_trip_ms: dict
    step_ms: dict
    stopped_by: str


class _Histogram:
    """Durations in 10 us bins up to 1 s (a driver may run for days: no list of every value)."""

    def __init__(self):
        self.counts = np.zeros(100_001, dtype=np.int64)
        self.max = 0.0

    def add(self, seconds: float) -> None:
        self.counts[min(int(seconds * 1e5), 100_000)] += 1
        self.max = max(self.max, seconds)

    def summary(self) -> dict:
        n = int(self.counts.sum())
        if n == 0:
            return {"count": 0, "median": None, "p99": None, "max": None}
        cumulative = np.cumsum(self.counts)

        def quantile(q):  # the bin's upper edge: never below the true value
            return float((np.searchsorted(cumulative, q * n) + 1) * 0.01)

        return {"count": n, "median": quantile(0.5), "p99": quantile(0.99), "max": self.max * 1e3}


class Driver:
    """The simulated robot's driver (the module's docstring): the diagram, its simulator and
    the real-time loop (:meth:`run`). :meth:`publish_status`, :meth:`answered` and
    :meth:`step` are the loop's parts, for a test that runs a driver and a controller in one
    process (``memq://``) without a clock."""

    def __init__(self, scenario, *, lcm=None, lcm_url: str = DEFAULT_URL, watchdog_s: float = WATCHDOG_S,
                 horizon_s: float | None = None, in_process: bool = False):
        from scara_drake.sim.closed_loop import initial_state, reference_trajectory
        from scara_drake.sim.station import ScaraStation

        self.scenario = scenario
        self.Ts = scenario.Ts
        self.period_us = round(self.Ts * 1e6)
        if abs(self.period_us * 1e-6 - self.Ts) > 1e-12 * self.Ts + 1e-15:
            raise ConfigError(f"Ts = {self.Ts!r} s: a driver's period is a whole number of microseconds")
        if not 0 < watchdog_s <= 10.0:
            raise ConfigError(f"watchdog = {watchdog_s!r} s: must be within (0, 10] s")
        self.lcm = lcm if lcm is not None else open_lcm(lcm_url, in_process=in_process)
        nominal = ScaraParameters.from_urdf(scenario.robot.urdf)
        trajectory = reference_trajectory(scenario.reference, scenario)
        self.x0 = initial_state(scenario, trajectory)
        self.nominal = nominal

        builder = DiagramBuilder()
        station = builder.AddSystem(ScaraStation(scenario, q0=self.x0[0::2], nominal_params=nominal,
                                                 horizon_s=horizon_s))
        interface = builder.AddNamedSystem("lcm", LcmInterfaceSystem(self.lcm))
        self._serializers = (CommandSerializer(), StatusSerializer())  # alive as long as the systems
        self.subscriber = builder.AddNamedSystem(
            "command_subscriber", LcmSubscriberSystem(COMMAND_CHANNEL, self._serializers[0], interface))
        gate = builder.AddSystem(CommandGate(nominal, self.Ts, watchdog_s, q0=self.x0[0::2]))
        builder.Connect(self.subscriber.get_output_port(), gate.GetInputPort("command"))
        builder.Connect(station.GetOutputPort("plant_state"), gate.GetInputPort("plant_state"))
        builder.Connect(gate.GetOutputPort("u"), station.GetInputPort("u"))
        status = builder.AddSystem(StatusBuilder(self.period_us))
        for name in ("y", "u_applied", "x"):
            builder.Connect(station.GetOutputPort(name), status.GetInputPort(name))
        builder.Connect(gate.GetOutputPort("info"), status.GetInputPort("info"))
        builder.Connect(gate.GetOutputPort("u"), status.GetInputPort("u_commanded"))
        self.publisher = builder.AddNamedSystem(
            "status_publisher", LcmPublisherSystem(STATUS_CHANNEL, self._serializers[1], interface,
                                                   publish_triggers={TriggerType.kForced}, publish_period=0.0))
        builder.Connect(status.GetOutputPort("status"), self.publisher.get_input_port())
        link = builder.AddNamedSystem("link", ConstantVectorSource(np.zeros(len(LINK))))
        builder.Connect(link.get_output_port(), gate.GetInputPort("link"))
        builder.Connect(link.get_output_port(), status.GetInputPort("link"))
        self.diagram = builder.Build()
        self.diagram.set_name("scara_driver")
        self.station, self.gate = station, gate

        self.context = self.diagram.CreateDefaultContext()
        schedule = station.payload_schedule
        if any(t <= 0.0 for t in schedule.times):
            schedule.apply(station.plant, station.plant.GetMyMutableContextFromRoot(self.context), 0.0)
        self.simulator = Simulator(self.diagram, self.context)
        ApplySimulatorConfig(scenario.simulator_config, self.simulator)
        self.simulator.set_target_realtime_rate(0.0)  # the loop keeps the wall-clock grid
        self.simulator.Initialize()
        # the parameter is fetched mutable every time: that is what invalidates its dependents
        self._link_source, self._link_context = link, link.GetMyMutableContextFromRoot(self.context)
        self._pub_context = self.publisher.GetMyContextFromRoot(self.context)
        self._sub_context = self.subscriber.GetMyMutableContextFromRoot(self.context)
        self._gate_context = gate.GetMyContextFromRoot(self.context)

        # the link: every command message, stamped on arrival (a second subscription)
        self.link = np.zeros(len(LINK))
        self.link[L["answered_utime"]] = self.link[L["round_trip_us"]] = -1
        self.utime = 0  # of the newest status published
        self._published = {}  # utime -> perf_counter of its publication (the last 64)
        self._answered = set()
        self.answered_now = False  # a valid command answering the newest status arrived
        self.newest_valid = -1  # the newest status a valid command answered
        self.started = False
        self.periods = 0  # statuses published
        self.commanded_periods = 0  # periods integrated
        self.overruns = 0
        self.round_trips = _Histogram()
        self.step_times = _Histogram()
        self.lcm.Subscribe(COMMAND_CHANNEL, self._on_command)

    # ---------------------------------------------------------------- the loop's parts
    def _on_command(self, data) -> None:  # called by LCM's C code: must not raise
        try:
            arrived = time.perf_counter()
            self.link[L["commands_received"]] += 1
            v = decode_command(data)
            reason = check_command(v.tolist(), self.utime, self.gate.limits)
            if reason:
                self.link[L["commands_refused"]] += 1
                self.link[L["refusal"]] = reason
                self.link[L["refused_now"]] = 1
                return
            utime = int(v[C["utime"]])
            self.newest_valid = max(self.newest_valid, utime)
            published = self._published.get(utime)
            if published is not None and utime not in self._answered:
                self._answered.add(utime)
                self.link[L["answered_utime"]] = utime
                self.link[L["round_trip_us"]] = round((arrived - published) * 1e6)
                self.round_trips.add(arrived - published)
            if utime == self.utime:
                self.answered_now = True
        except Exception:  # noqa: BLE001 - an exception must not cross LCM's C code
            self.link[L["commands_refused"]] += 1
            self.link[L["refusal"]] = 1

    def publish_status(self, utime: int, *, stopping: bool = False) -> None:
        """Publish the status of the current instant with ``utime`` (the loop's clock)."""
        self.utime = int(utime)
        self.answered_now = False
        self.link[L["utime"]] = self.utime
        self.link[L["stopping"]] = float(stopping)
        self._link_source.get_mutable_source_value(self._link_context).SetFromVector(self.link)
        self.link[L["refused_now"]] = 0
        self.publisher.ForcedPublish(self._pub_context)
        now = time.perf_counter()
        self._published[self.utime] = now
        stale = self.utime - 64 * self.period_us
        self._published.pop(stale, None)
        self._answered.discard(stale)
        self.periods += 1

    def answered(self) -> bool:
        """A valid command answering the newest status has arrived."""
        return self.answered_now

    def can_start(self) -> bool:
        """A valid command at most half the watchdog old has arrived: the robot's clock may start."""
        return self.newest_valid >= 0 and self.utime - self.newest_valid <= self.gate.resume_us

    def step(self) -> None:
        """Integrate one period with the gate's decision (the first call starts the robot's clock)."""
        start = time.perf_counter()
        self.started = True
        self.subscriber.ExecuteForcedEvents(self._sub_context, publish=False)  # the newest command
        t = self.context.get_time()
        t_next = (round(t / self.Ts) + 1) * self.Ts
        schedule = self.station.payload_schedule
        plant = self.station.plant
        for t_event in schedule.times:
            if t < t_event <= t_next:
                self.simulator.AdvanceTo(t_event)
                schedule.apply(plant, plant.GetMyMutableContextFromRoot(self.context), t_event)
        self.simulator.AdvanceTo(t_next)
        self.commanded_periods += 1
        self.step_times.add(time.perf_counter() - start)

    def mode(self) -> int:
        return self.gate.mode(self._gate_context)

    def _pump_until(self, deadline: float, *, until_answered: bool) -> None:
        lcm = self.lcm
        while not (until_answered and self.answered_now):
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                return
            if until_answered and remaining >= 5e-4:
                lcm.HandleSubscriptions(1)  # returns as soon as a message is handled
            else:
                lcm.HandleSubscriptions(0)
                if not (until_answered and self.answered_now):
                    time.sleep(min(remaining, 5e-5 if until_answered else remaining))

    def run(self, duration_s: float | None = None, log=None) -> DriverReport:
        """The real-time loop (the module's docstring), for ``duration_s`` of the driver's clock
        (None: until Ctrl-C or SIGTERM, which end it after a last status saying so)."""
        Ts = self.Ts
        total = None if duration_s is None else int(round(duration_s / Ts))
        b = 0
        stopped_by = "duration"
        last_mode = self.mode()
        paused = pause_gc()
        origin = time.perf_counter()
        self.publish_status(0)
        try:
            while total is None or b < total:
                self._pump_until(origin + (b + ANSWER_WINDOW) * Ts, until_answered=True)
                if self.started or self.can_start():
                    self.step()
                b += 1
                mode = self.mode()
                if log is not None and mode != last_mode:
                    log(self._describe_change(last_mode, mode, b))
                last_mode = mode
                due = origin + b * Ts
                now = time.perf_counter()
                if now > due + 2 * Ts:  # far behind the grid: start a new one from here
                    self.overruns += 1
                    origin += now - due
                elif now < due:
                    self._pump_until(due, until_answered=False)
                self.publish_status(b * self.period_us)
                interrupts.check()  # a Ctrl-C or SIGTERM lost in a C++ callback (interrupts.py)
        except KeyboardInterrupt:
            interrupts.clear()  # handled here: the driver stops after a last status saying so
            stopped_by = "interrupted"
        finally:
            resume_gc(paused)
        b += 1
        self.publish_status(b * self.period_us, stopping=True)
        return self.report(stopped_by)

    def _describe_change(self, old: int, new: int, b: int) -> str:
        t = self.context.get_time()
        what = {RUNNING: "commanded", WATCHDOG_HOLD: f"hold: no fresh command for {self.gate.watchdog_us / 1e3:g} ms "
                "(watchdog)", RELEASED_HOLD: "hold: released by the controller", WAITING_MODE: "waiting"}[new]
        return f"driver t = {b * self.Ts:.3f} s (robot t = {t:.3f} s): {what}"

    def report(self, stopped_by: str = "") -> DriverReport:
        info = self.gate.GetOutputPort("info").Eval(self._gate_context)
        return DriverReport(
            periods=self.periods, commanded_periods=self.commanded_periods,
            missed_periods=int(info[G["missed_periods"]]), hold_events=int(info[G["hold_events"]]),
            commands_received=int(self.link[L["commands_received"]]),
            commands_refused=int(self.link[L["commands_refused"]]), overruns=self.overruns,
            round_trip_ms=self.round_trips.summary(), step_ms=self.step_times.summary(), stopped_by=stopped_by)
