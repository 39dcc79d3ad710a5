"""Task-space planning (scara_drake/planning/task_space.py): IK path on one branch, Toppra time
scaling within the limits, waypoint files, the datasheet cycle.

Numbers measured on the packaged URDF (adept cycle, margin 0.8, smoothing 8 ms), which the
tolerances below come from:

* tool point vs the straight segments along the planned polynomial (FK, 2001 samples a
  move): 1.7e-10 m (across), 8e-17 m (up/down); the fitting rule is 10 um at midpoints;
* worst |qd| / (0.8 v_limit) 0.99990 (theta1), |tau| / (0.8 effort_limit) 0.9983 (quill),
  sampled every 20 us with ScaraModel(params.with_payload(2)); the raw Toppra profile
  (before smoothing) 1.00003 / 0.99990: Toppra's discretization;
* q-ddot jumps between polynomial pieces 1.2e-12 rad/s^2; raw Toppra 90 rad/s^2;
* central differences (h = 1e-6 s) of q vs qd 2.7e-9 (qd up to 6.5 rad/s), of qd vs qdd
  6.8e-4 (qdd up to 106 rad/s^2); the polynomial matches the composition q(s(t)) within
  1.5e-11 rad, 3e-8 rad/s, 3.2e-4 rad/s^2;
* cycle 0.6665 s, time-optimal bound (margin 1.0) 0.5368 s: x1.242 (2 kg); x1.270 (0 kg);
* planning (IK + Toppra at the margin) 0.14-0.2 s warm on the 2 shared cores, 0.25-0.75 s
  with the bound's second Toppra pass as well.
"""

import math

import numpy as np
import pytest

from scara_drake.planning import task_space as ts
from scara_drake.robot.kinematics import ScaraKinematics, UnreachableError
from scara_drake.robot.model import ScaraModel
from scara_drake.robot.parameters import ScaraParameters
from scara_drake.robot.reference import Trajectory, resolve

Z = 0.2  # a height in the middle of the quill's stroke (tool z range 0.11 .. 0.32 m)


@pytest.fixture(scope="module")
def params():
    return ScaraParameters.from_urdf()


@pytest.fixture(scope="module")
def cycle():
    """The adept cycle at 2 kg, margin 0.8."""
    return ts.plan_adept_cycle(payload_kg=2.0, margin=0.8)


@pytest.fixture(scope="module")
def cycle_0kg():
    return ts.plan_adept_cycle(payload_kg=0.0, margin=0.8)


# ====================================================================== waypoints
def test_waypoint_validation_names_the_value_and_the_rule():
    with pytest.raises(ts.WaypointError, match=r"x = 1e\+308 m: must be within \+-100 m"):
        ts.TaskWaypoint(1e308, 0.0, 0.0)
    with pytest.raises(ts.WaypointError, match=r"yaw = nan: must be finite"):
        ts.TaskWaypoint(0.4, 0.0, Z, float("nan"))
    with pytest.raises(ts.WaypointError, match=r"dwell_s = -1.0: must be >= 0"):
        ts.TaskWaypoint(0.4, 0.0, Z, dwell_s=-1)
    with pytest.raises(ts.WaypointError, match=r"move = 'circular': must be one of linear, joint"):
        ts.TaskWaypoint(0.4, 0.0, Z, move="circular")
    with pytest.raises(ts.WaypointError, match="at least 2 waypoints"):
        ts.TaskPath(((0.4, 0.0, Z),))
    with pytest.raises(ts.WaypointError, match="segment 0 .* zero length"):
        ts.TaskPath(((0.4, 0.0, Z), (0.4, 0.0, Z)))
    assert issubclass(ts.TaskSpaceError, ValueError)


def test_stops_are_the_ends_dwells_and_corners_of_straight_lines():
    path = ts.TaskPath(((0.4, -0.1, Z), (0.45, 0.0, Z, 0, "joint"), (0.4, 0.1, Z, 0, "joint"),
                        (0.35, 0.1, Z, 0, "joint", 0.2), (0.35, 0.0, Z, 0, "joint"), (0.3, 0.0, Z)))
    # 1, 2: joint via points; 3: dwell; 4: followed by a linear segment
    assert path.stops() == [0, 3, 4, 5]


