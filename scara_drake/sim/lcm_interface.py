"""The SCARA behind an LCM driver: the message layout, and the controller's side of the link.

A robot's driver (``scara-drake driver`` simulates one, :mod:`scara_drake.sim.driver`) publishes an
``lcmt_scara_status`` on ``SCARA_STATUS`` every period and applies the ``lcmt_scara_command``
it receives on ``SCARA_COMMAND`` (the messages are defined by the ``.lcm`` files of
:mod:`scara_drake.sim.lcmtypes`; docs/LCM.md documents the fields, units, rates and the driver's
rules). As Drake's hardware stations do, the controller's side swaps the simulated station for
:class:`ScaraLcmInterface`, a Diagram with the station's ports (input ``u``; outputs ``y``,
``u_applied``, and ``x``, the robot's true state when a simulated driver sends it), built from
Drake's ``LcmInterfaceSystem``, ``LcmSubscriberSystem`` and ``LcmPublisherSystem``; so
``build_closed_loop(scenario, hardware="lcm")`` runs the filter and the controllers unchanged.

:func:`scara_drake.sim.lcm_control.control` (``scara-drake control``) runs that diagram status by status, as Drake's
``LcmDrivenLoop`` does in C++: it blocks on the LCM socket until the next status arrives, makes
it the subscriber's state, advances the diagram to its instant (the filter and the controller
update there) and to the command's publication just after. The controller's clock is the
driver's: the statuses pace it, so it runs in real time without the Simulator's own pacing
(which sleeps without reading the LCM, so a status would wait up to a period before the
diagram saw it). ``Simulator(loop.diagram)`` with a ``target_realtime_rate`` also runs, but its
commands then answer statuses a period or two old.

Per status the controller's Python work is the status decode (one ``struct`` unpack), one
output calculation that copies it into a vector (split by a C++ ``Demultiplexer``), the
filter's and the controller's updates, and the command encode: no Python system is evaluated
more than once per status.
"""

from __future__ import annotations

import math
import struct
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcm
from pydrake.systems.framework import BasicVector, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem, LcmSubscriberSystem, SerializerInterface
from pydrake.systems.primitives import Demultiplexer

from scara_drake.base.errors import ConfigError
from scara_drake.sim.lcmtypes import DEFAULT_URL, check_lcm_url, lcmt_scara_command, lcmt_scara_status

STATUS_CHANNEL = "SCARA_STATUS"
COMMAND_CHANNEL = "SCARA_COMMAND"
NUM_JOINTS = 4
NUM_STATES = 8

# the status's state bits
HOLD, WAITING, WATCHDOG, RELEASED, MISSED, REFUSED, STOPPING, SIMULATED = (1 << i for i in range(8))
STATE_BITS = {"hold": HOLD, "waiting": WAITING, "watchdog": WATCHDOG, "released": RELEASED, "missed": MISSED,
              "refused": REFUSED, "stopping": STOPPING, "simulated": SIMULATED}
#: the command's flag: the controller stops, the driver holds at once
RELEASE = 1
#: why a driver refused a command (the status's ``refusal``)
REFUSALS = {0: "none", 1: "malformed", 2: "wrong size", 3: "not finite", 4: "beyond the effort limit",
            5: "answers a status not published yet"}
MALFORMED, WRONG_SIZE, NOT_FINITE, BEYOND_LIMIT, FROM_THE_FUTURE = 1, 2, 3, 4, 5

# ------------------------------------------------------------------ the status as a vector
#: the status as one float vector (integers up to 2^53 are exact in a double: 285 years of us)
STATUS_HEADER = ("utime", "period_us", "state", "refusal", "answered_utime", "round_trip_us", "commands_received",
                 "commands_refused", "missed_periods", "hold_events")
STATUS_PARTS = {"status": len(STATUS_HEADER), "y": NUM_JOINTS, "u_commanded": NUM_JOINTS, "u_applied": NUM_JOINTS,
                "simulated": 1, "x": NUM_STATES}
