"""The LCM driver interface (issue #26): the messages, the driver's rules, the controller's
side, in one process over ``memq://`` (no clock: driver and controller take turns) and across
two processes over loopback multicast.

Nothing here asserts a wall-clock time: the watchdog is checked on the driver's own clock
(the statuses' utime), which the driver advances one period per status whatever the machine's
load; the latencies of a real-time run are measured by ``scara-drake control`` and reported in
the README, not tested.
"""

import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
import types

import numpy as np
import pytest
from pydrake.lcm import DrakeLcm

from scara_drake.sim.lcm_control import LcmRun
from scara_drake.sim.lcm_interface import (
    BEYOND_LIMIT,
    COMMAND_CHANNEL,
    FROM_THE_FUTURE,
    HOLD,
    MALFORMED,
    MISSED,
    NOT_FINITE,
    RELEASE,
    RELEASED,
    SIMULATED,
    STATUS_CHANNEL,
    STOPPING,
    WAITING,
    WATCHDOG,
    WRONG_SIZE,
    H,
    decode_command,
    decode_status,
    encode_command,
    encode_status,
    open_lcm,
)
from scara_drake.sim.lcmtypes import (
    SOURCES,
    check_lcm_url,
    fingerprint,
    lcmt_scara_command,
    lcmt_scara_status,
    make_message_class,
    parse_lcm,
    struct_hash,
)
from scara_drake.sim.scenario import resolve_scenario

ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}


# ---------------------------------------------------------------------------- the messages
@pytest.mark.parametrize("name", ["lcmt_iiwa_command", "lcmt_iiwa_status", "lcmt_panda_status", "lcmt_robot_state",
                                  "lcmt_schunk_wsg_status"])
def test_the_hash_is_lcm_gens(name):
    """The fingerprint of Drake's packaged messages (made by lcm-gen) from their members."""
    import importlib

    cls = getattr(importlib.import_module(f"drake.{name}"), name)
    members = [(n, t, d[0] if d else None) for n, t, d in zip(cls.__slots__, cls.__typenames__, cls.__dimensions__)]
    assert fingerprint(members) == cls._get_packed_fingerprint()
    assert struct_hash(members) != 0


def test_the_layout_is_lcm_gens():
    """A class made here for lcmt_iiwa_command's members encodes Drake's bytes, and decodes them."""
    from drake import lcmt_iiwa_command

    members = [(n, t, d[0] if d else None) for n, t, d in zip(lcmt_iiwa_command.__slots__,
                                                               lcmt_iiwa_command.__typenames__,
                                                               lcmt_iiwa_command.__dimensions__)]
    ours, theirs = make_message_class("x", members)(), lcmt_iiwa_command()
    for m in (ours, theirs):
        m.utime, m.num_joints, m.joint_position, m.num_torques, m.joint_torque = -7, 2, [1.5, -2.0], 1, [3.25]
    assert ours.encode() == theirs.encode()
    back = type(ours).decode(theirs.encode())
    assert (back.utime, back.joint_position, back.joint_torque) == (-7, (1.5, -2.0), (3.25,))


@pytest.mark.parametrize("name", ["lcmt_scara_status", "lcmt_scara_command"])
def test_the_classes_are_their_lcm_files(name):
    cls = {"lcmt_scara_status": lcmt_scara_status, "lcmt_scara_command": lcmt_scara_command}[name]
    struct_name, members = parse_lcm((SOURCES / f"{name}.lcm").read_text())
    assert struct_name == name and cls._members == members
    assert cls._get_packed_fingerprint() == fingerprint(members)


def _status_vector(simulated=True):
    v = np.zeros(31)
    v[:10] = [123_000, 1000, HOLD | WATCHDOG | SIMULATED, 4, 122_000, 345, 17, 2, 5, 1]
    v[10:14] = [0.1, -0.2, 0.12, 0.3]
    v[14:18] = [1.0, -2.0, 24.5, 0.01]
    v[18:22] = [1.0, -2.0, 24.0, 0.01]
    v[22] = 1.0 if simulated else 0.0
    v[23:31] = np.arange(8) * 0.1 if simulated else np.nan
    return v