# ====================================================================== IK path
def test_ik_path_keeps_one_branch_and_follows_the_straight_line():
    kin = ScaraKinematics.from_urdf()
    task = [(0.2, 0.4, Z), (0.2, -0.4, Z + 0.05, 0.5)]  # passes 0.2 m from the shoulder axis
    for elbow in ("up", "down"):
        jp = ts.joint_path(task, kin, elbow=elbow)
        assert jp.elbow == elbow
        (move,) = jp.moves
        s = np.linspace(0.0, 1.0, 4001)
        q = move.path.vector_values(s).T
        sign = 1.0 if elbow == "up" else -1.0
        assert np.all(sign * q[:, 1] >= ts.DEFAULT_SINGULAR_MARGIN)  # one branch, clear of theta2 = 0
        p, yaw = kin.forward(q)
        a, b = np.array(task[0]), np.array(task[1][:3])
        line = a + s[:, None] * (b - a)
        assert np.abs(p - line).max() <= ts.DEFAULT_POSITION_TOL  # measured 1e-9 m
        assert np.abs(yaw - 0.5 * s).max() < 1e-12  # yaw linear in the same parameter
        assert kin.within_limits(q)
        # the ends are the closed-form IK of the waypoints on that branch
        assert np.allclose(q[0], kin.inverse(a, 0.0, elbow), atol=1e-12)
        assert np.allclose(q[-1, :3], kin.inverse(b, 0.5, elbow)[:3], atol=1e-12)


def test_auto_branch_picks_the_one_that_reaches_every_waypoint():
    # with elbow up, (-0.1, -0.45) needs theta1 beyond -105 deg; elbow down reaches both
    jp = ts.joint_path([(0.3, -0.3, Z), (-0.1, -0.45, Z)])
    assert jp.elbow == "down"
    assert np.all(jp.moves[0].path.vector_values(np.linspace(0, 1, 501))[1] < -0.1)


def test_a_waypoint_out_of_reach_names_it_and_the_reach():
    with pytest.raises(ts.WorkspaceError, match=r"waypoint 1 at \(0.7, 0.15, 0.2\) m.*arms reach 0.05 .. 0.6 m"):
        ts.joint_path([(0.4, -0.15, Z), (0.7, 0.15, Z)])
    with pytest.raises(ts.WorkspaceError, match=r"waypoint 1 .*theta3 \(quill\) = 0.39 m is outside"):
        ts.joint_path([(0.4, -0.15, Z), (0.4, 0.15, 0.5)])
    assert issubclass(ts.WorkspaceError, UnreachableError)


def test_a_straight_segment_through_the_inner_hole_is_a_workspace_error():
    # both ends reachable with elbow up; the line passes 0.16 m from the shoulder axis, inside
    # the 0.1626 m that theta2's +-150 deg allow
    with pytest.raises(ts.WorkspaceError, match=r"segment 0 \(linear, waypoint 0 -> waypoint 1\) leaves the joint "
                                                 r"limits at s = 0\.\d+ .*theta2 \(elbow\).*inner reach"):
        ts.joint_path([(0.16, 0.25, Z), (0.16, -0.08, Z)])


def test_a_yaw_sequence_beyond_the_wrist_range_is_a_workspace_error():
    # theta4 = theta1 + theta2 - yaw + 2 pi k: 0.51 rad at the start, -7.77 at the end; no k
    # puts both inside +-2 pi
    with pytest.raises(ts.WorkspaceError, match=r"turns the wrist by 8.28\d rad \(up to waypoint 1\) and no k "
                                                 r"in theta4 = theta1 \+ theta2 - yaw \+ 2 pi k keeps theta4 inside"):
        ts.joint_path([(0.4, -0.15, Z, 0.0), (0.4, 0.15, Z, 9.0)])
    jp = ts.joint_path([(0.4, -0.15, Z, 0.0), (0.4, 0.15, Z, 6.0)])  # 6 rad: taken literally
    assert jp.wrist_turns == 0
    q4 = jp.moves[0].path.vector_values(np.linspace(0, 1, 101))[3]
    kin = ScaraKinematics.from_urdf()
    arm = [kin.inverse(p, 0.0)[:2].sum() for p in ((0.4, -0.15, Z), (0.4, 0.15, Z))]
    assert np.all(np.diff(q4) < 0) and q4[0] - q4[-1] == pytest.approx(6.0 - (arm[1] - arm[0]), abs=1e-12)


