"""Teleoperation: the slider reference filter, the slider target, the live session and the CLI.

A real Meshcat (localhost) is used throughout; slider moves are made with
``Meshcat.SetSliderValue`` and button clicks are injected as the browser would send them
(``_InjectWebsocketMessage`` with a msgpack'd ``{"type": "button", "name": ...}``), so the
session reads exactly what a page would give it.
"""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from scara_drake.app.cli import main
from scara_drake.app.meshcat_utils import start_meshcat
from scara_drake.app.teleop import (
    CARTESIAN_SLIDERS,
    JOINT_SLIDERS,
    QUIT_BUTTON,
    SliderTarget,
    TeleopReference,
    TeleopSession,
    critically_damped_transition,
)
from scara_drake.robot.kinematics import ScaraKinematics
from scara_drake.robot.reference import setpoint


def packb(message: dict) -> bytes:
    """msgpack of a flat dict of short strings (all a button click needs)."""
    out = bytearray([0x80 | len(message)])
    for item in (s for kv in message.items() for s in kv):
        raw = item.encode()
        out += bytes([0xA0 | len(raw)]) if len(raw) < 32 else bytes([0xD9, len(raw)])
        out += raw
    return bytes(out)


def click(meshcat, button):
    meshcat._InjectWebsocketMessage(packb({"type": "button", "name": button}))


@pytest.fixture(scope="module")
def meshcat():
    return start_meshcat()


@pytest.fixture
def clean(meshcat):
    yield meshcat
    meshcat.DeleteAddedControls()
    meshcat.Delete("/teleop")


@pytest.fixture(scope="module")
def kin():
    return ScaraKinematics.from_urdf()


# ---------------------------------------------------------------------- TeleopReference
def test_transition_is_the_exact_solution():
    from scipy.linalg import expm

    w, h = 4.0, 1e-3
    A = np.array([[0.0, 1.0], [-w * w, -2 * w]])
    np.testing.assert_allclose(critically_damped_transition(w, h), expm(A * h), rtol=0, atol=1e-15)


def test_reference_step_is_the_critically_damped_response():
    """A target step d is followed as e(t) = d (1 + w s) exp(-w s), s = t - Ts (one period
    to sample the target), with x_ref's velocities and a_ref its exact derivatives."""
    q0, q1, w, Ts = np.array([0.1, -0.2, 0.05, 1.0]), np.array([0.6, 0.3, 0.15, -0.5]), 4.0, 1e-3
    system = TeleopReference(lambda: q1, q0, Ts=Ts, omega=w)
    assert [system.get_output_port(i).get_name() for i in range(3)] == ["x_ref", "a_ref", "q_target"]
    assert system.num_input_ports() == 0
    simulator = Simulator(system)
    context = simulator.get_mutable_context()
    d = q0 - q1
    worst, q_prev = 0.0, q0
    for k in range(1, 2001):
        simulator.AdvanceTo(k * Ts)
        x_ref = system.GetOutputPort("x_ref").Eval(context)
        a_ref = system.GetOutputPort("a_ref").Eval(context)
        s = max(context.get_time() - Ts, 0.0)
        decay = np.exp(-w * s)
        expected = (q1 + d * (1 + w * s) * decay, -d * w * w * s * decay, d * w * w * (w * s - 1) * decay)
        for got, want in zip((x_ref[:4], x_ref[4:], a_ref), expected):
            worst = max(worst, np.max(np.abs(got - want)))
        q = x_ref[:4]
        assert np.all((q - q_prev) * (q1 - q0) >= -1e-15)  # monotone: no overshoot
        q_prev = q
    assert worst < 1e-12  # exact discretization: measured 8.1e-14 over the 2000 steps
    # after 2 s the rest of the step is d (1 + 8) e^-8 = 3.0e-3 d
    np.testing.assert_allclose(q - q1, 3.02e-3 * d, rtol=1e-2)
    np.testing.assert_array_equal(system.GetOutputPort("q_target").Eval(context), q1)


def test_reference_clips_the_target_and_resets(kin):
    system = TeleopReference(lambda: [9.0, -9.0, 0.5, 0.0], np.zeros(4), q_lower=kin.q_lower, q_upper=kin.q_upper)
    simulator = Simulator(system)
    simulator.AdvanceTo(0.002)
    target = system.GetOutputPort("q_target").Eval(simulator.get_context())
    np.testing.assert_array_equal(target, [kin.q_upper[0], kin.q_lower[1], kin.q_upper[2], 0.0])
    context = simulator.get_mutable_context()
    system.reset(context, [0.1, 0.2, 0.03, 0.4], qd=[1, 2, 3, 4])
    np.testing.assert_array_equal(system.GetOutputPort("x_ref").Eval(context), [0.1, 0.2, 0.03, 0.4, 1, 2, 3, 4])


