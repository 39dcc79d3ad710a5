"""scara-drake cycle (issue #15): the standard SCARA cycle and user waypoints planned in task
space (IK + Toppra), tracked, and reported in cycle.json and cycle.png.

Measured on the nominal robot with the cycle's controller (hinf at 50 rad/s: the packaged
``cycle`` scenario) and noise 1e-5: tool error max 0.066 mm, 0.006 mm at the place points;
peak torque 0.83 of the quill's limit.
"""

import json

import numpy as np
import pytest

from scara_drake.sim.scenario import TaskReference, load_scenario, packaged_scenarios
from scara_drake.studies.cycle import cycle_metrics, tool_errors_mm

FIELDS = ("cycle_time_s", "time_optimal_bound_s", "max_tool_error_mm", "rms_tool_error_mm", "peak_torque_fraction",
          "saturated", "place_errors_mm")


@pytest.fixture(scope="module")
def nominal(tmp_path_factory):
    from scara_drake.studies.cycle import run_cycle

    out = tmp_path_factory.mktemp("cycle")
    return out, run_cycle(packaged_scenarios()["cycle"], out)


def test_the_cycle_files(nominal):
    out, metrics = nominal
    stored = json.loads((out / "cycle.json").read_text())
    assert stored == metrics and set(FIELDS) <= set(stored)
    for name in ("result.npz", "metrics.json", "scenario.yaml", "cycle.png", "errors.png"):
        assert (out / name).stat().st_size > 100, name
    assert isinstance(load_scenario(out / "scenario.yaml").reference, TaskReference)


def test_nominal_cycle_meets_the_targets(nominal):
    """Issue #15: max tool error <= 0.1 mm over the whole cycle, no torque beyond its limit,
    cycle time within 30 % of the time-optimal bound."""
    _, m = nominal
    assert m["finite"] and not m["saturated"]
    assert m["max_tool_error_mm"] <= 0.1  # measured 0.066 (hinf at 50 rad/s; 0.095 at 30)
    assert max(m["peak_torque_fraction"].values()) < 1.0  # measured 0.84 (quill)
    assert m["cycle_time_s"] <= 1.3 * m["time_optimal_bound_s"]  # measured x1.22
    assert m["cycle_time_s"] > m["time_optimal_bound_s"]  # margin 0.8 is slower than the bound
    assert len(m["place_errors_mm"]) == 2 and m["max_place_error_mm"] <= 0.1


def test_an_unknown_payload_is_learnt_within_the_first_cycle(tmp_path):
    """Issue #22: the standard cycle carrying 2 kg the controller does not know: max tool error
    <= 1 mm over the first cycle (the quill's sag at the start, before the estimate has the
    payload: measured 0.67 mm), <= 0.05 mm at the place points (measured 0.004 mm), no torque
    at its limit."""
    from scara_drake.studies.cycle import run_cycle

    m = run_cycle(packaged_scenarios()["cycle_payload_2kg"], tmp_path)
    assert m["true_payload_kg"] == 2.0 and m["finite"] and not m["saturated"]
    assert m["max_tool_error_mm"] <= 1.0 and m["max_place_error_mm"] <= 0.05


def _by_hand(duration, quill_offset, u1, payload_kg, bound_s):
    """(result, kinematics, report) of a made-up run at rest: x_ref at theta2 = 1 rad, the
    quill ``quill_offset(t)`` [m] above it, u1 constant."""
    from types import SimpleNamespace

    from scara_drake.robot.kinematics import ScaraKinematics

    t = np.arange(0, duration, 1e-3)
    x_ref = np.zeros((len(t), 8))
    x_ref[:, 2] = 1.0
    x = x_ref.copy()
    x[:, 4] += quill_offset(t)
    u = np.zeros((len(t), 4))
    u[:, 0] = u1
    result = SimpleNamespace(t=t, x=x, x_ref=x_ref, u=u, counters={},
                             config={"controller": "pd", "robot": {"payload_kg": payload_kg}})
    report = SimpleNamespace(time_optimal_bound_s=bound_s, planning_time_s=0.1, margin=0.8, payload_kg=payload_kg,
                             worst_velocity_ratio=1.0, worst_torque_ratio=1.0)
    return result, ScaraKinematics.from_urdf(), report