def test_waypoints_on_different_branches_are_a_branch_error():
    task = [(-0.1, 0.45, Z), (-0.1, -0.45, Z)]  # theta1's +-105 deg: up reaches the first, down the second
    with pytest.raises(ts.BranchError, match=r"no single elbow branch.*\[0\] only with elbow up, \[1\] only with "
                                              r"elbow down.*cross theta2 = 0"):
        ts.joint_path(task)
    with pytest.raises(ts.BranchError, match=r"waypoint 1 needs elbow down .*keeps one branch, elbow up"):
        ts.joint_path(task, elbow="up")


def test_the_singular_stretch_is_a_branch_error():
    with pytest.raises(ts.BranchError, match=r"waypoint 0 .*theta2 = 0.08\d* rad is within the singular margin 0.1"):
        ts.joint_path([(0.5995, 0.0, Z), (0.4, 0.15, Z)])
    # a pure yaw turn about a fixed tool point with the tool point 5 cm off the wrist axis:
    # the wrist axis sweeps a circle that touches the stretched arm half way
    kin = ScaraKinematics.from_urdf(tool_offset=(0.05, 0.0, 0.0))
    with pytest.raises(ts.BranchError, match=r"segment 0 .*elbow up: at s = 0.500 theta2 = 0.06\d* rad comes "
                                              r"within the singular margin"):
        ts.joint_path([(0.5497, 0.0, Z, math.pi / 2), (0.5497, 0.0, Z, 1.5 * math.pi)], kin, elbow="up")
    # the same turn with a smaller margin is fine, and stays on the branch
    jp = ts.joint_path([(0.5497, 0.0, Z, math.pi / 2), (0.5497, 0.0, Z, 1.5 * math.pi)], kin, elbow="up",
                       singular_margin=0.05)
    assert np.all(jp.moves[0].path.vector_values(np.linspace(0, 1, 1001))[1] > 0.05)


# ====================================================================== Toppra, limits
def test_the_toppra_plant_has_the_models_dynamics_with_the_payload_in_its_default_context(params):
    """Toppra reads M, C, g from plant.CreateDefaultContext(): the payload must be there."""
    rng = np.random.default_rng(1)
    for kg, radius in ((0.0, 0.0), (2.0, 0.0), (2.0, 0.05)):
        plant = ts.toppra_plant(kg, radius)
        context = plant.CreateDefaultContext()
        model = ScaraModel(params.with_payload(kg, radius))
        worst = 0.0
        for _ in range(20):
            q = rng.uniform(params.q_lower, params.q_upper)
            v = rng.normal(size=4)
            plant.SetPositions(context, q)
            plant.SetVelocities(context, v)
            worst = max(worst, np.abs(plant.CalcMassMatrix(context) - model.mass_matrix(q)).max(),
                        np.abs(plant.CalcBiasTerm(context) - model.coriolis(q, v)).max(),
                        np.abs(-plant.CalcGravityGeneralizedForces(context) - model.gravity(q)).max())
        assert worst < 1e-12  # measured 7e-15


def test_limits_hold_along_the_planned_cycle(cycle, params):
    """Independent of the planner's own check: every 20 us, torques from the model with the
    payload and friction. Measured 0.99990 (velocity) and 0.9983 (torque); bound 1 + 5e-4."""
    model = ScaraModel(params.with_payload(2.0))
    t = np.arange(0.0, cycle.duration, 2e-5)
    q, qd, qdd = cycle.evaluate(t)
    v_ratio = np.abs(qd) / (0.8 * np.array(params.v_limit))
    tau_ratio = np.abs(model.inverse_dynamics(q, qd, qdd)) / (0.8 * np.array(params.effort_limit))
    assert v_ratio.max() <= 1.0 + 5e-4
    assert tau_ratio.max() <= 1.0 + 5e-4
    # the limits are active (a time-optimal profile rides them): not a conservative plan
    assert v_ratio.max() > 0.99 and tau_ratio.max() > 0.99
    assert v_ratio.argmax() % 4 == 0  # theta1's speed limits the 305 mm stroke
    # the raw Toppra profile, before smoothing: Toppra's discretization, measured 1.00003
    assert cycle.report.worst_velocity_ratio_raw < 1.001 and cycle.report.worst_torque_ratio_raw < 1.001
    # the planner's own check agrees
    check = ts.verify_limits(cycle, 2.0, 0.8)
    assert check.worst_velocity_ratio <= 1.0 and check.worst_torque_ratio <= 1.0
    assert cycle.report.worst_torque_ratio == check.worst_torque_ratio