@pytest.mark.parametrize("simulated", [True, False], ids=["simulated", "real"])
def test_the_status_codec_is_the_class(simulated):
    v = _status_vector(simulated)
    m = lcmt_scara_status()
    (m.utime, m.period_us, m.state, m.refusal, m.answered_utime, m.round_trip_us, m.commands_received,
     m.commands_refused, m.missed_periods, m.hold_events) = (int(x) for x in v[:10])
    m.num_joints = 4
    m.joint_position_measured, m.joint_torque_commanded, m.joint_torque_applied = v[10:14], v[14:18], v[18:22]
    m.num_states = 8 if simulated else 0
    m.state_true = v[23:31] if simulated else []
    assert encode_status(v) == m.encode()
    back = decode_status(m.encode())
    if simulated:
        np.testing.assert_array_equal(back, v)
    else:  # without the true state, x is the measured positions and NaN velocities
        np.testing.assert_array_equal(back[:23], v[:23])
        np.testing.assert_array_equal(back[23:27], v[10:14])
        assert np.all(np.isnan(back[27:31]))


def test_bytes_that_are_not_a_status_decode_to_none():
    good = encode_status(_status_vector())
    for bad in (b"", good[:-1], good + b"x", b"\x00" * len(good), encode_command(1, np.zeros(4))):
        assert decode_status(bad) is None


def test_the_command_codec_is_the_class():
    m = lcmt_scara_command()
    m.utime, m.flags, m.num_joints, m.joint_torque = 5_000, RELEASE, 4, [1.0, -2.0, 30.0, 0.5]
    assert encode_command(5_000, [1.0, -2.0, 30.0, 0.5], RELEASE) == m.encode()
    v = decode_command(m.encode(), seq=9)
    assert v[:5].tolist() == [9, 0, 5_000, RELEASE, 4] and v[5:].tolist() == [1.0, -2.0, 30.0, 0.5]
    m.num_joints, m.joint_torque = 3, [1.0, 2.0, 3.0]
    v = decode_command(m.encode())  # another size: kept, torques NaN
    assert v[1] == 0 and v[4] == 3 and np.all(np.isnan(v[5:]))
    for bad in (b"", b"garbage", m.encode()[:-3]):
        assert decode_command(bad)[1] == 1  # malformed


@pytest.mark.parametrize("url, words", [
    ("foo", "not an LCM URL"), ("udpm://10.0.0.1:7667", "is not a multicast group"),
    ("udpm://239.255.76.67:70000", "port 70000"), ("udpm://239.255.76.67:7667?ttl=300", "ttl=300"),
    ("udpm://239.255.76.67:7667?lossy=1", "unknown option 'lossy'"), ("memq://", "one process only"), ("", "give"),
])
def test_bad_urls_are_named(url, words):
    from scara_drake.base.errors import ConfigError

    with pytest.raises(ConfigError, match=words):
        check_lcm_url(url)


# ---------------------------------------------------------------------------- one process, memq://
def _pair(scenario, *, duration=None):
    """A driver and the controller's loop on one memq:// LCM (the statuses of the first
    period are kept by a subscription made first: memq drops a message nobody listens to)."""
    from scara_drake.sim.closed_loop import build_closed_loop
    from scara_drake.sim.driver import Driver

    lcm = DrakeLcm("memq://")
    driver = Driver(scenario, lcm=lcm)
    lcm.Subscribe(STATUS_CHANNEL, lambda data: None)
    driver.publish_status(0)
    loop = build_closed_loop(scenario, hardware="lcm", lcm_url=lcm, lcm_wait_s=1.0)
    run = LcmRun(loop, duration or scenario.duration_s)
    return lcm, driver, loop, run


def _turns(lcm, driver, run, periods, *, answer=True, b=0):
    """``periods`` turns of the real-time loop without a clock: the driver publishes, the
    controller answers (when ``answer``), the driver steps. Returns the driver's period count."""
    going = True
    for _ in range(periods):
        b += 1
        driver.publish_status(b * driver.period_us)
        lcm.HandleSubscriptions(0)
        if answer and going:
            if run.status is None:
                run.begin()
            else:
                going = run.advance()
        lcm.HandleSubscriptions(0)
        if driver.started or driver.can_start():
            driver.step()
    return b


