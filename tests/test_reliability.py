"""Reliability (issue #7): faults injected at run time, safe degradation, clear
configuration errors, Meshcat bound to localhost."""

import warnings

import numpy as np
import pytest

from scara_drake.sim.faults import FaultError, parse_fault
from scara_drake.sim.simulate import simulate


@pytest.mark.parametrize("text,message", [
    ("bogus:joint=1", "unknown kind 'bogus'"),
    ("sensor-nan:t=1", "needs joint=1..4"),
    ("sensor-nan:joint=5:t=1", "joint=5 must be 1..4"),
    ("sensor-nan:joint=x:t=1", "joint='x' is not an integer"),
    ("sensor-nan:joint=1", "needs t=T or t=T0..T1"),
    ("dropout:t=3..2", "must satisfy 0 <= T0 <= T1"),
    ("dropout:joint=1:t=2", "affects every joint"),
    ("spike:joint=1:t=1", "needs value=V"),
    ("torque-limit:joint=1:value=-3", "value=-3.0 must be finite and >= 0"),
    ("torque-limit:joint=1:value=5:speed=2", "'speed=2' is not one of"),
])
def test_bad_fault_descriptions(text, message):
    with pytest.raises(FaultError, match=message):
        parse_fault(text)


def test_fault_round_trip():
    f = parse_fault("torque-limit:joint=4:value=0:t=2..10")
    assert (f.kind, f.joint, f.t0, f.t1, f.value) == ("torque-limit", 3, 2.0, 10.0, 0.0)
    assert parse_fault(f.describe()) == f


def _run(faults, reference="setpoint2", duration=3.0, **kw):
    r = simulate(reference, duration_s=duration, noise_std=1e-5, faults=list(faults), **kw)
    m = r.metrics()
    assert m["finite"]  # never NaN or Inf: not in the states, the estimate or the torques
    limits = np.array([105, 150, 0, 360]) * np.pi / 180
    assert np.all(np.abs(r.x[:, [0, 2, 6]]) < limits[[0, 1, 3]] + 0.05)  # stays within the joint stops
    assert np.all((r.x[:, 4] > -0.01) & (r.x[:, 4] < 0.22))
    return r, m


@pytest.mark.parametrize("fault,counter,expected", [
    ("sensor-nan:joint=2:t=1.0", "kf_rejected_measurements", 1),
    ("sensor-inf:joint=1:t=1..1.0105", "kf_rejected_measurements", 11),
    ("spike:joint=3:t=1.2:value=0.05", "kf_gated_measurements", 1),
])
def test_sensor_faults_are_rejected_counted_and_harmless(fault, counter, expected):
    """Measured: the same 2nd-half tracking as without the fault (7e-4 rad worst, the tail
    of the initial transient), and the counter equal to the faulty samples."""
    r, m = _run([fault])
    clean, _ = _run([])
    assert m["counters"][counter] == expected
    half = len(r.t) // 2
    assert np.abs(r.x - r.x_ref)[half:, ::2].max() < 1.5 * np.abs(clean.x - clean.x_ref)[half:, ::2].max() + 1e-5


def test_a_dropout_is_counted_bounded_and_recovered():
    """0.5 s without measurements: the filter predicts on its model alone (its parameter
    estimate), so the robot drifts; when the measurements return the loop pulls it back at its
    bandwidth (wn = 10 rad/s). Measured: worst position error 2.35e-4 during and just after the
    dropout (the clean run: 1.8e-5), back to the clean run's level from t = 2.5 s (3.44e-6
    against 3.48e-6). Bounds: 1e-3 while blind, 1.5x clean + 1e-5 from 2.5 s."""
    r, m = _run(["dropout:t=1..1.5"])
    clean, _ = _run([])
    assert m["counters"]["kf_dropouts"] == 501
    error, clean_error = np.abs(r.x - r.x_ref)[:, ::2], np.abs(clean.x - clean.x_ref)[:, ::2]
    assert error[(r.t >= 1.0) & (r.t < 2.0)].max() < 1e-3
    late = r.t >= 2.5
    assert error[late].max() < 1.5 * clean_error[late].max() + 1e-5


def test_torque_limit_fault_keeps_the_robot_bounded():
    """The shoulder delivers 5 N m instead of up to 150: it cannot track (measured error
    0.38 rad) but the run finishes, the robot stays within its stops, and the counters say
    what happened (the actuator clipped 487 updates)."""
    _, m = _run(["torque-limit:joint=1:value=5"])
    assert m["counters"]["actuator1_limited_updates"] > 100
    assert m["counters"]["actuator2_limited_updates"] == 0
    # the filter predicts with the torque the station applied (u_applied), so it never loses
    # the robot: measured |x - x_hat| <= 2.0e-5 (the noise level), nothing gated
    assert m["counters"]["kf_gated_measurements"] == 0