def test_the_same_plan_violates_a_heavier_payload(cycle, params):
    """The check can fail: the 2 kg cycle carrying 6 kg exceeds the torque caps."""
    check = ts.verify_limits(cycle, 6.0, 0.8, params)
    assert check.worst_torque_ratio > 1.05


def test_cycle_time_against_the_time_optimal_bound(cycle, cycle_0kg):
    r = cycle.report
    assert r.time_optimal_bound_s is not None
    ratio = r.cycle_time_s / r.time_optimal_bound_s
    assert 1.0 < ratio <= 1.30  # measured 1.242 (2 kg), 1.270 (0 kg)
    assert cycle_0kg.report.cycle_time_s / cycle_0kg.report.time_optimal_bound_s <= 1.30
    assert cycle_0kg.report.cycle_time_s < r.cycle_time_s  # a payload costs time
    # margin 1.0: only the smoothing (8 ms a move) and the slowing-down above the bound
    full = ts.plan_adept_cycle(payload_kg=2.0, margin=1.0, compute_bound=False)
    assert r.time_optimal_bound_s < full.duration < r.time_optimal_bound_s + 6 * 0.008 * 1.01
    assert full.duration < cycle.duration
    # every move is the raw Toppra time plus the smoothing window, slowed down by < 0.1 %
    assert np.all(np.array(r.stretch) < 1.001)


def test_planning_the_standard_cycle_takes_under_a_second(cycle):
    traj = ts.plan_adept_cycle(payload_kg=2.0, compute_bound=False)  # IK + Toppra at the margin
    assert traj.report.planning_time_s < 1.0  # measured 0.14-0.2 s warm
    assert cycle.report.planning_time_s < 2.0  # with the bound's second pass: 0.25-0.75 s


def test_a_payload_the_quill_cannot_hold_is_a_planning_error():
    # (1.5 + 1 + 30) kg x 9.81 = 318.8 N > 0.8 x 300 N - 2 N s/m x 0.88 m/s
    with pytest.raises(ts.PlanningError, match=r"payload 30 kg: theta3 \(quill\) needs 318.8 N to hold it against "
                                               r"gravity, more than the 238.2 N left"):
        ts.plan_adept_cycle(payload_kg=30.0)
    with pytest.raises(ts.PlanningError, match=r"margin = 1.5: must be in \(0, 1\]"):
        ts.plan_adept_cycle(margin=1.5)


# ====================================================================== the trajectory
def test_the_trajectory_is_a_reference(cycle, params):
    assert isinstance(cycle, Trajectory) and resolve(cycle) is cycle
    cycle.check_limits(params)
    q0, qd0, qdd0 = cycle.evaluate(0.0)
    assert np.allclose(cycle.x0, [q0[0], 0, q0[1], 0, q0[2], 0, q0[3], 0])
    assert np.all(qd0 == 0) and np.all(qdd0 == 0)
    # vectorized over any shape, held outside [0, duration]
    q, qd, qdd = cycle.evaluate(np.array([[-1.0, 0.1], [0.2, 99.0]]))
    assert q.shape == qd.shape == qdd.shape == (2, 2, 4)
    assert np.allclose(q[0, 0], q0) and np.all(qd[1, 1] == 0)
    assert np.allclose(cycle.evaluate(0.1)[0], q[0, 1])
    assert np.allclose(q[1, 1], cycle.evaluate(cycle.duration)[0])  # the cycle closes: back at A
    assert np.allclose(q[1, 1], q0, atol=1e-12)


def test_derivatives_are_consistent(cycle):
    """Central differences, h = 1e-6 s. Polynomial: measured 2.7e-9 (q vs qd) and 6.8e-4
    (qd vs qdd, which reaches 106 rad/s^2). The composition q(s(t)) it was fitted to: the
    same, and the polynomial within 1.5e-11 rad, 3e-8 rad/s, 3.2e-4 rad/s^2 of it."""
    h = 1e-6
    t = np.linspace(h, cycle.duration - h, 20001)
    for evaluate in (lambda x: cycle.evaluate(x), cycle.evaluate_exact):
        qp, qdp, _ = evaluate(t + h)
        qm, qdm, _ = evaluate(t - h)
        q, qd, qdd = evaluate(t)
        assert np.abs((qp - qm) / (2 * h) - qd).max() < 1e-7
        assert np.abs((qdp - qdm) / (2 * h) - qdd).max() < 5e-3
    exact, fitted = cycle.evaluate_exact(t), cycle.evaluate(t)
    for k, tol in enumerate((1e-9, 1e-6, 5e-3)):
        assert np.abs(exact[k] - fitted[k]).max() < tol