def test_over_memq_the_loop_is_the_simulation():
    """Status by status, the LCM loop is the simulation of one process, bit for bit: y and
    u_applied delivered as doubles, the command applied on the period it answers."""
    from scara_drake.sim.simulate import simulate

    base = resolve_scenario("setpoint3")
    # the filter starts where the simulated one does: the robot's start given (with noise the
    # measured positions would differ from it by the noise)
    scenario = base.replace(duration_s=0.3, initial_q=[0.1, -0.2, 0.12, 0.2], robot=base.robot.replace(payload_kg=1.0))
    lcm, driver, loop, run = _pair(scenario)
    _turns(lcm, driver, run, 302)
    assert run.periods == 300 and run.timing.stop_reason == "completed"
    kept = run.logs.result(run.periods)
    reference = simulate(scenario)
    for name in ("x", "x_hat", "x_ref", "u", "V"):
        np.testing.assert_array_equal(kept[name], getattr(reference, name)[:300], err_msg=name)
    summary = run.timing.summary()
    assert summary["missed_periods"] == 0 and summary["commands_refused"] == 0 and summary["hold_periods"] == 0


@pytest.mark.parametrize("late", [1, 3, 8])
def test_a_late_first_answer_still_runs_the_simulation(late):
    """The controller's first computation is its slowest: over two processes its first answer
    came 1 to 24 periods after the status it answers, while the driver, still waiting, went on
    publishing. The robot starts on the late answer (at most half the watchdog old: late 1, 3)
    or, when it is older (late 8), on instant 0's command sent again for a newer status; either
    way the controller's instants are the robot's, and the run is the simulation bit for bit
    (before, a late first answer put the controller a period ahead of the robot for the whole
    run: 3.1x one process's second-half RMSE on setpoint3 over two processes)."""
    from scara_drake.sim.simulate import simulate

    base = resolve_scenario("setpoint3")
    scenario = base.replace(duration_s=0.2, initial_q=[0.1, -0.2, 0.12, 0.2])
    lcm, driver, loop, run = _pair(scenario)
    b = 1
    driver.publish_status(b * driver.period_us)
    lcm.HandleSubscriptions(0)
    run.begin()  # its command answers status 1 but reaches the driver only after these:
    for _ in range(late):
        b += 1
        driver.publish_status(b * driver.period_us)
    lcm.HandleSubscriptions(0)
    if driver.can_start():
        driver.step()
    _turns(lcm, driver, run, 204, b=b)
    assert run.periods == 200 and run.timing.stop_reason == "completed"
    kept = run.logs.result(run.periods)
    reference = simulate(scenario)
    for name in ("x", "x_hat", "x_ref", "u"):
        np.testing.assert_array_equal(kept[name], getattr(reference, name)[:200], err_msg=name)
    assert run.timing.start_reanswers == (0 if late <= 5 else 1)


def test_the_controller_starts_from_the_measured_state():
    scenario = resolve_scenario("setpoint3").replace(duration_s=0.05)
    lcm, driver, loop, run = _pair(scenario)
    measured = driver.station.GetOutputPort("y").Eval(driver.station.GetMyContextFromRoot(driver.context)).copy()
    np.testing.assert_array_equal(loop.x0[0::2], measured)
    assert np.all(loop.x0[1::2] == 0) and loop.scenario.initial_q == measured.tolist()
    assert np.max(np.abs(measured - driver.x0[0::2])) < 1e-4  # the noise of one sample (std 1e-5)


class _Statuses:
    """The statuses a test process sees."""

    def __init__(self, lcm):
        self.all = []
        lcm.Subscribe(STATUS_CHANNEL, lambda data: self.all.append(decode_status(data)))

    @property
    def last(self):
        return self.all[-1]


def _driver_alone(scenario=None):
    from scara_drake.sim.driver import Driver

    lcm = DrakeLcm("memq://")
    driver = Driver(scenario or resolve_scenario("setpoint3"), lcm=lcm)
    statuses = _Statuses(lcm)
    return lcm, driver, statuses


def _period(lcm, driver, b, torque=None, *, answers=None, raw=None):
    """One period of a driver alone: publish the status of b, send a command (answering it, or
    ``answers``, or the bytes ``raw``), step if the driver may."""
    driver.publish_status(b * driver.period_us)
    lcm.HandleSubscriptions(0)
    if raw is not None:
        lcm.Publish(COMMAND_CHANNEL, raw)
    elif torque is not None:
        lcm.Publish(COMMAND_CHANNEL, encode_command(b * driver.period_us if answers is None else answers, torque))
    lcm.HandleSubscriptions(0)
    if driver.started or driver.can_start():
        driver.step()