@pytest.mark.parametrize("kwargs, words", [({"omega": 0.0}, "omega = 0.0"), ({"Ts": -1.0}, "Ts = -1.0")])
def test_reference_rejects_bad_settings(kwargs, words):
    with pytest.raises(ValueError, match=words):
        TeleopReference(lambda: np.zeros(4), np.zeros(4), **kwargs)


# ---------------------------------------------------------------------- SliderTarget
def test_cartesian_sliders_go_through_inverse_kinematics(clean, kin):
    target = SliderTarget(clean, kin, q0=(0.0, 1.2, 0.1, 0.0))
    assert sorted(clean.GetSliderNames()) == sorted(CARTESIAN_SLIDERS)
    p0, yaw0 = kin.forward([0.0, 1.2, 0.1, 0.0])
    np.testing.assert_allclose(target.values(), [*p0, yaw0], atol=5e-4)  # sliders round to 1e-3
    for name, value in zip(CARTESIAN_SLIDERS, (0.35, 0.2, 0.25, -0.4)):
        clean.SetSliderValue(name, value)
    q = target()
    p, yaw = kin.forward(q)
    np.testing.assert_allclose([*p, yaw], [0.35, 0.2, 0.25, -0.4], atol=1e-12)
    assert q[1] > 0 and target.error is None  # elbow up
    target.flip_elbow()
    q_down = target()
    assert q_down[1] < 0
    np.testing.assert_allclose(kin.forward(q_down)[0], [0.35, 0.2, 0.25], atol=1e-12)
    clean.SetSliderValue(CARTESIAN_SLIDERS[0], -0.6)  # (-0.6, 0.2): 0.63 m away, beyond l1 + l2
    np.testing.assert_array_equal(target(), q_down)  # holds the last reachable target
    assert "reach 0.05 .. 0.6 m" in target.error
    target.set_from_q([0.2, 0.7, 0.05, 0.3])
    np.testing.assert_array_equal(target(), [0.2, 0.7, 0.05, 0.3])
    assert target.error is None and target.elbow == "up"


def test_joint_sliders_are_the_target(clean, kin):
    target = SliderTarget(clean, kin, q0=(0.1, -0.5, 0.02, 0.0), mode="joint")
    assert sorted(clean.GetSliderNames()) == sorted(JOINT_SLIDERS)
    clean.SetSliderValue(JOINT_SLIDERS[2], 0.123)
    np.testing.assert_allclose(target(), [0.1, -0.5, 0.123, 0.0], atol=1e-12)
    with pytest.raises(ValueError, match="sliders = 'polar'"):
        SliderTarget(clean, kin, mode="polar")


# ---------------------------------------------------------------------- the session
def test_session_tracks_the_sliders_then_runs_a_test(clean, kin):
    """Measured (H-inf, no noise): 3 s after a slider move the tool is 3.6e-5 m from the
    target, the rest of the filter's step (8e-5 d at 3 s for a step d). setpoint2 starts
    off its reference, as the test does: at its end (1 s here) the tool is 4.7e-4 m from
    the reference's end point, and 0.5 s after the hand-back to the sliders 6.2e-5 m."""
    session = TeleopSession(clean, controller="hinf", realtime_rate=0.0, noise_std=0.0, test_duration=1.0)
    goal = np.array([0.30, -0.20, 0.25])
    for name, value in zip(CARTESIAN_SLIDERS, (*goal, -0.8)):
        clean.SetSliderValue(name, value)
    report = session.run(3.0)
    assert report.stopped_by == "duration" and report.simulated_s == pytest.approx(3.0)
    assert np.linalg.norm(report.target_tool - goal) < 1e-12
    assert np.linalg.norm(report.tool - goal) < 1e-4
    assert len(session.trail) == 61  # one point per 0.05 s and the start
    # the trail runs from the home pose to the goal
    np.testing.assert_allclose(session.trail[0], kin.forward([0.0, 1.2, 0.1, 0.0])[0], atol=1e-9)
    np.testing.assert_allclose(session.trail[-1], report.tool, atol=1e-12)

    click(clean, "run setpoint2")
    report = session.run(1.5)
    assert report.tests == ["setpoint2"]
    q_ref_end = setpoint("setpoint2").evaluate(1.0)[0]  # where the 1 s test's reference ended
    p_ref_end, yaw_ref_end = kin.forward(q_ref_end)
    # the sliders now show it, and the teleop loop holds the robot there
    np.testing.assert_allclose(session.target.values(), [*p_ref_end, yaw_ref_end], atol=5e-4)
    assert np.linalg.norm(report.target_tool - p_ref_end) < 1e-12  # the target is exactly where it ended
    assert np.linalg.norm(report.tool - p_ref_end) < 2.5e-4
    assert len(session.trail) == 21 + 10  # cleared when the test started: its 20 steps + start, then 10