STATUS_SIZE = sum(STATUS_PARTS.values())
H = {name: i for i, name in enumerate(STATUS_HEADER)}
_OFFSET = {}
_at = 0
for _name, _size in STATUS_PARTS.items():
    _OFFSET[_name] = slice(_at, _at + _size)
    _at += _size
Y, U_COMMANDED, U_APPLIED, X = _OFFSET["y"], _OFFSET["u_commanded"], _OFFSET["u_applied"], _OFFSET["x"]
SIM = _OFFSET["simulated"].start

_FP_STATUS = lcmt_scara_status._get_packed_fingerprint()
_FP_COMMAND = lcmt_scara_command._get_packed_fingerprint()
# the wire layout for 4 joints, with and without the true state (tests/test_lcm.py checks it
# against lcmt_scara_status.encode())
_HEAD = ">8sqiiiqiqqqqi4d4d4di"
_STATUS_SIM = struct.Struct(_HEAD + "8d")
_STATUS_REAL = struct.Struct(_HEAD)
_COMMAND = struct.Struct(">8sqii4d")
_UTIME = struct.Struct(">q")


def empty_status() -> np.ndarray:
    """A status vector before any was received: utime -1, NaN measurements."""
    v = np.full(STATUS_SIZE, np.nan)
    v[: len(STATUS_HEADER)] = 0.0
    v[H["utime"]] = v[H["answered_utime"]] = v[H["round_trip_us"]] = -1.0
    v[H["state"]] = HOLD | WAITING
    v[SIM] = 0.0
    return v


def encode_status(v) -> bytes:
    """The bytes of the lcmt_scara_status of a status vector (4 joints; the true state sent
    when ``v[SIM]`` is set)."""
    values = v.tolist() if hasattr(v, "tolist") else list(v)
    head = [int(x) for x in values[:10]]
    if values[SIM]:
        return _STATUS_SIM.pack(_FP_STATUS, *head, NUM_JOINTS, *values[10:22], NUM_STATES, *values[23:31])
    return _STATUS_REAL.pack(_FP_STATUS, *head, NUM_JOINTS, *values[10:22], 0)


def decode_status(data: bytes) -> np.ndarray | None:
    """The status vector of an lcmt_scara_status's bytes; None if they are not one of 4 joints
    (a wrong fingerprint, truncated, another size). Without a true state, ``x`` holds the
    measured positions and NaN velocities."""
    n = len(data)
    if n == _STATUS_SIM.size and data[:8] == _FP_STATUS:
        fields = _STATUS_SIM.unpack(data)
        if fields[11] != NUM_JOINTS or fields[24] != NUM_STATES:
            return None
        return np.array(fields[1:11] + fields[12:24] + (1.0,) + fields[25:])
    if n == _STATUS_REAL.size and data[:8] == _FP_STATUS:
        fields = _STATUS_REAL.unpack(data)
        if fields[11] != NUM_JOINTS or fields[24] != 0:
            return None
        nan = math.nan
        y = fields[12:16]
        return np.array(fields[1:11] + fields[12:24] + (0.0, *y, nan, nan, nan, nan))  # x in [q; v]
    return None


# ------------------------------------------------------------------ the command as a vector
#: the command as one vector: what a driver decoded (``seq`` counts the messages decoded,
#: ``malformed`` is 1 for bytes that are not an lcmt_scara_command), then the message
COMMAND_FIELDS = ("seq", "malformed", "utime", "flags", "num_joints")
COMMAND_SIZE = len(COMMAND_FIELDS) + NUM_JOINTS
C = {name: i for i, name in enumerate(COMMAND_FIELDS)}
TORQUE = slice(len(COMMAND_FIELDS), COMMAND_SIZE)


def encode_command(utime: int, torque, flags: int = 0) -> bytes:
    """The bytes of an lcmt_scara_command of 4 joints."""
    return _COMMAND.pack(_FP_COMMAND, int(utime), int(flags), NUM_JOINTS, *torque)