def _torque(driver):
    return driver.gate.GetOutputPort("u").Eval(driver.gate.GetMyContextFromRoot(driver.context)).copy()


def test_bad_commands_are_refused_counted_and_never_applied():
    lcm, driver, statuses = _driver_alone()
    good = np.array([1.0, -2.0, 24.0, 0.01])
    _period(lcm, driver, 0, good)
    np.testing.assert_array_equal(_torque(driver), good)
    wrong_size = lcmt_scara_command()
    wrong_size.utime, wrong_size.num_joints, wrong_size.joint_torque = 1000, 3, [1.0, 2.0, 3.0]
    bad = [
        (wrong_size.encode(), WRONG_SIZE),
        (encode_command(2000, [np.nan, 0, 24, 0]), NOT_FINITE),
        (encode_command(3000, [0, np.inf, 24, 0]), NOT_FINITE),
        (encode_command(4000, [0, 0, 300.001, 0]), BEYOND_LIMIT),  # the quill's limit is 300 N
        (encode_command(5000, [0, 80.5, 24, 0]), BEYOND_LIMIT),
        (encode_command(10**9, good), FROM_THE_FUTURE),  # answers a status not published yet
        (b"not an LCM message", MALFORMED),
        (encode_command(8000, good)[:-1], MALFORMED),
    ]
    for i, (raw, reason) in enumerate(bad, start=1):
        _period(lcm, driver, i, raw=raw)
        np.testing.assert_array_equal(_torque(driver), good)  # the last valid command still acts
        _period(lcm, driver, i)  # the status after shows the refusal (and the missed period)
        status = statuses.last
        assert status[H["refusal"]] == reason, (i, status[H["refusal"]])
        assert status[H["commands_refused"]] == i
    assert int(statuses.last[H["state"]]) & MISSED and not int(statuses.last[H["state"]]) & HOLD
    report = driver.report()
    assert report.commands_refused == len(bad) and report.commands_received == len(bad) + 1
    # a good command after them is applied
    b = len(bad) + 1
    _period(lcm, driver, b, np.array([2.0, 1.0, 25.0, 0.0]))
    np.testing.assert_array_equal(_torque(driver), [2.0, 1.0, 25.0, 0.0])


def test_the_watchdog_holds_after_10_ms_on_the_drivers_clock_and_a_command_resumes():
    lcm, driver, statuses = _driver_alone()
    u = np.array([0.5, -0.5, 24.5, 0.0])
    for b in range(5):
        _period(lcm, driver, b, u)
    assert not int(statuses.last[H["state"]]) & HOLD
    last_answered = 4 * driver.period_us
    b = 5
    while not int(statuses.last[H["state"]]) & HOLD:
        _period(lcm, driver, b)  # the controller is gone
        b += 1
        assert b < 100
    held = statuses.last
    assert int(held[H["state"]]) & WATCHDOG and int(held[H["state"]]) & SIMULATED
    # the hold acts from the first period whose status is 10 ms after the last answered one,
    # and the status that ends that period reports it: 11 periods
    assert held[H["utime"]] - last_answered == 11 * driver.period_us
    assert held[H["hold_events"]] == 1 and held[H["missed_periods"]] == 9
    # the hold: zero torque and damping on the revolute joints, the quill braked; computed at
    # each instant from the state there
    x = driver.station.GetOutputPort("plant_state").Eval(driver.station.GetMyContextFromRoot(driver.context)).copy()
    _period(lcm, driver, b)
    b += 1
    tau = _torque(driver)
    np.testing.assert_array_equal(tau[[0, 1, 3]], -driver.gate.damping[[0, 1, 3]] * x[[4, 5, 7]])
    brake = driver.gate.GetOutputPort("info").Eval(driver.gate.GetMyContextFromRoot(driver.context))[8]
    assert tau[2] == pytest.approx(driver.gate.quill_weight + driver.gate.brake_k * (brake - x[2])
                                   - driver.gate.brake_d * x[6], rel=1e-12)
    # a command at most half the watchdog old resumes
    _period(lcm, driver, b, u)
    _period(lcm, driver, b + 1, u)
    assert not int(statuses.last[H["state"]]) & HOLD
    # a release holds at once
    driver.publish_status((b + 2) * driver.period_us)
    lcm.Publish(COMMAND_CHANNEL, encode_command((b + 2) * driver.period_us, np.zeros(4), RELEASE))
    lcm.HandleSubscriptions(0)
    driver.step()
    driver.publish_status((b + 3) * driver.period_us)
    lcm.HandleSubscriptions(0)
    assert int(statuses.last[H["state"]]) & RELEASED and int(statuses.last[H["state"]]) & HOLD
    assert statuses.last[H["hold_events"]] == 2


