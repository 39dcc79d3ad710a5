"""The reference a closed loop follows and where its robot starts: one rule for the loop,
the station and the driver (issue #25, item 3). A task-space reference is planned here (IK and
Toppra, :mod:`scara_drake.planning.task_space`), before any loop is built.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import stat
from pathlib import Path

import numpy as np
from pydrake.trajectories import PiecewisePolynomial

from scara_drake.base.errors import ScenarioError
from scara_drake.base.state import join
from scara_drake.planning.task_space import adept_cycle_path, load_waypoints, plan, repeat_path
from scara_drake.robot.reference import PolynomialTrajectory, Trajectory, resolve
from scara_drake.sim.scenario import Scenario, TaskReference

REST_TOLERANCE = 1e-9


#: the plans of this process, by what decides them (:func:`_plan_key`); the oldest goes first
_PLANS: dict = {}
#: plans kept (one per task and robot a sweep uses; a plan of the standard cycle is ~0.1 MB)
MAX_PLANS = 32


#: a file larger than this is not hashed (the planner refuses a waypoint file over 1 MiB itself)
_DIGEST_MAX_BYTES = 16 * 1024 * 1024


def _file_digest(path) -> str | None:
    """The content's hash of a file a plan reads (an edited file is planned again); None when
    there is none, it is not a regular file (a pipe would block the read) or it is too large:
    the planner then reports the file's error itself, and nothing is kept."""
    if path is None:
        return None
    try:
        info = os.stat(path)
        if not stat.S_ISREG(info.st_mode) or info.st_size > _DIGEST_MAX_BYTES:
            return None
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except (OSError, ValueError):
        return None


def _plan_key(task: TaskReference, scenario: Scenario, payload: float) -> tuple:
    robot = scenario.robot
    return (tuple(getattr(task, f.name) for f in dataclasses.fields(task)), _file_digest(task.waypoints_file),
            robot.urdf, _file_digest(robot.urdf), float(payload), float(robot.payload_radius_m))


def plan_task(task: TaskReference, scenario: Scenario) -> Trajectory:
    """The joint reference of a task-space path: IK + Toppra (:mod:`scara_drake.planning.task_space`)
    for the nominal model plus the declared payload (default: the scenario robot's).

    Planned once per process for a task and a robot (the task's fields and waypoints file,
    the URDF, the declared payload and its radius): a sweep builds hundreds of loops on one
    cycle, and the plan took 0.15 s of a 0.17 s build (measured, the standard cycle). The
    trajectory is shared, and read only (the systems evaluate it)."""
    payload = task.payload_kg if task.payload_kg is not None else scenario.robot.payload_kg
    key = _plan_key(task, scenario, payload)
    if key in _PLANS:
        return _PLANS[key]
    if task.waypoints_file is not None:
        path = load_waypoints(task.waypoints_file)
    else:
        path = adept_cycle_path(distance_m=task.distance_m, height_m=task.height_m, dwell_s=task.dwell_s)
    path = repeat_path(path, task.cycles)
    trajectory = plan(path, payload_kg=payload, payload_radius_m=scenario.robot.payload_radius_m,
                      margin=task.margin, elbow=task.elbow, urdf=scenario.robot.urdf, name=task.name)
    if MAX_PLANS > 0 and (task.waypoints_file is None or key[1] is not None):  # a file read in full
        while len(_PLANS) >= MAX_PLANS:
            _PLANS.pop(next(iter(_PLANS)))
        _PLANS[key] = trajectory
    return trajectory


def reference_trajectory(reference, scenario: Scenario) -> Trajectory:
    """A Trajectory from a name/CSV path, a :class:`~scara_drake.sim.scenario.TaskReference`, a
    Trajectory, or a Drake PiecewisePolynomial of the four joint positions (its derivatives
    give the velocities and accelerations)."""
    if isinstance(reference, PiecewisePolynomial):
        return PolynomialTrajectory.from_piecewise_polynomial(reference)
    if isinstance(reference, TaskReference):
        return plan_task(reference, scenario)
    return resolve(reference)


def initial_state(scenario: Scenario, trajectory: Trajectory | None = None) -> np.ndarray:
    """The robot's initial state (paper order, at rest), the one rule of the loop and the
    station (:func:`~scara_drake.sim.station.add_scara_station` without ``q0``):
    ``scenario.initial_q``, else the start of the reference (``trajectory``, default the
    scenario's own; a reference that starts moving needs ``initial_q``)."""
    if scenario.initial_q is not None:
        return np.asarray(join(scenario.initial_q, np.zeros(4)), dtype=float)
    if trajectory is None:
        trajectory = reference_trajectory(scenario.reference, scenario)
    x0 = trajectory.x0 if getattr(trajectory, "x0", None) is not None else trajectory.state(0.0)
    x0 = np.asarray(x0, dtype=float).copy()
    # a spline clamped at rest evaluates its end velocities to ~1e-17: that is rest
    if np.any(np.abs(x0[1::2]) > REST_TOLERANCE):
        raise ScenarioError(f"reference {trajectory.name!r} starts moving (velocities {x0[1::2].tolist()}); "
                            "the robot starts at rest: give initial_q")
    x0[1::2] = 0.0
    return x0