def decode_command(data: bytes, seq: int = 0) -> np.ndarray:
    """The command vector of bytes received: a command of another size keeps its
    ``num_joints`` and NaN torques; bytes that are not an lcmt_scara_command have
    ``malformed`` = 1."""
    if len(data) == _COMMAND.size and data[:8] == _FP_COMMAND:
        fields = _COMMAND.unpack(data)
        if fields[3] == NUM_JOINTS:
            return np.array((seq, 0.0) + fields[1:])
    nan = math.nan
    try:  # another size, or not a command at all
        message = lcmt_scara_command.decode(data)
    except ValueError:
        return np.array([seq, 1.0, nan, nan, nan, nan, nan, nan, nan])
    return np.array([seq, 0.0, message.utime, message.flags, message.num_joints, nan, nan, nan, nan])


def check_command(v, latest_utime: float, effort_limit) -> int:
    """Why a driver refuses the command vector ``v`` (0: it may be applied): malformed bytes,
    another number of joints, a torque that is not finite or beyond the effort limit, or an
    answer to a status later than ``latest_utime`` (the newest the driver published).
    ``effort_limit``: 4 floats (plain Python: this runs for every message)."""
    if v[1]:  # malformed
        return MALFORMED
    if v[4] != NUM_JOINTS:
        return WRONG_SIZE
    for tau, limit in zip(v[5:9], effort_limit):
        if not math.isfinite(tau):
            return NOT_FINITE
        if abs(tau) > limit:
            return BEYOND_LIMIT
    if v[2] > latest_utime:
        return FROM_THE_FUTURE
    return 0


def describe_state(state: int) -> str:
    """A status's ``state`` in words: ``running`` or ``hold``, then the other bits set
    (``hold, watchdog, simulated``)."""
    names = [name for name, bit in STATE_BITS.items() if int(state) & bit]
    if not int(state) & HOLD:
        names.insert(0, "running")
    return ", ".join(names)


# ------------------------------------------------------------------ URLs
def open_lcm(url: str, *, what: str = "--lcm", in_process: bool = False, check: bool = True) -> DrakeLcm:
    """A DrakeLcm on ``url`` (checked by :func:`check_lcm_url`); with ``check``, after a
    message it published to itself came back within 0.5 s (multicast may be unavailable on
    this machine's loopback: LCM then only prints to the console), else a ConfigError."""
    check_lcm_url(url, what=what, in_process=in_process)
    lcm = DrakeLcm(url)
    if check and url != "memq://":
        channel = f"SCARA_SELF_TEST_{id(lcm):x}_{time.monotonic_ns()}"
        got = []
        lcm.Subscribe(channel, got.append)
        deadline = time.monotonic() + 0.5
        while not got and time.monotonic() < deadline:
            lcm.Publish(channel, b"ping")
            lcm.HandleSubscriptions(50)
        if not got:
            raise ConfigError(f"{what} {url!r}: LCM cannot receive its own messages on this URL here (on Linux, "
                              "multicast on the loopback needs: sudo ip link set lo multicast on; sudo ip route add "
                              "224.0.0.0/4 dev lo)")
    return lcm


# ------------------------------------------------------------------ serializers
class StatusSerializer(SerializerInterface):
    """Status bytes <-> the status vector (:func:`decode_status`), held as a ``BasicVector``
    (its value is copied in C++ by the subscriber's updates; a Python object would be deep
    copied). Bytes that are not a status of this robot give NaN measurements (the filter
    rejects NaN channels) and utime -2: never an exception inside the simulator."""

    def __init__(self):
        SerializerInterface.__init__(self)

    def CreateDefaultValue(self):  # noqa: N802 - Drake's spelling
        return AbstractValue.Make(BasicVector(empty_status()))

    def Deserialize(self, buffer, abstract_value):  # noqa: N802
        v = decode_status(bytes(buffer))
        if v is None:
            v = empty_status()
            v[H["utime"]] = -2.0
        abstract_value.get_mutable_value().SetFromVector(v)

    def Serialize(self, abstract_value):  # noqa: N802
        return encode_status(abstract_value.get_value().get_value())