def test_the_robot_waits_braked_with_its_clock_at_zero():
    lcm, driver, statuses = _driver_alone()
    for b in range(6):
        _period(lcm, driver, b)  # no controller
    assert driver.context.get_time() == 0.0 and not driver.started
    assert all(int(s[H["state"]]) & (HOLD | WAITING) == HOLD | WAITING for s in statuses.all)
    assert [s[H["utime"]] for s in statuses.all] == [b * 1000 for b in range(6)]
    np.testing.assert_array_equal(statuses.last[23:27], driver.x0[0::2])
    # a command answering a status more than half the watchdog old does not start it
    _period(lcm, driver, 6, np.zeros(4), answers=0)
    assert not driver.started
    _period(lcm, driver, 7, np.array([0, 0, 24.5, 0]))
    assert driver.started and driver.context.get_time() == pytest.approx(1e-3)


# ---------------------------------------------------------------------------- two processes
def _multicast_url():
    url = f"udpm://239.255.76.67:{random.randint(20_000, 60_000)}?ttl=0"
    try:
        open_lcm(url)
    except Exception as err:  # noqa: BLE001 - whatever stops LCM here skips the test
        pytest.skip(f"no LCM over loopback multicast on this machine ({err})")
    return url


_RESTORE_SIGINT = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
                   "from scara_drake.app.cli import main; sys.exit(main())")