def test_run_cycle_button_runs_the_standard_cycle(clean, kin):
    """The "run cycle" button (key C) runs the packaged standard cycle as ``scara-drake cycle``
    plans it, then hands the robot back where the cycle ended (its start point A)."""
    session = TeleopSession(clean, controller="computed-torque", realtime_rate=0.0, noise_std=0.0)
    assert "run cycle" in session.test_buttons
    click(clean, "run cycle")
    report = session.run(1.0)
    assert report.tests == ["cycle"]
    from scara_drake.planning.task_space import adept_cycle_path

    start = adept_cycle_path().waypoints[0]
    np.testing.assert_allclose(report.target_tool, [start.x, start.y, start.z], atol=1e-9)
    assert np.linalg.norm(report.tool - report.target_tool) < 1e-4  # measured 1.6e-6 m


def test_quit_button_and_realtime_pacing(clean):
    session = TeleopSession(clean, controller="computed-torque", realtime_rate=1.0)
    start = time.perf_counter()
    report = session.run(0.5)
    # paced at real time: computed torque alone runs ~3x faster than that here
    assert time.perf_counter() - start > 0.45
    click(clean, QUIT_BUTTON)
    report = session.run(None)  # no duration: only the button (or Ctrl-C) ends it
    assert report.stopped_by == "quit button" and report.simulated_s < 0.1
    session.close()
    assert list(clean.GetSliderNames()) == [] and list(clean.GetButtonNames()) == []


def test_session_rejects_bad_settings(clean):
    with pytest.raises(ValueError, match="unknown controller 'mpc'; choose one of hinf"):
        TeleopSession(clean, controller="mpc")
    with pytest.raises(ValueError, match="realtime_rate = -1"):
        TeleopSession(clean, realtime_rate=-1)


# ---------------------------------------------------------------------- the CLI
def test_cli_meshcat_runs_for_a_duration(capsys):
    assert main(["meshcat", "--controller", "computed-torque", "--duration", "0.3", "--realtime-rate", "0",
                 "--noise", "0"]) == 0
    out = capsys.readouterr().out
    assert "Meshcat: http://localhost:" in out
    assert "stopped (duration) after 0.30 s simulated" in out


@pytest.mark.parametrize("argv, words", [
    (["--port", "70000"], "70000 must be a TCP port, 1..65535"),
    (["--duration", "-1"], "'-1': must be a finite number within (0, 86400] s"),
    (["--controller", "mpc"], "invalid choice: 'mpc'"),
    (["--sliders", "polar"], "--sliders 'polar': choose one of cartesian, joint"),
    (["--elbow", "sideways"], "--elbow 'sideways': choose one of up, down"),
])
def test_cli_meshcat_bad_input_is_exit_2(argv, words, cli):
    done = cli("meshcat", *argv)
    assert done.code == 2
    assert words in done.err and "Traceback" not in done.err


def test_cli_meshcat_port_in_use_is_exit_2(meshcat, capsys):
    assert main(["meshcat", "--port", str(meshcat.port()), "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert f"--port {meshcat.port()}: Meshcat could not listen on localhost:{meshcat.port()}" in err
    assert "Traceback" not in err


def test_ctrl_c_ends_the_cli_cleanly():
    # The child re-installs Python's SIGINT handler: a job started in the background by a
    # non-interactive shell inherits SIGINT ignored, and Ctrl-C is what is tested here.
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from scara_drake.app.cli import main; sys.exit(main())")
    child = subprocess.Popen([sys.executable, "-c", code, "meshcat", "--controller", "computed-torque",
                              "--duration", "600"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().startswith("Meshcat: http://localhost:")
        assert "Ctrl-C" in child.stdout.readline()
        time.sleep(1.0)  # running in real time now
        child.send_signal(signal.SIGINT)
        out, err = child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 0, err
    assert "stopped (Ctrl-C) after" in out
    assert "Traceback" not in err