def test_cycle_metrics_by_hand():
    """The tool error is |FK(x) - FK(x_ref)| in mm; the place errors sit at the dwell ends."""
    from types import SimpleNamespace

    # the quill 0.1 mm above its reference
    result, kin, report = _by_hand(1.0, lambda t: 1e-4, 75.0, 0.0, 0.8)
    np.testing.assert_allclose(tool_errors_mm(result, kin), 0.1, rtol=1e-9)
    trajectory = SimpleNamespace(duration=1.0, report=report, dwell_intervals=((0.4, 0.45), (0.95, 1.0)))
    m = cycle_metrics(result, trajectory, kin, [150.0, 80.0, 300.0, 10.0])
    assert m["peak_torque_fraction"]["u1"] == pytest.approx(0.5) and not m["saturated"]
    assert m["place_times_s"] == [0.45, 1.0] and m["max_place_error_mm"] == pytest.approx(0.1)
    assert m["cycle_over_bound"] == pytest.approx(1.25)


def test_cli_cycle_from_a_waypoint_file(tmp_path, cli):
    path = tmp_path / "points.csv"
    path.write_text("x,y,z,yaw,dwell_s\n0.40,-0.10,0.20,0.0,0\n0.40,0.10,0.20,0.0,0.05\n0.35,0.0,0.22,0.3,0\n")
    done = cli("cycle", "--waypoints", path, "--controller", "computed-torque", "--out", tmp_path / "out")
    assert done.code == 0, done.err
    m = json.loads((tmp_path / "out" / "cycle.json").read_text())
    assert m["controller"] == "computed-torque" and m["max_tool_error_mm"] < 0.5
    assert "scara-drake cycle: computed-torque, payload 0 kg: cycle" in done.out