def default_command() -> np.ndarray:
    """The command vector before any command: none (utime -1)."""
    v = np.full(COMMAND_SIZE, np.nan)
    v[C["seq"]], v[C["malformed"]], v[C["utime"]], v[C["flags"]], v[C["num_joints"]] = 0, 0, -1, 0, 0
    return v


class CommandSerializer(SerializerInterface):
    """Command bytes <-> the command vector (:func:`decode_command`; ``seq`` counts the
    messages this serializer decoded, so a system tells a new command from the last), held as
    a ``BasicVector``."""

    def __init__(self):
        SerializerInterface.__init__(self)
        self.decoded = 0

    def CreateDefaultValue(self):  # noqa: N802
        return AbstractValue.Make(BasicVector(default_command()))

    def Deserialize(self, buffer, abstract_value):  # noqa: N802
        self.decoded += 1
        abstract_value.get_mutable_value().SetFromVector(decode_command(bytes(buffer), self.decoded))

    def Serialize(self, abstract_value):  # noqa: N802
        v = abstract_value.get_value().get_value()
        return encode_command(v[C["utime"]], v[TORQUE], v[C["flags"]])


# ------------------------------------------------------------------ the controller's side
class StatusDecoder(LeafSystem):
    """The subscriber's status (abstract) as one vector ``sample`` (layout ``STATUS_PARTS``),
    computed once per status (its only prerequisite is the input)."""

    def __init__(self):
        super().__init__()
        self.set_name("status_decoder")
        port = self.DeclareAbstractInputPort("status", StatusSerializer().CreateDefaultValue())
        self._status = port
        self.DeclareVectorOutputPort("sample", BasicVector(STATUS_SIZE), self._calc,
                                     prerequisites_of_calc={port.ticket()})

    def _calc(self, context, output):
        output.SetFromVector(self._status.Eval(context).get_value())


class CommandEncoder(LeafSystem):
    """The torque ``u`` (4) as a command (abstract, the command vector) answering the status
    whose header is on ``status``."""

    def __init__(self):
        super().__init__()
        self.set_name("command_encoder")
        self._u = self.DeclareVectorInputPort("u", NUM_JOINTS)
        self._header = self.DeclareVectorInputPort("status", len(STATUS_HEADER))
        model = CommandSerializer().CreateDefaultValue()
        self.DeclareAbstractOutputPort("command", lambda: model.Clone(), self._calc)

    def _calc(self, context, output):
        v = np.zeros(COMMAND_SIZE)
        v[C["utime"]] = self._header.Eval(context)[H["utime"]]
        v[C["num_joints"]] = NUM_JOINTS
        v[TORQUE] = self._u.Eval(context)
        output.get_mutable_value().SetFromVector(v)


class _NoPayloadEvents:
    times = ()

    def apply(self, plant, plant_context, t):  # noqa: ARG002 - the station's signature
        return None