def test_acceleration_is_continuous(cycle):
    r = cycle.report
    assert r.max_acceleration_jump < 1e-9  # across every polynomial break; measured 1.2e-12
    assert max(r.max_acceleration_jump_raw) > 10.0  # what the raw Toppra s(t) would give (90 rad/s^2)
    # sampled: q-ddot changes by at most the jerk bound over a step
    dt = 1e-5
    t = np.arange(0.0, cycle.duration, dt)
    _, _, qdd = cycle.evaluate(t)
    assert np.all(np.abs(np.diff(qdd, axis=0)).max(axis=0) <= np.array(r.max_jerk) * dt * 1.01)
    assert max(r.max_jerk) < 5e4  # measured 1.5e4 rad/s^3 (wrist)


def test_the_polynomial_feeds_a_trajectory_source(cycle):
    from pydrake.systems.primitives import TrajectorySource

    pp = cycle.as_piecewise_polynomial()
    assert pp.rows() == 4 and pp.cols() == 1
    assert pp.start_time() == 0.0 and pp.end_time() == pytest.approx(cycle.duration)
    source = TrajectorySource(pp, output_derivative_order=2)
    context = source.CreateDefaultContext()
    for t in (0.0123, 0.3, 0.6):
        context.SetTime(t)
        y = source.get_output_port().Eval(context)
        q, qd, qdd = cycle.evaluate(t)
        assert np.allclose(y, np.concatenate([q, qd, qdd]), atol=1e-12)


# ====================================================================== the standard cycle
def test_standard_cycle_geometry_by_forward_kinematics(cycle):
    """Up 25 mm, across 305 mm, down 25 mm, and back, checked on the planned joint
    trajectory with the forward kinematics: the tool stays on each straight segment
    (measured 1.7e-10 m off), progresses monotonically, and stops at each corner."""
    kin = cycle.joint_path.kinematics
    ends = [0.0] + [b for _, b in cycle.move_intervals]
    p, yaw = cycle.tool_pose(np.array(ends))
    rel = p - p[0]
    expected = np.array([[0, 0, 0], [0, 0, 0.025], [0, 0.305, 0.025], [0, 0.305, 0],
                         [0, 0.305, 0.025], [0, 0, 0.025], [0, 0, 0]])
    assert np.abs(rel - expected).max() < 1e-9
    assert np.abs(yaw).max() < 1e-9
    for k, (a, b) in enumerate(cycle.move_intervals):
        t = np.linspace(a, b, 2001)
        pk, _ = cycle.tool_pose(t)
        d = p[k + 1] - p[k]
        length = np.linalg.norm(d)
        along = (pk - p[k]) @ (d / length)
        off = np.linalg.norm(pk - p[k] - along[:, None] * (d / length), axis=1)
        assert off.max() < 1e-6
        assert np.all(np.diff(along) >= -1e-9) and abs(along[-1] - length) < 1e-9
        _, qd, _ = cycle.evaluate(np.array([a, b]))
        assert np.abs(qd).max() < 1e-9  # at rest at the corners
    z = cycle.tool_pose(np.linspace(0, cycle.duration, 5001))[0][:, 2]
    assert z.max() - z.min() == pytest.approx(0.025, abs=1e-9)
    # the defaults: 0.40 m in front of the shoulder, stroke along +y centred on the x axis,
    # z centred in the quill's stroke
    assert np.allclose(p[0], [0.40, -0.1525, kin.z_range[0] + 0.5 * (0.21 - 0.025)])
    assert cycle.joint_path.elbow == "up"