@pytest.mark.parametrize("text,message", [
    ("x,y,z\n0.4,0,0.2\n0.4,0.1,0.2\n", "header"),
    ("x,y,z,yaw\n0.4,0,0.2,0\n", "at least 2"),
    ("x,y,z,yaw\n0.4,0,0.2,0\n2.0,0,0.2,0\n", "reach"),
    ("x,y,z,yaw\n0.4,0,0.2,0\n0.4,0.1,nan,0\n", "line 3"),
])
def test_cli_cycle_bad_waypoint_files_exit_2(tmp_path, cli, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    done = cli("cycle", "--waypoints", path, "--out", tmp_path / "out")
    assert done.code == 2, done.out + done.err
    assert done.err.startswith("scara-drake cycle: error: ") and message in done.err and "Traceback" not in done.err


def test_cli_cycle_needs_a_task_reference(tmp_path, cli):
    done = cli("cycle", "--scenario", "setpoint3", "--out", tmp_path)
    assert done.code == 0  # a non-task scenario gets the standard cycle as its reference
    done = cli("cycle", "--margin", "1.5", "--out", tmp_path)
    assert done.code == 2 and "scenario field reference.margin = 1.5: must be within" in done.err


def test_meshcat_replay_shows_the_path(tmp_path):
    from scara_drake.app.meshcat_utils import start_meshcat
    from scara_drake.studies.cycle import PATH_LINE, run_cycle

    meshcat = start_meshcat()
    # the cycle's options are hinf's (bandwidth 50): computed torque starts from its own
    run_cycle(packaged_scenarios()["cycle"].replace(controller="computed-torque", controller_options={}), tmp_path,
              meshcat=meshcat, figures=False)
    assert meshcat.HasPath(PATH_LINE)
    assert (tmp_path / "replay.html").stat().st_size > 1_000_000


def test_cycle_metrics_per_cycle_by_hand():
    """Two repetitions: the headline is the worst over both, per_cycle has each one's."""
    from types import SimpleNamespace

    # 1 mm in the first cycle, 0.01 mm in the second
    result, kin, report = _by_hand(2.0, lambda t: np.where(t < 1.0, 1e-3, 1e-5), 0.0, 2.0, 1.6)
    trajectory = SimpleNamespace(duration=2.0, report=report, dwell_intervals=((0.9, 0.95), (1.9, 1.95)),
                                 move_intervals=((0.0, 0.5), (0.5, 0.9), (1.0, 1.5), (1.5, 1.9)))
    m = cycle_metrics(result, trajectory, kin, [150.0, 80.0, 300.0, 10.0], cycles=2)
    assert m["cycles"] == 2 and m["cycle_time_s"] == pytest.approx(1.0) and m["total_time_s"] == 2.0
    assert m["time_optimal_bound_s"] == pytest.approx(0.8) and m["cycle_over_bound"] == pytest.approx(1.25)
    assert m["max_tool_error_mm"] == pytest.approx(1.0)
    first, second = m["per_cycle"]
    assert (first["start_s"], first["end_s"], second["start_s"], second["end_s"]) == (0.0, 1.0, 1.0, 2.0)
    assert first["max_tool_error_mm"] == pytest.approx(1.0) and second["max_tool_error_mm"] == pytest.approx(0.01)
    assert first["place_times_s"] == [0.95] and second["place_times_s"] == [1.95]
    assert second["place_errors_mm"] == [pytest.approx(0.01)]


def test_repeat_path_needs_a_closed_path_and_a_count():
    from scara_drake.planning.task_space import TaskPath, WaypointError, adept_cycle_path, repeat_path

    cycle = adept_cycle_path()
    twice = repeat_path(cycle, 2)
    assert len(twice.waypoints) == 2 * len(cycle.waypoints) - 1 and twice.waypoints[-1] == cycle.waypoints[-1]
    assert repeat_path(cycle, 1) is cycle
    open_path = TaskPath(((0.40, -0.10, 0.20), (0.40, 0.10, 0.20)), name="line")
    with pytest.raises(WaypointError, match="'line': cycles = 2 needs a closed path"):
        repeat_path(open_path, 2)
    with pytest.raises(WaypointError, match="cycles = 0: must be an integer in"):
        repeat_path(cycle, 0)


def test_cli_cycle_repeats_and_reports_each_cycle(tmp_path, cli):
    done = cli("cycle", "--cycles", "2", "--controller", "computed-torque", "--out", tmp_path / "out")
    assert done.code == 0, done.err
    m = json.loads((tmp_path / "out" / "cycle.json").read_text())
    assert m["cycles"] == 2 and [r["cycle"] for r in m["per_cycle"]] == [1, 2]
    assert m["total_time_s"] == pytest.approx(2 * m["cycle_time_s"], rel=1e-6)  # no dwell at the first waypoint
    assert "  cycle 2: tool error max" in done.out
    done = cli("cycle", "--cycles", "0", "--out", tmp_path / "bad")
    assert done.code == 2 and "--cycles" in done.err and "Traceback" not in done.err


def test_a_task_is_planned_once_per_task_and_robot(tmp_path, monkeypatch):
    """Planning happens once per task and robot in a process (sim/loop_reference.plan_task):
    a sweep's hundreds of builds on one cycle do not re-run Toppra (0.15 s of a 0.17 s
    build), while any input of the plan (the task, the waypoints file's content, the
    declared payload) plans afresh."""
    from scara_drake.sim import loop_reference
    from scara_drake.sim.closed_loop import build_closed_loop

    calls = []
    real_plan = loop_reference.plan
    monkeypatch.setattr(loop_reference, "plan", lambda *a, **k: calls.append(k["payload_kg"]) or real_plan(*a, **k))
    monkeypatch.setattr(loop_reference, "_PLANS", {})
    path = tmp_path / "points.csv"
    path.write_text("x,y,z,yaw\n0.40,-0.10,0.20,0.0\n0.40,0.10,0.20,0.0\n")
    scenario = load_scenario("cycle").replace(reference=TaskReference(waypoints_file=str(path)))
    first = build_closed_loop(scenario, log=False)
    second = build_closed_loop(scenario, log=False)
    assert second.trajectory is first.trajectory and len(calls) == 1
    build_closed_loop(scenario.replace(robot=scenario.robot.replace(payload_kg=0.5)), log=False)
    assert calls == [0.0, 0.5]
    path.write_text("x,y,z,yaw\n0.40,-0.10,0.20,0.0\n0.40,0.12,0.20,0.0\n")  # the same file, edited
    edited = build_closed_loop(scenario, log=False)
    assert len(calls) == 3 and edited.trajectory.duration != first.trajectory.duration
    monkeypatch.setattr(loop_reference, "MAX_PLANS", 2)
    build_closed_loop(scenario.replace(reference=TaskReference()), log=False)
    assert len(loop_reference._PLANS) == 2  # the oldest plan made room