class ScaraLcmInterface(Diagram):
    """The robot behind an LCM driver, with the station's ports: input ``u`` (4, the torque
    command, published on ``SCARA_COMMAND`` just after each update of the controller: period
    Ts, offset ``publish_offset``); outputs ``y`` (the measured positions), ``u_applied`` (the
    torque the driver's actuators applied over the period ending at the status), ``x`` (the
    true state in Drake's [q; v], from a simulated driver; else the measured positions and
    NaN velocities), ``u_commanded`` and ``status`` (the status's header, ``STATUS_HEADER``).

    Handles: ``lcm`` (the DrakeLcm), ``subscriber``, ``publisher``, ``nominal_params``; the
    station's attributes that have no meaning here (``plant``, ``sensor``, ...) are None."""

    def __init__(self, lcm, Ts: float, *, nominal_params=None, q0=None, publish_offset=None, listener=None,
                 status_channel: str = STATUS_CHANNEL, command_channel: str = COMMAND_CHANNEL):
        super().__init__()
        self.lcm, self.Ts = lcm, float(Ts)
        self.publish_offset = 1e-3 * self.Ts if publish_offset is None else float(publish_offset)
        # pydrake's Subscribe cannot be undone: one listener per interface, for its whole life
        self.listener = listener if listener is not None else StatusListener(lcm, status_channel)
        self._serializers = (StatusSerializer(), CommandSerializer())  # alive as long as the systems
        builder = DiagramBuilder()
        interface = builder.AddNamedSystem("lcm", LcmInterfaceSystem(lcm))
        self.subscriber = builder.AddNamedSystem(
            "status_subscriber", LcmSubscriberSystem(status_channel, self._serializers[0], interface))
        decoder = builder.AddSystem(StatusDecoder())
        builder.Connect(self.subscriber.get_output_port(), decoder.GetInputPort("status"))
        split = builder.AddNamedSystem("status_split", Demultiplexer(list(STATUS_PARTS.values())))
        builder.Connect(decoder.GetOutputPort("sample"), split.get_input_port())
        encoder = builder.AddSystem(CommandEncoder())
        self.publisher = builder.AddNamedSystem(
            "command_publisher", LcmPublisherSystem(command_channel, self._serializers[1], interface,
                                                    publish_period=self.Ts, publish_offset=self.publish_offset))
        builder.Connect(encoder.GetOutputPort("command"), self.publisher.get_input_port())
        parts = list(STATUS_PARTS)
        builder.Connect(split.get_output_port(parts.index("status")), encoder.GetInputPort("status"))
        builder.ExportInput(encoder.GetInputPort("u"), "u")
        for name in ("y", "u_applied", "x", "u_commanded", "status"):
            builder.ExportOutput(split.get_output_port(parts.index(name)), name)
        builder.BuildInto(self)
        self.set_name("scara_lcm_interface")
        self.nominal_params, self.true_params = nominal_params, None
        self.q0 = None if q0 is None else np.asarray(q0, float)
        self.plant = self.scene_graph = self.sensor = self.visualizer = None
        self.joint_limits = self.actuators = None
        self.payload_schedule = _NoPayloadEvents()

    @property
    def diagram(self):
        return self

    def take_status(self, root_context) -> np.ndarray:
        """Make the newest status received the subscriber's state (its forced update) and
        return it (the status vector)."""
        context = self.subscriber.GetMyMutableContextFromRoot(root_context)
        self.subscriber.ExecuteForcedEvents(context, publish=False)
        return self.subscriber.get_output_port().Eval(context).get_value().copy()


def pause_gc() -> bool:
    """Collect, freeze what survives and stop Python's cyclic garbage collector for a real-time
    loop (a collection pauses the process for milliseconds). The loops of both sides make no
    cyclic garbage: measured, 2,000 periods of driver and controller left none to collect.
    Returns whether it was enabled (for :func:`resume_gc`)."""
    import gc

    enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    return enabled


def resume_gc(enabled: bool) -> None:
    import gc

    gc.unfreeze()
    if enabled:
        gc.enable()


#: a status this far behind the newest comes from another driver's clock [us]
BEHIND_US = 100_000
#: so many such statuses stop a run: two drivers publish on one URL
TWO_DRIVERS = 20