def test_adept_cycle_parameters(params):
    path = ts.adept_cycle_path(distance_m=0.2, height_m=0.05, start_xy=(0.35, 0.0), direction_rad=0.0,
                               yaw_rad=0.3, rotation_rad=1.0, dwell_s=0.05)
    pts = path.points
    assert np.allclose(pts[2] - pts[1], [0.2, 0.0, 0.0]) and np.allclose(pts[1] - pts[0], [0, 0, 0.05])
    assert np.allclose(path.yaws, [0.3, 0.3, 1.3, 1.3, 1.3, 0.3, 0.3])
    traj = ts.plan(path, payload_kg=1.0, compute_bound=False)
    kin = traj.joint_path.kinematics
    # the dwell at B holds the pose
    t_b = traj.move_intervals[2][1]
    q, qd, _ = traj.evaluate(np.linspace(t_b, t_b + 0.05, 11))
    assert np.ptp(q, axis=0).max() < 1e-12 and np.abs(qd).max() == 0.0
    p, yaw = kin.forward(q[0])
    assert np.allclose(p, pts[3], atol=1e-9) and yaw == pytest.approx(1.3, abs=1e-9)
    assert traj.duration == pytest.approx(sum(traj.report.move_durations_s) + 0.1)
    with pytest.raises(ts.WaypointError, match="height_m = -0.01: must be finite and > 0"):
        ts.adept_cycle_path(height_m=-0.01)
    with pytest.raises(ts.WorkspaceError, match=r"waypoint 2 at \(0.805, 0, 0.2275\) m"):  # B 0.805 m out
        ts.joint_path(ts.adept_cycle_path(start_xy=(0.5, 0.0), direction_rad=0.0))


# ====================================================================== waypoint files
def test_a_user_waypoint_file_is_planned(tmp_path):
    f = tmp_path / "cell.csv"
    f.write_text("\ufeffx,y,z,yaw,move,dwell_s\n"
                 "# pick\n"
                 "0.40,-0.15,0.20,0.0,,0.1\n"
                 "0.45,0.00,0.25,0.5,joint,\n"
                 "0.40,0.15,0.20,1.0,joint,0.2\n"
                 "\n"
                 "0.30,0.00,0.20,0.0,linear,0\n", encoding="utf-8")
    task = ts.load_waypoints(f)
    assert len(task) == 4 and task.name == "cell"
    assert [w.move for w in task.waypoints] == ["linear", "joint", "joint", "linear"]
    assert [w.dwell_s for w in task.waypoints] == [0.1, 0.0, 0.2, 0.0]
    assert task.waypoints[2].source == "line 5 of cell.csv"
    traj = ts.plan(task, payload_kg=1.0)
    assert [(m.kind, m.start, m.end) for m in traj.joint_path.moves] == [("joint", 0, 2), ("linear", 2, 3)]
    assert traj.duration == pytest.approx(sum(traj.report.move_durations_s) + 0.3)
    check = ts.verify_limits(traj, 1.0, 0.8, dt=5e-5)
    assert check.worst_velocity_ratio <= 1.0 + 5e-4 and check.worst_torque_ratio <= 1.0 + 5e-4
    # the joint move passes through its via point (waypoint 1) without stopping
    t = np.linspace(*traj.move_intervals[0], 20001)
    p, _ = traj.tool_pose(t)
    k = np.argmin(np.linalg.norm(p - task.points[1], axis=1))
    assert np.linalg.norm(p[k] - task.points[1]) < 1e-4 and np.abs(traj.evaluate(t[k])[1]).max() > 0.1
    # the ends of every move are the waypoints
    for (a, b), m in zip(traj.move_intervals, traj.joint_path.moves):
        pa, _ = traj.tool_pose(np.array([a, b]))
        assert np.allclose(pa, task.points[[m.start, m.end]], atol=1e-9)


def test_a_file_with_the_required_columns_only(tmp_path):
    f = tmp_path / "two.csv"
    f.write_text("x,y,z,yaw\n0.4,-0.1,0.2,0\n0.4,0.1,0.2,0.3\n")
    task = ts.load_waypoints(f)
    assert [w.move for w in task.waypoints] == ["linear", "linear"]
    assert task.waypoints[1].yaw == 0.3