def test_wrist_actuator_failure():
    _, m = _run(["torque-limit:joint=4:value=0:t=1..3"])
    assert m["counters"]["actuator4_limited_updates"] == 2000  # every period from 1 s to 3 s


def test_saturation_is_reported():
    """An initial shoulder error of 1.8 rad asks for ~200 N m, above the 150 N m limit."""
    r, m = _run([], initial_q=[-1.8, 0.5, 0.08, 0.0], duration=2.0)
    assert m["saturation_time_s"] > 0.01
    assert np.abs(r.u[:, 0]).max() <= 150.0 + 1e-9


def test_quill_on_its_lower_stop():
    """The printed law u = -K e cannot hold the quill (ERRATA E20): it comes to rest on the
    lower stop, which JointLimitForces holds within 5 mm (measured 3 mm), and the time at
    the limit is reported."""
    r, m = _run([], reference="setpoint1", controller="hinf-printed")
    assert m["time_at_joint_limits_s"]["q3"] > 1.0
    assert r.x[:, 4].min() > -0.005


def test_riccati_failure_mid_run_keeps_the_last_gain(monkeypatch):
    """300 periods in which neither rho nor any back-off rho has a solution: the last gain is
    kept and counted. Injected where the solutions come from: in those periods the kernel's
    warm start is off (so it leaves the period to Python, as when it cannot certify) and the
    scipy solver and the back-off solvers raise."""
    from scara_drake.base.errors import RiccatiError
    from scara_drake.control import hinf_controller
    from scara_drake.control.hinf_controller import NonlinearHinfController

    real_step, real_scipy, real_backoff = (NonlinearHinfController._step, hinf_controller.solve_hinf_riccati,
                                           hinf_controller.HinfRiccatiSolver.solve)
    calls = {"n": 0, "failing": False}

    def failing(real):
        def call(*args, **kwargs):
            if calls["failing"]:
                raise RiccatiError("injected: no solution")
            return real(*args, **kwargs)
        return call

    def flaky(self, *args):
        calls["n"] += 1
        calls["failing"] = 500 <= calls["n"] < 800  # 300 periods without a solution
        if not calls["failing"]:
            return real_step(self, *args)
        cfg = self._cfg
        self._cfg = cfg.copy()
        self._cfg[8] = 0.0  # no warm start
        try:
            return real_step(self, *args)
        finally:
            self._cfg = cfg

    monkeypatch.setattr(NonlinearHinfController, "_step", flaky)
    monkeypatch.setattr(hinf_controller, "solve_hinf_riccati", failing(real_scipy))
    monkeypatch.setattr(hinf_controller.HinfRiccatiSolver, "solve", failing(real_backoff))
    r, m = _run([], duration=2.0)
    assert m["counters"]["controller_riccati_failures"] == 300
    # measured: worst position error over the 2nd second 1.67e-4 rad (1.71e-4 without the
    # failures: the tail of the initial transient), 2.96e-6 over the last 0.1 s in both
    assert np.abs(r.x - r.x_ref)[1000:, ::2].max() < 1e-3
    assert np.abs(r.x - r.x_ref)[-100:, ::2].max() < 3e-5


def test_cli_malformed_urdf(tmp_path, cli):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot><link")
    proc = cli("simulate", "--out", tmp_path / "o", "--duration", "0.5", "--urdf", bad)
    assert proc.code == 2 and "could not be parsed" in proc.err


def test_cli_fault_run(tmp_path, cli):
    proc = cli("simulate", "--out", tmp_path / "o", "--duration", "1.2", "--reference", "setpoint2",
               "--fault", "dropout:t=0.5..0.7", "--fault", "spike:joint=1:t=1.0:value=0.1")
    assert proc.code == 0, proc.err
    assert "kf_dropouts = 201" in proc.out and "kf_gated_measurements = 1" in proc.out


def test_meshcat_binds_localhost_and_warns_otherwise(monkeypatch):
    from scara_drake.app import meshcat_utils
    from scara_drake.app.meshcat_utils import start_meshcat

    seen = {}

    class FakeMeshcat:
        def __init__(self, params):
            seen["host"] = params.host

        def port(self):
            return 1

    monkeypatch.setattr(meshcat_utils, "Meshcat", FakeMeshcat)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        meshcat = start_meshcat()
    gate = meshcat_utils.session_gate(meshcat)
    # Drake's own server on localhost only, the user's port the token gate's, on localhost too
    assert seen["host"] == "localhost" and gate.sock.getsockname()[0] in ("127.0.0.1", "::1")
    gate.close()
    with pytest.warns(UserWarning, match="anyone on the network who has the printed URL"):
        meshcat = start_meshcat(host="0.0.0.0")
    assert seen["host"] == "localhost" and meshcat_utils.session_gate(meshcat).sock.getsockname()[0] == "0.0.0.0"
    meshcat_utils.session_gate(meshcat).close()