class StatusListener:
    """Every status arriving on ``channel``, by a plain subscription of ``lcm`` (besides the
    diagram's subscriber): the newest one's ``utime`` and arrival time (``time.perf_counter``),
    and with ``decode`` its vector (``latest``; a real-time loop leaves the decoding to the
    subscriber: one decode per status)."""

    def __init__(self, lcm, channel: str = STATUS_CHANNEL, *, decode: bool = False):
        self.lcm, self.channel, self.decode, self.count, self.bad = lcm, channel, decode, 0, 0
        self.latest, self.latest_utime, self.arrived = None, -math.inf, 0.0
        self.behind = 0
        self.arrivals = {}  # utime -> arrival, the last 16 statuses
        lcm.Subscribe(channel, self._on_message)

    def _on_message(self, data):  # never raises: LCM calls it from C
        try:
            arrived = time.perf_counter()
            if self.decode:
                v = decode_status(data)
                if v is None:
                    self.bad += 1
                    return
                self.latest, utime = v, v[H["utime"]]
            elif len(data) >= 16 and data[:8] == _FP_STATUS:
                utime = float(_UTIME.unpack_from(data, 8)[0])
            else:
                self.bad += 1
                return
            self.count += 1
            self.arrivals[utime] = arrived
            if len(self.arrivals) > 16:
                del self.arrivals[next(iter(self.arrivals))]
            if utime > self.latest_utime:
                self.latest_utime, self.arrived = utime, arrived
            elif utime < self.latest_utime - BEHIND_US:
                self.behind += 1  # a clock far behind the newest: another driver on these channels
        except Exception:  # noqa: BLE001 - a handler must not throw into LCM's C code
            self.bad += 1

    def wait_newer(self, utime: float, timeout_s: float) -> bool:
        """Pump the LCM until a status later than ``utime`` has arrived (True) or for
        ``timeout_s`` (False). Blocks on the socket, so the arrival is seen at once."""
        deadline = time.perf_counter() + timeout_s
        while self.latest_utime <= utime:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                return False
            self.lcm.HandleSubscriptions(max(1, min(int(remaining * 1000), 10)))
        return True

    def drain(self) -> None:
        """Handle every message already received, without waiting."""
        self.lcm.HandleSubscriptions(0)


def wait_for_status(listener: StatusListener, timeout_s: float) -> np.ndarray:
    """The first status a driver sends within ``timeout_s`` (its vector), else a ConfigError
    that says what to start."""
    listener.decode = True
    try:
        if not listener.wait_newer(-math.inf, timeout_s):
            raise ConfigError(f"no status on {listener.channel} from {listener.lcm.get_lcm_url()} within "
                              f"{timeout_s:g} s: start `scara-drake driver` (with the same --lcm URL) first")
        return listener.latest
    finally:
        listener.decode = False


def check_status_fits(status, Ts: float, *, what: str = "the driver") -> None:
    """Refuse a driver whose period is not the scenario's Ts."""
    period_us = int(status[H["period_us"]])
    if period_us != round(Ts * 1e6):
        raise ConfigError(f"{what} publishes every {period_us} us, the scenario's Ts is {Ts:g} s: run the driver "
                          f"with --rate-hz {1.0 / Ts:g}, or give the scenario Ts = {period_us * 1e-6:g}")


def add_lcm_interface(builder, scenario, x0, *, lcm=None, lcm_url: str | None = None, nominal_params=None,
                      wait_s: float = 10.0, in_process: bool = False):
    """The hook of ``build_closed_loop(hardware="lcm")``: add a :class:`ScaraLcmInterface` on
    ``lcm`` (or a new DrakeLcm on ``lcm_url``, default :data:`DEFAULT_URL`) and wait for the
    driver's first status; the loop starts from the measured state (positions measured, at
    rest) unless the scenario gives ``initial_q``. Returns (interface, x0, scenario), the
    scenario recording the positions it started from."""
    if lcm is None:
        lcm = open_lcm(lcm_url or DEFAULT_URL, what="lcm_url", in_process=in_process)
    listener = StatusListener(lcm)
    status = wait_for_status(listener, wait_s)
    check_status_fits(status, scenario.Ts)
    if scenario.initial_q is None:
        q = [float(v) for v in status[Y]]
        if not all(math.isfinite(v) for v in q):
            raise ConfigError(f"the driver's first status measures the positions {q}: not finite")
        scenario = scenario.replace(initial_q=q)
        x0 = np.zeros(8)
        x0[0::2] = q
    interface = builder.AddSystem(ScaraLcmInterface(lcm, scenario.Ts, nominal_params=nominal_params, q0=x0[0::2],
                                                    listener=listener))
    return interface, np.asarray(x0, float), scenario


# ------------------------------------------------------------------ the real-time loop