@pytest.mark.parametrize("text, message", [
    ("0.4,-0.1,0.2,0\n0.4,0.1,0.2,0\n0.3,0,0.2,0\n",
     r"line 1: the header must be x,y,z,yaw with optional move, dwell_s; got 0.4,-0.1,0.2,0 \(missing column"),
    ("x,y,z\n0.4,-0.1,0.2\n0.4,0.1,0.2\n", r"missing column\(s\) yaw"),
    ("x,y,z,yaw,speed\n0.4,-0.1,0.2,0,1\n0.4,0.1,0.2,0,1\n", r"unknown column\(s\) 'speed'"),
    ("x,y,z,yaw\n0.4,-0.1,0.2,0\n0.4,abc,0.2,0\n", r"line 3, column y: 'abc' is not a number"),
    ("x,y,z,yaw\n0.4,-0.1,nan,0\n0.4,0.1,0.2,0\n", r"line 2, column z: 'nan' is not finite"),
    ("x,y,z,yaw\n0.4,-0.1,0.2,0\n0.4,0.1,0.2,-inf\n", r"line 3, column yaw: '-inf' is not finite"),
    ("x,y,z,yaw\n0.4,-0.1,0.2,0\n1e308,0.1,0.2,0\n", r"line 3: waypoint \(line 3 of bad.csv\): x = 1e\+308 m: must be "
                                                     r"within \+-100 m"),
    ("x,y,z,yaw\n0.4,-0.1,0.2,0\n", r"at least 2 waypoints \(rows after the header\) are needed, got 1"),
    ("x,y,z,yaw\n", r"at least 2 waypoints .* got 0"),
    ("", r"empty; the header must be x,y,z,yaw"),
    ("x,y,z,yaw\n0.4,-0.1,0.2,0\n0.4,0.1,0.2\n", r"line 3 has 3 values; the header has 4"),
    ("x,y,z,yaw,move\n0.4,-0.1,0.2,0,\n0.4,0.1,0.2,0,circle\n",
     r"line 3: .*move = 'circle': must be one of linear, joint"),
    ("x,y,z,yaw,dwell_s\n0.4,-0.1,0.2,0,-2\n0.4,0.1,0.2,0,\n", r"line 2: .*dwell_s = -2.0: must be >= 0"),
    ("x,y,z,yaw\n0.4,-0.1,0.2,0\n0.9,0.1,0.2,0\n", r"line 3 \(waypoint 1\) is not reachable: elbow up: .*arms reach"),
    ("x,y,z,yaw\n0.4,-0.1,0.2,0\n0.4,-0.1,0.2,0\n", r"segment 0 \(waypoint 0 \(line 2 of bad.csv\) -> waypoint 1 "
                                                    r"\(line 3 of bad.csv\)\) has zero length"),
])
def test_bad_waypoint_files_give_clear_messages(tmp_path, text, message):
    f = tmp_path / "bad.csv"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(ts.WaypointFileError, match=message):
        ts.load_waypoints(f)


def test_unreadable_waypoint_files(tmp_path):
    with pytest.raises(ts.WaypointFileError, match="waypoint file not found"):
        ts.load_waypoints(tmp_path / "missing.csv")
    f = tmp_path / "binary.csv"
    f.write_bytes(b"x,y,z,yaw\n\xff\xfe\x00\x01\n")
    with pytest.raises(ts.WaypointFileError, match="not UTF-8 text"):
        ts.load_waypoints(f)


def test_a_plan_from_a_file_names_the_line_of_a_bad_segment(tmp_path):
    f = tmp_path / "hole.csv"
    f.write_text("x,y,z,yaw\n0.16,0.25,0.2,0\n0.16,-0.08,0.2,0\n")
    task = ts.load_waypoints(f)  # both waypoints are reachable...
    with pytest.raises(ts.WorkspaceError, match=r"segment 0 \(linear, waypoint 0 \(line 2 of hole.csv\) -> "
                                                 r"waypoint 1 \(line 3 of hole.csv\)\) leaves the joint limits"):
        ts.plan(task)  # ...the straight line between them is not


def test_the_hinf_loop_tracks_the_planned_cycle_within_the_actuators(cycle_0kg, params):
    """The reference in the project's closed loop (nominal robot, no payload, Ts = 1 ms).
    Measured: position error at most 1.1e-4 rad (theta1); largest torque 252 N on the quill
    (planned 0.8 x 300 N = 240 N, the rest is feedback inside the 20 % headroom), 122 N m of
    150 on the shoulder."""
    from scara_drake.sim.simulate import simulate

    result = simulate(controller="hinf", reference=cycle_0kg, figures=False)
    q_ref, _, _ = cycle_0kg.evaluate(result.t)
    error = np.abs(result.x[:, [0, 2, 4, 6]] - q_ref).max(axis=0)
    assert error.max() < 1e-3
    assert np.all(np.abs(result.u).max(axis=0) < np.array(params.effort_limit))