def _start(*args):
    # a background job of a non-interactive shell starts with SIGINT ignored: restore Ctrl-C
    return subprocess.Popen([sys.executable, "-c", _RESTORE_SIGINT, *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)


def _stop(proc, sig=signal.SIGINT, timeout=60):
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, out, err


class _Listener(threading.Thread):
    """The statuses and commands on ``url``, stamped on arrival, in this process."""

    def __init__(self, url):
        super().__init__(daemon=True)
        self.lcm = DrakeLcm(url)
        self.statuses, self.commands = [], []
        self.lcm.Subscribe(STATUS_CHANNEL, lambda d: self.statuses.append((time.monotonic(), decode_status(d))))
        self.lcm.Subscribe(COMMAND_CHANNEL, lambda d: self.commands.append((time.monotonic(), decode_command(d))))
        self.stop = False
        self.start()

    def run(self):
        while not self.stop:
            self.lcm.HandleSubscriptions(10)

    def wait_for(self, predicate, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.statuses and predicate(self.statuses[-1][1]):
                return True
            time.sleep(0.01)
        return False


@contextlib.contextmanager
def _driver_on_setpoint3():
    """``scara-drake driver --scenario setpoint3`` on a fresh multicast URL with a
    :class:`_Listener` there, entered once the driver's first status arrived; leaving stops
    the driver with Ctrl-C (``link.stopped``: its code, stdout and stderr) and the listener."""
    url = _multicast_url()
    link = types.SimpleNamespace(url=url, listener=_Listener(url), stopped=None)
    link.driver = _start("driver", "--scenario", "setpoint3", "--lcm", url)
    try:
        assert link.listener.wait_for(lambda s: s is not None, 120), "the driver sent no status"
        yield link
    finally:
        link.stopped = _stop(link.driver)
        link.listener.stop = True


def test_two_processes_control_ctrl_c_on_each_side(tmp_path):
    """A driver and a controller as two processes: a run completes; Ctrl-C on the controller
    writes its results (exit 130) and the driver holds; Ctrl-C on the driver ends it after a
    last status saying so."""
    with _driver_on_setpoint3() as link:
        url, listener = link.url, link.listener
        out = tmp_path / "run"
        done = subprocess.run([sys.executable, "-m", "scara_drake", "control", "--scenario", "setpoint3", "--lcm", url,
                               "--duration", "1.0", "--out", out, "--driver-timeout-ms", "5000"],
                              capture_output=True, text=True, env=ENV, timeout=600)
        assert done.returncode == 0, done.stderr[-3000:]
        metrics = json.loads((out / "metrics.json").read_text())
        timing = metrics["timing"]
        assert timing["stop_reason"] == "completed" and timing["periods"] == 1000
        assert timing["round_trip_ms"]["count"] > 0 and timing["commands_refused"] == 0
        assert metrics["finite"] and np.load(out / "result.npz")["x"].shape == (1000, 8)
        # the controller's last command released the robot (or, were that message lost to a
        # full socket buffer on a loaded machine, the watchdog held it)
        assert listener.wait_for(lambda s: int(s[H["state"]]) & (RELEASED | WATCHDOG), 10)

        # Ctrl-C on the controller, mid-run
        out2 = tmp_path / "interrupted"
        control = _start("control", "--scenario", "setpoint3", "--lcm", url, "--duration", "60", "--out", out2,
                         "--driver-timeout-ms", "5000")
        running_from = len(listener.statuses)
        assert listener.wait_for(lambda s: not int(s[H["state"]]) & HOLD and len(listener.statuses) > running_from,
                                 300), "the second controller never ran the robot"
        time.sleep(0.5)
        code, stdout, stderr = _stop(control)
        assert code == 130, stderr[-3000:]
        assert "interrupted (Ctrl-C): the driver holds" in stderr and "Traceback" not in stderr
        assert json.loads((out2 / "metrics.json").read_text())["timing"]["stop_reason"] == "interrupted"
        assert listener.wait_for(lambda s: int(s[H["state"]]) & HOLD, 10)
    code, stdout, stderr = link.stopped
    assert code == 0, stderr[-3000:]
    assert "stopped (Ctrl-C)" in stdout and "Traceback" not in stderr
    assert int(listener.statuses[-1][1][H["state"]]) & STOPPING


def test_two_processes_the_watchdog_holds_when_the_controller_is_killed(tmp_path):
    """kill -9 the controller mid-run: the driver holds 10 ms after the last command, on its
    own clock (+ the period that reports it); the wall-clock delay is printed, not asserted."""
    control = None
    with _driver_on_setpoint3() as link:
        url, listener = link.url, link.listener
        try:
            control = _start("control", "--scenario", "setpoint3", "--lcm", url, "--duration", "60", "--out",
                             tmp_path / "killed", "--driver-timeout-ms", "5000")
            assert listener.wait_for(lambda s: not int(s[H["state"]]) & HOLD, 300), \
                "the controller never ran the robot"
            time.sleep(1.0)
            control.kill()
            control.wait(timeout=30)
            killed_at = len(listener.commands)
            assert listener.wait_for(lambda s: int(s[H["state"]]) & WATCHDOG, 10), "no watchdog hold"
            time.sleep(0.1)
        finally:
            if control is not None and control.poll() is None:
                control.kill()
    last_time, last = listener.commands[killed_at - 1]
    held_time, held = next((t, s) for t, s in listener.statuses if int(s[H["state"]]) & WATCHDOG and t >= last_time)
    assert last[1] == 0 and not int(last[3]) & RELEASE  # killed: no release came
    # on the driver's clock: the status reporting the hold is at most 20 ms after the status the
    # newest command it received answers (11 ms by its rule: the hold acts from the period 10 ms
    # after it, the next status reports it)
    assert 0 < held[H["utime"]] - held[H["answered_utime"]] <= 20_000
    print(f"hold reported {1e3 * (held_time - last_time):.1f} ms (wall) after the last command arrived here, "
          f"{(held[H['utime']] - held[H['answered_utime']]) / 1e3:.0f} ms on the driver's clock")


def test_two_processes_the_controller_stops_when_the_driver_disappears(tmp_path):
    with _driver_on_setpoint3() as link:
        url, listener = link.url, link.listener
        out = tmp_path / "lost"
        control = _start("control", "--scenario", "setpoint3", "--lcm", url, "--duration", "60", "--out", out)
        assert listener.wait_for(lambda s: not int(s[H["state"]]) & HOLD, 300), "the controller never ran the robot"
        time.sleep(0.5)
        link.driver.kill()
        code, stdout, stderr = _stop(control, sig=0, timeout=120)
    assert code == 1, stderr[-3000:]
    assert "the driver fell silent" in stderr and "Traceback" not in stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["timing"]["stop_reason"] == "driver_lost" and metrics["timing"]["periods"] > 0


# ---------------------------------------------------------------------------- the command line
def test_help_does_not_import_drake():
    code = ("import sys; from scara_drake.app.cli import main\n"
            "for c in ('driver', 'control'):\n"
            "    try:\n        main([c, '--help'])\n    except SystemExit:\n        pass\n"
            "print('pydrake' in sys.modules, 'numpy' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=120)
    assert done.stdout.strip().splitlines()[-1] == "False False", done.stdout[-500:]


@pytest.mark.parametrize("argv, words", [
    (["driver", "--lcm", "foo"], "not an LCM URL"),
    (["driver", "--rate-hz", "3000"], "whole number of microseconds"),
    (["driver", "--rate-hz", "0"], "rate-hz"),
    (["driver", "--watchdog-ms", "nan"], "watchdog-ms"),
    (["control", "--lcm", "memq://", "--out", "OUT"], "one process only"),
    (["control", "--driver-timeout-ms", "1", "--out", "OUT"], "driver-timeout-ms"),
])
def test_bad_command_lines_are_one_line_exit_2(cli, tmp_path, argv, words):
    result = cli(*[str(tmp_path / "o") if a == "OUT" else a for a in argv])
    assert result.code == 2 and "Traceback" not in result.err
    assert words in result.message, result.err


def test_control_without_a_driver_says_what_to_start(cli, tmp_path):
    url = _multicast_url()
    out = tmp_path / "nothing"
    result = cli("control", "--lcm", url, "--wait", "0.3", "--out", out)
    assert result.code == 2, result.err
    assert "no status on SCARA_STATUS" in result.message and "start `scara-drake driver`" in result.message
    assert not out.exists()


def test_control_that_fails_leaves_the_previous_results_whole(cli, tmp_path):
    """The results folder is replaced whole (io.results_folder, as simulate's): a control run
    that never started leaves the previous run's files and the user's own as they were, and
    no temporary sibling."""
    url = _multicast_url()
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.json").write_text('{"previous": true}')
    (out / "notes.txt").write_text("mine")
    result = cli("control", "--lcm", url, "--wait", "0.3", "--out", out)
    assert result.code == 2 and "no status on SCARA_STATUS" in result.message, result.err
    assert json.loads((out / "metrics.json").read_text()) == {"previous": True}
    assert (out / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_a_driver_of_another_period_is_refused():
    from scara_drake.base.errors import ConfigError
    from scara_drake.sim.closed_loop import build_closed_loop
    from scara_drake.sim.driver import Driver

    lcm = DrakeLcm("memq://")
    driver = Driver(resolve_scenario("setpoint3").replace(Ts=0.002), lcm=lcm)
    lcm.Subscribe(STATUS_CHANNEL, lambda data: None)
    driver.publish_status(0)
    with pytest.raises(ConfigError, match="publishes every 2000 us, the scenario's Ts is 0.001 s"):
        build_closed_loop("setpoint3", hardware="lcm", lcm_url=lcm, lcm_wait_s=0.5)


def test_what_the_link_did_degrades_a_run():
    from scara_drake.sim.lcm_control import link_degradation

    clean = {"missed_fraction": 0.001, "missed_periods": 10, "periods": 10_000, "driver_hold_events": 0,
             "hold_periods": 1, "commands_refused": 0}
    assert link_degradation(clean) == []  # 0.1 % is within the target
    late = {**clean, "missed_fraction": 0.0011, "missed_periods": 11, "driver_hold_events": 2, "commands_refused": 3}
    reasons = link_degradation(late)
    assert len(reasons) == 3 and "11 of 10000 periods" in reasons[0] and "held the robot 2" in reasons[1]


def test_two_drivers_on_one_url_stop_the_controller():
    from scara_drake.sim.driver import Driver

    scenario = resolve_scenario("setpoint3").replace(duration_s=1.0)
    lcm, driver, loop, run = _pair(scenario)
    b = _turns(lcm, driver, run, 150, b=200)
    assert run.timing.stop_reason == "completed" and run.periods > 100
    other = Driver(scenario, lcm=lcm)  # a second driver, its clock far behind the first's
    for j in range(30):
        other.publish_status(j * other.period_us)
        b = _turns(lcm, driver, run, 1, b=b)
    assert run.timing.stop_reason == "two_drivers"
