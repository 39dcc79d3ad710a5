"""Task-space planning: tool waypoints -> one-branch joint path -> Toppra time scaling.

Pipeline (every step raises a :class:`TaskSpaceError`, a ``ValueError``, naming the
waypoint or segment and the rule it breaks):

1. **Waypoints** (:class:`TaskWaypoint`, :class:`TaskPath`, :func:`load_waypoints`): tool
   point (x, y, z) [m] and yaw [rad]; per waypoint the ``move`` that reaches it from the
   previous one (``"linear"``: the tool point on the straight line, yaw linear in the same
   parameter; ``"joint"``: joint-interpolated between the IK solutions) and a ``dwell_s``
   hold after arriving. Yaw is taken literally, not modulo 2 pi: the wrist angle is
   ``theta4 = theta1 + theta2 - yaw + 2 pi k`` with ONE k for the whole path, so a yaw of
   0 -> 6 rad is a turn of 6 rad.
2. **Joint path** (:func:`joint_path`): the closed-form IK of
   :class:`~scara_drake.robot.kinematics.ScaraKinematics` with one elbow branch for the whole path
   (``"auto"``: the first of up/down that reaches every waypoint). A waypoint is a *stop*
   (the robot is at rest there) when it is the first or the last, has a dwell, or touches
   a linear segment (straight lines meet in corners). The path between two stops is one
   *move* with its own path q(s), s in [0, 1]:

   * linear: the segment is sampled uniformly in s with n = max(9, ceil(L / 5 mm) + 1)
     IK solutions, fitted by a C2 cubic spline (Drake ``CubicWithContinuousSecondDerivatives``,
     not-a-knot ends), and n is doubled until the forward kinematics of the spline at every
     midpoint between samples lies within ``position_tol`` (10 um) of the straight line;
   * joint: the straight line in joint space between two stops, or, through joint via
     points without dwell, a C2 cubic spline whose breaks are the via points' minimum
     times at the velocity limits (normalized to s in [0, 1]).

   Every sample and every midpoint is checked: inside the reach (else
   :class:`WorkspaceError`), inside the joint limits (:class:`WorkspaceError`), theta2 of
   the branch's sign and at least ``singular_margin`` (0.1 rad) from the stretched arm
   theta2 = 0, the boundary between the branches (else :class:`BranchError`).
3. **Time scaling** (:func:`plan`): Drake's Toppra per move, rest to rest, with
   ``|qd| <= margin v_limit`` and ``|tau| <= margin effort_limit - b margin v_limit``
   (the URDF's limits). Toppra's torque constraint is the plant's rigid-body dynamics read
   from the plant's *default* context (Toppra calls ``CreateDefaultContext``; a context
   changed afterwards is not seen), so the payload is a rigid body welded to the tool in a
   plant built for it (:func:`toppra_plant`: a disk of mass ``payload_kg`` and radius
   ``payload_radius_m`` at the tool frame origin, the same payload as
   ``ScaraParameters.with_payload``). Toppra's constraint has no viscous friction (it is
   linear in s-dot, not in s-dot^2), so ``b margin v_limit``, the largest friction torque at
   the velocity cap, is reserved from the torque limit.

   Toppra's s(t) is piecewise quadratic: s-ddot jumps at its knots, so q-ddot jumps (up to
   the full acceleration range at a bang-bang switch). Each move's s(t) is therefore
   smoothed by a moving average of width ``w = smoothing_s``, in closed form
   (s_w(t) = (I(t + w/2) - I(t - w/2)) / w with I the integral of s): it keeps s(0) = 0,
   s(T) = 1, rest at both ends, makes s-ddot (so q-ddot) continuous with jerk
   |delta s-ddot| / w, and lengthens the move by exactly w. The smoothed move is checked
   with :class:`~scara_drake.robot.model.ScaraModel` (payload included, friction included) on a
   0.25 ms grid and, if a limit is exceeded (Toppra's discretization, the averaging), the
   move is slowed down uniformly by the factor needed (``PlanReport.stretch``); the same
   check on the fitted polynomial (below) slows a move down again if the fit added to a peak
   (at most 3 more fits).
4. **Result** (:class:`TaskTrajectory`, a :class:`~scara_drake.robot.reference.Trajectory`): the
   moves and the dwells as one Drake ``PiecewisePolynomial`` of quintic Hermite pieces
   through q, qd, qdd of the smoothed composition q(s(t)), with knots where the smoothed
   s-ddot has kinks (Toppra's knots t_k and t_k + w) and at most ``fit_dt`` (2 ms) apart:
   C2 (q-ddot continuous everywhere, also across moves and dwells, which start and end at
   rest with zero acceleration); it matches the composition within 3e-4 rad/s^2 in q-ddot
   (measured on the adept cycle, 2 kg). ``evaluate`` plays this polynomial, ``as_piecewise_polynomial``
   returns it for a ``TrajectorySource``. ``report`` holds the measured numbers, including
   ``time_optimal_bound_s``: Toppra's time at margin 1.0 (same formulation, no smoothing).

:func:`adept_cycle_path` / :func:`plan_adept_cycle` build the datasheet cycle (25 mm up,
305 mm across, 25 mm down and back); :func:`verify_limits` checks any trajectory.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.optimization import CalcGridPointsOptions, Toppra
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import RotationalInertia, SpatialInertia
from pydrake.polynomial import Polynomial
from pydrake.trajectories import PiecewisePolynomial

from scara_drake.base.errors import ScaraError, UnreachableError
from scara_drake.base.numbers import MAX_CYCLES, is_integer_in
from scara_drake.base.state import join
from scara_drake.robot.kinematics import ELBOWS, ScaraKinematics
from scara_drake.robot.model import ScaraModel
from scara_drake.robot.parameters import ModelStructureError, ScaraParameters, default_urdf_path
from scara_drake.robot.plant import scara_joints
from scara_drake.robot.reference import Trajectory

MOVES = ("linear", "joint")
DEFAULT_MARGIN = 0.8
DEFAULT_SMOOTHING_S = 0.008    # 8 controller periods at the default Ts = 1 ms
MIN_SMOOTHING_S = 1e-3
DEFAULT_POSITION_TOL = 1e-5    # m: fitted path vs the straight line
DEFAULT_SINGULAR_MARGIN = 0.1  # rad: |theta2| at least this far from the stretched arm
DEFAULT_GRID_POINTS = 100      # Toppra gridpoints per move (at least)
DEFAULT_FIT_DT = 2e-3          # s: largest knot spacing of the quintic Hermite fit
CHECK_DT = 2.5e-4              # s: spacing of the limit checks along the trajectory
MAX_COORDINATE_M = 100.0       # sanity bounds of a waypoint (the robot's reach is checked later)
#: the most waypoints a file may hold: each move is a Toppra problem and a quintic fit (~0.1 s
#: and ~1 MB apiece), so 100,000 rows took minutes and a gigabyte before any check failed
MAX_WAYPOINTS = 1000
#: the largest waypoint file read (1000 rows of six columns fit in well under 100 kB)
MAX_WAYPOINT_BYTES = 1 << 20
MAX_YAW_RAD = 100.0
MAX_DWELL_S = 3600.0
_LINEAR_STEP_M = 5e-3          # initial IK sample spacing along a straight segment
_MIN_SAMPLES = 9
_MAX_SAMPLES = 4097
_JOINT_NAMES = ("theta1 (shoulder)", "theta2 (elbow)", "theta3 (quill)", "theta4 (wrist)")
_UNITS = ("rad", "rad", "m", "rad")
_EFFORT_UNITS = ("N m", "N m", "N", "N m")


# ====================================================================== errors
class TaskSpaceError(ScaraError):
    """A task-space path that cannot be planned (the message names the item and the rule)."""


class WaypointError(TaskSpaceError):
    """A malformed waypoint or path (a value out of its rule, too few waypoints...)."""


class WaypointFileError(WaypointError):
    """A waypoint CSV file that cannot be used (header, values, rows, reach)."""


class WorkspaceError(TaskSpaceError, UnreachableError):
    """A waypoint or a straight segment outside the workspace or the joint limits."""


class BranchError(TaskSpaceError):
    """The path would leave its elbow branch (theta2 changing sign) or come too close to
    the stretched-arm singularity theta2 = 0 between the branches."""


class PlanningError(TaskSpaceError):
    """The time scaling failed (Toppra found no solution, the payload is too heavy...)."""


# ====================================================================== waypoints
def _number(name, value, limit, unit, where):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise WaypointError(f"{where}{name} = {value!r}: must be a number") from None
    if not math.isfinite(v):
        raise WaypointError(f"{where}{name} = {v}: must be finite")
    if abs(v) > limit:
        raise WaypointError(f"{where}{name} = {v:.6g} {unit}: must be within +-{limit:g} {unit} "
                            "(a sanity bound; the reach is checked against the robot)")
    return v


@dataclass(frozen=True)
class TaskWaypoint:
    """A tool pose to pass through.

    Attributes:
        x, y, z: the tool point in the world [m].
        yaw: the tool's rotation about the vertical [rad], taken literally (not modulo 2 pi).
        move: how the tool gets here from the previous waypoint: ``"linear"`` (straight
            line of the tool point, yaw linear) or ``"joint"`` (joint interpolation);
            ignored for the first waypoint.
        dwell_s: time to hold this pose after arriving [s] (the first waypoint: before
            starting).
        source: where the waypoint came from (e.g. ``"line 3 of cell.csv"``), for messages.
    """

    x: float
    y: float
    z: float
    yaw: float = 0.0
    move: str = "linear"
    dwell_s: float = 0.0
    source: str = field(default="", compare=False)

    def __post_init__(self):
        where = f"waypoint ({self.source}): " if self.source else "waypoint: "
        for name in ("x", "y", "z"):
            object.__setattr__(self, name, _number(name, getattr(self, name), MAX_COORDINATE_M, "m", where))
        object.__setattr__(self, "yaw", _number("yaw", self.yaw, MAX_YAW_RAD, "rad", where))
        dwell = _number("dwell_s", self.dwell_s, MAX_DWELL_S, "s", where)
        if dwell < 0:
            raise WaypointError(f"{where}dwell_s = {dwell}: must be >= 0")
        object.__setattr__(self, "dwell_s", dwell)
        move = str(self.move).strip().lower()
        if move not in MOVES:
            raise WaypointError(f"{where}move = {self.move!r}: must be one of {', '.join(MOVES)}")
        object.__setattr__(self, "move", move)

    @property
    def p(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])


def _as_waypoint(w) -> TaskWaypoint:
    if isinstance(w, TaskWaypoint):
        return w
    if isinstance(w, dict):
        return TaskWaypoint(**w)
    return TaskWaypoint(*w)


@dataclass(frozen=True)
class TaskPath:
    """Waypoints of the tool (at least two); ``waypoints`` accepts TaskWaypoint, dicts or
    tuples ``(x, y, z[, yaw[, move[, dwell_s]]])``."""

    waypoints: tuple
    name: str = "task path"

    def __post_init__(self):
        wps = tuple(_as_waypoint(w) for w in self.waypoints)
        if len(wps) < 2:
            raise WaypointError(f"task path '{self.name}': at least 2 waypoints are needed, got {len(wps)}")
        for i in range(len(wps) - 1):
            a, b = wps[i], wps[i + 1]
            if np.allclose(a.p, b.p, rtol=0, atol=1e-9) and abs(a.yaw - b.yaw) <= 1e-9:
                raise WaypointError(
                    f"task path '{self.name}': segment {i} ({_wp_name(i, a)} -> {_wp_name(i + 1, b)}) has zero "
                    "length (the poses coincide); merge the waypoints and hold with dwell_s")
        object.__setattr__(self, "waypoints", wps)

    def __len__(self):
        return len(self.waypoints)

    @property
    def points(self) -> np.ndarray:
        return np.array([w.p for w in self.waypoints])

    @property
    def yaws(self) -> np.ndarray:
        return np.array([w.yaw for w in self.waypoints])

    def stops(self) -> list[int]:
        """Indices of the waypoints where the robot is at rest (see the module docstring)."""
        wps = self.waypoints
        n = len(wps)
        out = [0]
        for i in range(1, n - 1):
            if wps[i].dwell_s > 0 or wps[i].move == "linear" or wps[i + 1].move == "linear":
                out.append(i)
        out.append(n - 1)
        return out


def _wp_name(i, w) -> str:
    return f"waypoint {i} ({w.source})" if w.source else f"waypoint {i}"


_CSV_REQUIRED = ("x", "y", "z", "yaw")
_CSV_OPTIONAL = ("move", "dwell_s")


def load_waypoints(path, kinematics: ScaraKinematics | None = None, check_reach: bool = True) -> TaskPath:
    """Waypoints from a CSV file with header ``x,y,z,yaw`` [m, m, m, rad] and optional
    columns ``move`` (linear|joint, empty: linear) and ``dwell_s`` (empty: 0).

    A UTF-8 byte-order mark, blank lines and lines starting with ``#`` are skipped. With
    ``check_reach`` every waypoint must have an IK solution inside the joint limits
    (either elbow; the branch for the whole path is chosen by :func:`joint_path`).
    Raises :class:`WaypointFileError` naming the line and the rule.
    """
    path = Path(path)
    if not path.exists():
        raise WaypointFileError(f"waypoint file not found: {path}")
    if not path.is_file():
        raise WaypointFileError(f"waypoint file {path} is not a regular file (a directory, a pipe or a device)")
    size = path.stat().st_size
    if size > MAX_WAYPOINT_BYTES:
        raise WaypointFileError(f"{path}: {size} bytes; a waypoint file may have at most {MAX_WAYPOINT_BYTES} bytes "
                                f"({MAX_WAYPOINTS} waypoints)")
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except UnicodeDecodeError as err:
        raise WaypointFileError(f"{path}: not UTF-8 text ({err.reason} at byte {err.start})") from None
    except csv.Error as err:
        raise WaypointFileError(f"{path}: not a CSV file ({err})") from None
    lines = [(k + 1, r) for k, r in enumerate(rows)
             if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not lines:
        raise WaypointFileError(f"{path}: empty; the header must be x,y,z,yaw[,move][,dwell_s]")
    header_line, header = lines[0]
    names = [c.strip().lower() for c in header]
    missing = [c for c in _CSV_REQUIRED if c not in names]
    unknown = [c for c in names if c not in _CSV_REQUIRED + _CSV_OPTIONAL]
    duplicate = sorted({c for c in names if names.count(c) > 1})
    if missing or unknown or duplicate:
        problems = []
        if missing:
            problems.append(f"missing column(s) {', '.join(missing)}")
        if unknown:
            problems.append(f"unknown column(s) {', '.join(repr(c) for c in unknown)}")
        if duplicate:
            problems.append(f"repeated column(s) {', '.join(duplicate)}")
        raise WaypointFileError(
            f"{path}: line {header_line}: the header must be x,y,z,yaw with optional move, dwell_s; "
            f"got {','.join(c.strip() for c in header)} ({'; '.join(problems)})")
    body = lines[1:]
    if len(body) < 2:
        raise WaypointFileError(f"{path}: at least 2 waypoints (rows after the header) are needed, got {len(body)}")
    if len(body) > MAX_WAYPOINTS:
        raise WaypointFileError(f"{path}: {len(body)} waypoints; a path may have at most {MAX_WAYPOINTS} "
                                "(split a longer job into several scenarios)")
    waypoints = []
    for line, row in body:
        if len(row) != len(names):
            raise WaypointFileError(f"{path}: line {line} has {len(row)} values; the header has {len(names)} "
                                    f"({','.join(names)})")
        values = dict(zip(names, (c.strip() for c in row)))
        kwargs = {}
        for c in ("x", "y", "z", "yaw") + (("dwell_s",) if "dwell_s" in values else ()):
            text = values[c]
            if c == "dwell_s" and text == "":
                continue
            try:
                v = float(text)
            except ValueError:
                raise WaypointFileError(f"{path}: line {line}, column {c}: {text!r} is not a number") from None
            if not math.isfinite(v):
                raise WaypointFileError(f"{path}: line {line}, column {c}: {text!r} is not finite")
            kwargs[c] = v
        if values.get("move", "") != "":
            kwargs["move"] = values["move"]
        try:
            waypoints.append(TaskWaypoint(source=f"line {line} of {path.name}", **kwargs))
        except WaypointError as err:
            raise WaypointFileError(f"{path}: line {line}: {err}") from None
    try:
        task = TaskPath(tuple(waypoints), name=path.stem)
    except WaypointError as err:
        raise WaypointFileError(f"{path}: {err}") from None
    if check_reach:
        kin = kinematics or _default_kinematics()
        for i, w in enumerate(task.waypoints):
            errors = []
            for elbow in ELBOWS:
                try:
                    kin.inverse(w.p, w.yaw, elbow=elbow)
                    break
                except UnreachableError as err:
                    errors.append(f"elbow {elbow}: {err}")
            else:
                raise WaypointFileError(f"{path}: {w.source.split(' of ')[0]} (waypoint {i}) is not reachable: "
                                        + "; ".join(errors))
    return task


# ====================================================================== joint path
@dataclass(frozen=True)
class JointMove:
    """One rest-to-rest move of a :class:`JointPath`.

    Attributes:
        start, end: the waypoint indices it joins (stops).
        kind: ``"linear"`` or ``"joint"``.
        path: Drake PiecewisePolynomial q(s), s in [0, 1] (4 rows, C2).
        samples: IK samples of a linear move (0 for a joint move).
        max_deviation_m: largest distance of the fitted tool point from the straight line at
            the check points (0 for a joint move).
    """

    start: int
    end: int
    kind: str
    path: object
    samples: int = 0
    max_deviation_m: float = 0.0


@dataclass(frozen=True)
class JointPath:
    """The joint-space form of a :class:`TaskPath`: one elbow branch, moves between stops."""

    task: TaskPath
    elbow: str
    q_waypoints: np.ndarray
    moves: tuple
    kinematics: ScaraKinematics
    wrist_turns: int  # the k of theta4 = theta1 + theta2 - yaw + 2 pi k


@lru_cache(maxsize=8)
def _kinematics_for(urdf_key, tool_offset):
    return ScaraKinematics.from_urdf(urdf_key, tool_offset=tool_offset)


def _default_kinematics():
    return _kinematics_for(None, (0.0, 0.0, 0.0))


def _limit_problem(kin, q, tol=1e-9):
    """(joint index, value) of the first joint of q (n, 4) outside its limits, or None."""
    lo, hi = np.array(kin.q_lower), np.array(kin.q_upper)
    bad = (q < lo - tol) | (q > hi + tol)
    if not bad.any():
        return None
    k, j = np.argwhere(bad)[0]
    return int(k), int(j)


def _branch_problem(q2, elbow, margin):
    sign = 1.0 if elbow == "up" else -1.0
    bad = sign * q2 < margin
    if not bad.any():
        return None
    return int(np.argmax(bad))


def _waypoint_q(kin, w, elbow, singular_margin):
    """The waypoint's theta1..theta3 (theta4 placeholder) on this branch, or an error message."""
    try:
        q = kin.inverse(w.p, w.yaw, elbow=elbow, check_limits=False)
    except UnreachableError as err:
        return None, f"{err}"
    lo, hi = np.array(kin.q_lower), np.array(kin.q_upper)
    for j in range(3):
        if not lo[j] - 1e-9 <= q[j] <= hi[j] + 1e-9:
            return None, (f"elbow {elbow}: {_JOINT_NAMES[j]} = {q[j]:.4g} {_UNITS[j]} is outside the joint limits "
                          f"[{lo[j]:.4g}, {hi[j]:.4g}]")
    if abs(q[1]) < singular_margin:
        return q, "singular"
    return q, None


def joint_path(task, kinematics: ScaraKinematics | None = None, elbow: str = "auto", *,
               position_tol: float = DEFAULT_POSITION_TOL,
               singular_margin: float = DEFAULT_SINGULAR_MARGIN, v_limit=None) -> JointPath:
    """The joint path of ``task`` (a :class:`TaskPath` or a list of waypoints) on one elbow
    branch; see the module docstring for the sampling and the checks.

    ``v_limit`` (default: the packaged URDF's) only spaces the via points of joint moves.
    Raises :class:`WorkspaceError` (out of reach / joint limits), :class:`BranchError`
    (the branch would change, or the singular stretch) or :class:`WaypointError`.
    """
    task = task if isinstance(task, TaskPath) else TaskPath(tuple(task))
    kin = kinematics or _default_kinematics()
    if elbow not in ELBOWS + ("auto",):
        raise WaypointError(f"elbow = {elbow!r}: choose one of up, down, auto")
    if not (position_tol > 0 and math.isfinite(position_tol)):
        raise WaypointError(f"position_tol = {position_tol!r}: must be finite and > 0")
    if not 0 <= singular_margin < math.pi / 2:
        raise WaypointError(f"singular_margin = {singular_margin!r}: must be in [0, pi/2) rad")
    wps = task.waypoints

    # ---- one branch for every waypoint
    results = {e: [_waypoint_q(kin, w, e, singular_margin) for w in wps] for e in ELBOWS}
    ok = {e: all(q is not None and msg is None for q, msg in results[e]) for e in ELBOWS}
    for i, w in enumerate(wps):  # unreachable in both branches: a workspace error
        if all(results[e][i][0] is None for e in ELBOWS):
            raise WorkspaceError(f"{_wp_name(i, w)} at ({w.x:.4g}, {w.y:.4g}, {w.z:.4g}) m, yaw {w.yaw:.4g} rad "
                                 f"is outside the workspace: " + "; ".join(
                                     f"elbow {e}: {results[e][i][1]}" if not results[e][i][1].startswith("elbow")
                                     else results[e][i][1] for e in ELBOWS))
    for i, w in enumerate(wps):
        if all(results[e][i][1] == "singular" for e in ELBOWS):
            q2 = results["up"][i][0][1]
            raise BranchError(
                f"{_wp_name(i, w)} at ({w.x:.4g}, {w.y:.4g}) m: theta2 = {q2:.4g} rad is within the singular "
                f"margin {singular_margin:g} rad of the stretched arm (theta2 = 0, the boundary between the "
                f"elbow branches; the reach is {kin.l1 + kin.l2:.4g} m)")
    if elbow == "auto":
        chosen = next((e for e in ELBOWS if ok[e]), None)
        if chosen is None:
            only = {e: [i for i in range(len(wps)) if results[e][i][1] is None] for e in ELBOWS}
            need_up = [i for i in only["up"] if i not in only["down"]]
            need_down = [i for i in only["down"] if i not in only["up"]]
            raise BranchError(
                f"task path '{task.name}': no single elbow branch reaches every waypoint (waypoints "
                f"{need_up} only with elbow up, {need_down} only with elbow down); the path would have to "
                "cross theta2 = 0 (the stretched arm) between them")
        elbow = chosen
    for i, w in enumerate(wps):
        q, msg = results[elbow][i]
        if msg is None:
            continue
        other = "down" if elbow == "up" else "up"
        if msg == "singular":
            raise BranchError(
                f"{_wp_name(i, w)}: theta2 = {q[1]:.4g} rad is within the singular margin {singular_margin:g} rad "
                "of the stretched arm (theta2 = 0, the boundary between the elbow branches)")
        if results[other][i][1] is None:
            raise BranchError(f"{_wp_name(i, w)} needs elbow {other} ({msg}); the path keeps one branch, elbow "
                              f"{elbow}, and switching would cross theta2 = 0 (the stretched arm)")
        raise WorkspaceError(f"{_wp_name(i, w)}: {msg}")

    q_wp = np.array([results[elbow][i][0] for i in range(len(wps))])
    arm_yaw = q_wp[:, 0] + q_wp[:, 1] - task.yaws  # theta4 without the 2 pi k
    k_wrist = _wrist_turns(kin, arm_yaw, task)
    q_wp[:, 3] = arm_yaw + 2 * np.pi * k_wrist

    # ---- moves between stops
    stops = task.stops()
    moves = []
    for a, b in zip(stops[:-1], stops[1:]):
        if wps[b].move == "linear":
            moves.append(_linear_move(kin, task, a, elbow, k_wrist, position_tol, singular_margin))
        else:
            moves.append(_joint_move(kin, task, a, b, q_wp, elbow, singular_margin,
                                     v_limit if v_limit is not None else _default_params_for(None).v_limit))
    return JointPath(task=task, elbow=elbow, q_waypoints=q_wp, moves=tuple(moves), kinematics=kin,
                     wrist_turns=int(k_wrist))


def _wrist_turns(kin, arm_yaw, task):
    """The one k with theta4 = arm_yaw + 2 pi k inside the wrist's limits at every waypoint
    (the smallest max |theta4| among those)."""
    lo, hi = kin.q_lower[3], kin.q_upper[3]
    k0 = np.round(-arm_yaw[0] / (2 * np.pi))
    candidates = [k for k in np.arange(k0 - 3, k0 + 4)
                  if np.all(arm_yaw + 2 * np.pi * k >= lo - 1e-9) and np.all(arm_yaw + 2 * np.pi * k <= hi + 1e-9)]
    if not candidates:
        span = float(np.ptp(arm_yaw))
        i = int(np.argmax(np.abs(arm_yaw - arm_yaw[0])))
        raise WorkspaceError(
            f"task path '{task.name}': the yaw sequence turns the wrist by {span:.4g} rad (up to "
            f"{_wp_name(i, task.waypoints[i])}) and no k in theta4 = theta1 + theta2 - yaw + 2 pi k keeps "
            f"theta4 inside its limits [{lo:.4g}, {hi:.4g}] rad at every waypoint (yaw is taken literally, "
            "not modulo 2 pi)")
    return min(candidates, key=lambda k: np.max(np.abs(arm_yaw + 2 * np.pi * k)))


def _segment_name(task, a, b, kind):
    wps = task.waypoints
    return f"segment {a} ({kind}, {_wp_name(a, wps[a])} -> {_wp_name(b, wps[b])})"


def _check_samples(kin, task, a, b, kind, s, q, elbow, singular_margin, points=None):
    """Joint limits and branch along samples q (n, 4) at parameters s of a move."""
    name = _segment_name(task, a, b, kind)
    problem = _limit_problem(kin, q)
    if problem is not None:
        k, j = problem
        where = ""
        if points is not None:
            where = f" (tool point ({points[k][0]:.4g}, {points[k][1]:.4g}, {points[k][2]:.4g}) m)"
        hint = ""
        if j == 1:
            hint = (f"; the line passes closer than {kin.reach[0]:.4g} m to the shoulder axis, the inner reach "
                    "that theta2's limits allow")
        elif j == 3:
            hint = "; the yaw sequence winds the wrist past its range"
        lo, hi = kin.q_lower[j], kin.q_upper[j]
        raise WorkspaceError(f"{name} leaves the joint limits at s = {s[k]:.3f}{where}: {_JOINT_NAMES[j]} = "
                             f"{q[k, j]:.4g} {_UNITS[j]} is outside [{lo:.4g}, {hi:.4g}]{hint}")
    k = _branch_problem(q[:, 1], elbow, singular_margin)
    if k is not None:
        sign = 1.0 if elbow == "up" else -1.0
        what = ("theta2 changes sign (the elbow would switch branch)" if sign * q[k, 1] < 0 else
                f"theta2 = {q[k, 1]:.4g} rad comes within the singular margin {singular_margin:g} rad of the "
                "stretched arm (theta2 = 0, the boundary between the elbow branches)")
        raise BranchError(f"{name}, elbow {elbow}: at s = {s[k]:.3f} {what}")


def _linear_move(kin, task, a, elbow, k_wrist, position_tol, singular_margin):

    b = a + 1
    wa, wb = task.waypoints[a], task.waypoints[b]
    pa, pb = wa.p, wb.p
    length = float(np.linalg.norm(pb - pa))
    n = max(_MIN_SAMPLES, int(math.ceil(length / _LINEAR_STEP_M)) + 1)
    name = _segment_name(task, a, b, "linear")

    def line(s):
        s = np.asarray(s, dtype=float)
        return pa + s[..., None] * (pb - pa), wa.yaw + s * (wb.yaw - wa.yaw)

    def ik(s):
        p, yaw = line(s)
        q = np.empty((len(s), 4))
        for i in range(len(s)):
            try:
                q[i] = kin.inverse(p[i], yaw[i], elbow=elbow, check_limits=False)
            except UnreachableError as err:
                raise WorkspaceError(f"{name} leaves the workspace at s = {s[i]:.3f}: {err}") from None
        q[:, 3] = q[:, 0] + q[:, 1] - yaw + 2 * np.pi * k_wrist
        _check_samples(kin, task, a, b, "linear", s, q, elbow, singular_margin, points=p)
        return q

    while True:
        s = np.linspace(0.0, 1.0, n)
        q = ik(s)
        pp = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(s, q.T, False)
        mid = 0.5 * (s[:-1] + s[1:])
        q_mid = pp.vector_values(mid).T
        p_fit, yaw_fit = kin.forward(q_mid)
        p_line, _ = line(mid)
        deviation = float(np.max(np.linalg.norm(p_fit - p_line, axis=1)))
        if deviation <= position_tol:
            _check_samples(kin, task, a, b, "linear", mid, q_mid, elbow, singular_margin, points=p_fit)
            return JointMove(start=a, end=b, kind="linear", path=pp, samples=n, max_deviation_m=deviation)
        if n >= _MAX_SAMPLES:
            raise BranchError(f"{name}: {n} IK samples still leave the fitted path {deviation:.3g} m off the "
                              f"straight line (tolerance {position_tol:g} m); the segment runs too close to a "
                              "singularity")
        n = 2 * n - 1


def _joint_move(kin, task, a, b, q_wp, elbow, singular_margin, v_limit):

    q = q_wp[a:b + 1]
    if b == a + 1:
        pp = PiecewisePolynomial.FirstOrderHold([0.0, 1.0], q.T)
        return JointMove(start=a, end=b, kind="joint", path=pp)
    dt = np.max(np.abs(np.diff(q, axis=0)) / np.array(v_limit), axis=1)  # minimum times at the velocity limits
    if np.any(dt <= 0):
        i = a + int(np.argmax(dt <= 0))
        raise WaypointError(f"{_segment_name(task, i, i + 1, 'joint')}: the joint positions coincide")
    breaks = np.concatenate([[0.0], np.cumsum(dt)]) / np.sum(dt)
    pp = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(breaks, q.T, False)
    s = np.linspace(0.0, 1.0, 200 * (b - a) + 1)
    _check_samples(kin, task, a, b, "joint", s, pp.vector_values(s).T, elbow, singular_margin)
    return JointMove(start=a, end=b, kind="joint", path=pp)


# ====================================================================== dynamics for Toppra
@lru_cache(maxsize=8)
def _default_params_for(urdf_key):

    return ScaraParameters.from_urdf(urdf_key)


@lru_cache(maxsize=16)
def _cached_plant(urdf_key, payload_kg, payload_radius_m):
    return _build_toppra_plant(urdf_key, payload_kg, payload_radius_m)


def toppra_plant(payload_kg: float = 0.0, payload_radius_m: float = 0.0, urdf=None):
    """A finalized standalone SCARA MultibodyPlant whose *default* dynamics include a payload.

    Toppra evaluates M, C and gravity in a context it creates with ``CreateDefaultContext``,
    so the payload must be part of the plant's defaults: it is a rigid body welded to the
    tool body at the tool frame's origin (on the wrist axis), a point mass (radius 0) or a
    disk of ``payload_radius_m`` (izz = m r^2 / 2), as in ``ScaraParameters.with_payload``.
    Cached per (urdf, payload).
    """
    if not (math.isfinite(payload_kg) and payload_kg >= 0):
        raise PlanningError(f"payload_kg = {payload_kg!r}: must be finite and >= 0")
    if not (math.isfinite(payload_radius_m) and payload_radius_m >= 0):
        raise PlanningError(f"payload_radius_m = {payload_radius_m!r}: must be finite and >= 0")
    return _cached_plant(None if urdf is None else str(urdf), float(payload_kg), float(payload_radius_m))


def _build_toppra_plant(urdf, payload_kg, payload_radius_m):


    path = Path(urdf) if urdf is not None else default_urdf_path()
    if not path.is_file():
        raise FileNotFoundError(f"URDF file not found: {path}")
    plant = MultibodyPlant(0.0)
    parser = Parser(plant)
    parser.SetStrictParsing()
    try:
        (model,) = parser.AddModels(str(path))
    except RuntimeError as err:
        raise ModelStructureError(f"URDF {path} could not be parsed: {err}") from err
    joints = [plant.get_joint(j) for j in plant.GetJointIndices(model)]
    children = {j.child_body().index() for j in joints}
    parents = {j.parent_body().index() for j in joints}
    roots = [b for b in plant.GetBodyIndices(model) if b not in children]
    leaves = [b for b in children if b not in parents]
    if len(roots) != 1 or len(leaves) != 1:
        raise ModelStructureError(f"URDF {path}: expected one serial chain (1 root, 1 tool link), found "
                                  f"{len(roots)} root(s) and {len(leaves)} leaf link(s)")
    plant.WeldFrames(plant.world_frame(), plant.get_body(roots[0]).body_frame())
    tool = plant.get_body(leaves[0])
    if payload_kg > 0:
        r2 = payload_radius_m ** 2  # a thin disk (radius 0: a point mass)
        inertia = SpatialInertia.MakeFromCentralInertia(
            payload_kg, np.zeros(3), RotationalInertia(payload_kg * r2 / 4, payload_kg * r2 / 4, payload_kg * r2 / 2))
        body = plant.AddRigidBody("payload", model, inertia)
        plant.WeldFrames(tool.body_frame(), body.body_frame(), RigidTransform())
    plant.Finalize()
    if scara_joints(plant, where=f"URDF {path}")[3].child_body().index() != tool.index():
        raise ModelStructureError(f"URDF {path}: the tool link is not the wrist's child")
    return plant


# ====================================================================== s(t) profiles
class _SProfile:
    """Toppra's s(t): piecewise quadratic (constant s-ddot u_k between its knots), rebuilt
    from the gridpoints and Toppra's s-dot at them so that s and s-dot are exactly
    continuous; extended by s = 0 before and s = 1 after (at rest)."""

    def __init__(self, grid, sd):
        grid = np.asarray(grid, float)
        sd = np.asarray(sd, float)
        delta = np.diff(grid)
        if np.any(sd[1:-1] <= 0):
            raise PlanningError("Toppra returned s-dot = 0 inside a move")
        self.s = grid
        self.sd = sd
        self.u = (sd[1:] ** 2 - sd[:-1] ** 2) / (2 * delta)
        dt = 2 * delta / (sd[1:] + sd[:-1])
        self.t = np.concatenate([[0.0], np.cumsum(dt)])
        self.T = float(self.t[-1])
        self.S = float(grid[-1])
        I = np.zeros_like(grid)  # noqa: E741 - the integral of s
        I[1:] = np.cumsum(grid[:-1] * dt + sd[:-1] * dt ** 2 / 2 + self.u * dt ** 3 / 6)
        self.I = I

    @classmethod
    def from_toppra(cls, s_traj, grid):
        n = s_traj.get_number_of_segments()
        sd = np.zeros(n + 1)
        for k in range(n):
            c = s_traj.getPolynomial(k, 0, 0).GetCoefficients()
            sd[k] = c[1] if len(c) > 1 else 0.0
        return cls(grid, np.maximum(sd, 0.0))

    def eval(self, t):
        """(I, s, sd, sdd) at times t (any shape)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        k = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.u) - 1)
        tau = t - self.t[k]
        s0, sd0, u = self.s[k], self.sd[k], self.u[k]
        s = s0 + sd0 * tau + 0.5 * u * tau ** 2
        sd = sd0 + u * tau
        I = self.I[k] + s0 * tau + sd0 * tau ** 2 / 2 + u * tau ** 3 / 6  # noqa: E741
        sdd = u
        before, after = t < 0, t > self.T
        s = np.where(before, 0.0, np.where(after, self.S, s))
        sd = np.where(before | after, 0.0, sd)
        sdd = np.where(before | after, 0.0, sdd)
        I = np.where(before, 0.0, np.where(after, self.I[-1] + self.S * (t - self.T), I))  # noqa: E741
        return I, s, sd, sdd


class _TimedMove:
    """A move's path q(s) with its smoothed, stretched s(t): duration (T + w) k."""

    def __init__(self, move: JointMove, profile: _SProfile, width: float, stretch: float = 1.0):
        self.move = move
        self.profile = profile
        self.width = float(width)
        self.stretch = float(stretch)
        self._d1 = move.path.derivative(1)
        self._d2 = move.path.derivative(2)

    @property
    def duration(self) -> float:
        return (self.profile.T + self.width) * self.stretch

    def knot_times(self, max_step):
        """Local times where the smoothed s-ddot has kinks (Toppra's knots and the same + w,
        stretched), filled so that no step exceeds ``max_step``; steps below 1e-6 s merged."""
        kinks = np.concatenate([self.profile.t, self.profile.t + self.width]) * self.stretch
        t = np.unique(np.clip(np.concatenate([kinks, [0.0, self.duration]]), 0.0, self.duration))
        keep = np.concatenate([[True], np.diff(t) > 1e-6])
        t = t[keep]
        t[-1] = self.duration
        out = [t[:1]]
        for a, b in zip(t[:-1], t[1:]):
            n = max(1, int(math.ceil((b - a) / max_step)))
            out.append(np.linspace(a, b, n + 1)[1:])
        return np.concatenate(out)

    def s_of_t(self, t):
        """(s, sd, sdd) at local times t in [0, duration]."""
        t = np.asarray(t, float) / self.stretch
        w, k = self.width, self.stretch
        if w == 0:
            _, s, sd, sdd = self.profile.eval(t)
        else:  # moving average over [t - w, t] of the raw profile (local time t = t_raw + w/2)
            Ip, sp, sdp, _ = self.profile.eval(t)
            Im, sm, sdm, _ = self.profile.eval(t - w)
            s = (Ip - Im) / w
            sd = (sp - sm) / w
            sdd = (sdp - sdm) / w
        return np.clip(s, 0.0, self.profile.S), sd / k, sdd / k ** 2

    def q_of_t(self, t):
        """(q, qd, qdd), each (n, 4), at local times t (1-D)."""
        s, sd, sdd = self.s_of_t(t)
        q = self.move.path.vector_values(s).T
        dq = self._d1.vector_values(s).T
        ddq = self._d2.vector_values(s).T
        return q, dq * sd[:, None], ddq * (sd ** 2)[:, None] + dq * sdd[:, None]


def _ratios(model, q, qd, qdd, v_cap, tau_cap):
    tau = model.inverse_dynamics(q, qd, qdd)
    return np.abs(qd) / v_cap, np.abs(tau) / tau_cap, tau


def _stretch_to_limits(tm: _TimedMove, model, v_cap, tau_cap, iterations=12):
    """Slow the move uniformly until |qd| <= v_cap and |tau| <= tau_cap on the check grid."""
    for _ in range(iterations):
        t = np.linspace(0.0, tm.duration, max(400, int(math.ceil(tm.duration / CHECK_DT)) + 1))
        q, qd, qdd = tm.q_of_t(t)
        rv, rt, tau = _ratios(model, q, qd, qdd, v_cap, tau_cap)
        worst = max(rv.max(), rt.max())
        if worst <= 1.0:
            return
        g = np.abs(model.gravity(q))
        dyn = np.max((np.abs(tau) - g) / np.maximum(tau_cap - g, 1e-12))
        factor = max(rv.max(), math.sqrt(max(dyn, 1.0)), 1.0 + 1e-6)
        tm.stretch = float(tm.stretch * factor * (1.0 + 1e-4))
    raise PlanningError(f"move {tm.move.start} -> {tm.move.end}: could not meet the limits by slowing down "
                        f"(worst ratio {worst:.4g} after {iterations} steps)")


def _quintic_coeffs(h, p0, v0, a0, p1, v1, a1):
    """Coefficients (6, ...) in local time of the quintic matching p, v, a at 0 and h."""
    D = p1 - (p0 + v0 * h + 0.5 * a0 * h * h)
    V = v1 - (v0 + a0 * h)
    A = a1 - a0
    return np.stack([p0, v0, 0.5 * a0,
                     (10 * D - 4 * V * h + 0.5 * A * h * h) / h ** 3,
                     (-15 * D + 7 * V * h - A * h * h) / h ** 4,
                     (6 * D - 3 * V * h + 0.5 * A * h * h) / h ** 5])


# ====================================================================== result
@dataclass
class PlanReport:
    """What :func:`plan` measured (times in s, ratios against margin x the URDF limits)."""

    margin: float
    payload_kg: float
    elbow: str
    smoothing_s: float
    planning_time_s: float
    cycle_time_s: float
    time_optimal_bound_s: float | None
    toppra_time_s: float
    move_durations_s: tuple
    stretch: tuple
    grid_points: tuple
    ik_samples: tuple
    max_path_deviation_m: float
    worst_velocity_ratio: float
    worst_torque_ratio: float
    worst_velocity_ratio_raw: float
    worst_torque_ratio_raw: float
    max_acceleration_jump: float
    max_acceleration_jump_raw: tuple
    max_jerk: tuple

    def summary(self) -> str:
        bound = (f"{self.time_optimal_bound_s:.4f} s (x{self.cycle_time_s / self.time_optimal_bound_s:.3f})"
                 if self.time_optimal_bound_s else "not computed")
        return (f"cycle {self.cycle_time_s:.4f} s at margin {self.margin:g}, payload {self.payload_kg:g} kg; "
                f"time-optimal bound (margin 1.0) {bound}; planned in {self.planning_time_s * 1e3:.0f} ms; "
                f"worst |qd|/cap {self.worst_velocity_ratio:.4f}, |tau|/cap {self.worst_torque_ratio:.4f}")


class TaskTrajectory(Trajectory):
    """A planned task-space path as a reference: ``evaluate(t) -> (q, qd, qdd)`` (..., 4),
    held at the end points outside [0, duration]; at rest at the first waypoint at t = 0."""

    def __init__(self, name, description, pp, timeline, joint_path, report):
        super().__init__(name, description, float(pp.end_time()))
        self._pp = pp
        self._d1 = pp.derivative(1)
        self._d2 = pp.derivative(2)
        self._timeline = timeline  # [(t0, _TimedMove | None (dwell), duration, q)]
        self.joint_path = joint_path
        self.report = report
        q0 = joint_path.q_waypoints[0]
        self.x0 = join(q0, np.zeros(4))
        self.move_intervals = tuple((t0, t0 + d) for t0, tm, d, _ in timeline if tm is not None)
        self.dwell_intervals = tuple((t0, t0 + d) for t0, tm, d, _ in timeline if tm is None and d > 0)

    @property
    def task(self) -> TaskPath:
        return self.joint_path.task

    @property
    def segments(self) -> tuple:
        """The timeline in task terms: ``(t0, t1, start, end)`` per move from waypoint
        ``start`` to waypoint ``end``, and per dwell at waypoint ``start == end``, in time
        order."""
        out, at = [], 0
        for t0, tm, d, _ in self._timeline:
            if tm is None:
                out.append((float(t0), float(t0 + d), at, at))
            else:
                out.append((float(t0), float(t0 + d), tm.move.start, tm.move.end))
                at = tm.move.end
        return tuple(out)

    def as_piecewise_polynomial(self):
        """The positions as a Drake PiecewisePolynomial (4 rows; C2; ``derivative(1)``,
        ``derivative(2)`` give qd, qdd), e.g. for a ``TrajectorySource``."""
        return self._pp

    piecewise_polynomial = as_piecewise_polynomial

    def events(self) -> tuple:
        """The start of every move after the first (each starts from rest)."""
        return tuple(t0 for t0, _ in self.move_intervals if t0 > 0)

    def evaluate(self, t):
        if np.ndim(t) == 0:
            tc = min(max(float(t), 0.0), self.duration)
            inside = 0.0 <= float(t) <= self.duration
            q = self._pp.value(tc).ravel()
            if not inside:
                return q, np.zeros(4), np.zeros(4)
            return q, self._d1.value(tc).ravel(), self._d2.value(tc).ravel()
        t = np.asarray(t, dtype=float)
        flat = t.ravel()
        tc = np.clip(flat, 0.0, self.duration)
        inside = ((flat >= 0.0) & (flat <= self.duration))[:, None]
        q = self._pp.vector_values(tc).T
        qd = self._d1.vector_values(tc).T * inside
        qdd = self._d2.vector_values(tc).T * inside
        shape = t.shape + (4,)
        return q.reshape(shape), qd.reshape(shape), qdd.reshape(shape)

    def evaluate_exact(self, t):
        """(q, qd, qdd) of the composition q(s(t)) the polynomial was fitted to (1-D t)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = [np.zeros((len(t), 4)) for _ in range(3)]
        tc = np.clip(t, 0.0, self.duration)
        for t0, tm, d, q_hold in self._timeline:
            sel = (tc >= t0) & (tc <= t0 + d)
            if not sel.any():
                continue
            if tm is None:
                out[0][sel] = q_hold
                out[1][sel] = 0.0
                out[2][sel] = 0.0
            else:
                q, qd, qdd = tm.q_of_t(tc[sel] - t0)
                out[0][sel], out[1][sel], out[2][sel] = q, qd, qdd
        return tuple(out)

    def tool_pose(self, t):
        """Tool point (..., 3) and yaw (...) along the trajectory (forward kinematics)."""
        q, _, _ = self.evaluate(t)
        return self.joint_path.kinematics.forward(q)


# ====================================================================== limits
@dataclass(frozen=True)
class LimitCheck:
    """Worst |qd| / (margin v_limit) and |tau| / (margin effort_limit) along a trajectory."""

    worst_velocity_ratio: float
    velocity_joint: int
    velocity_time_s: float
    worst_torque_ratio: float
    torque_joint: int
    torque_time_s: float
    samples: int


def _caps(params, margin):
    v = margin * np.array(params.v_limit, dtype=float)
    tau = margin * np.array(params.effort_limit, dtype=float)
    return v, tau


def verify_limits(trajectory, payload_kg: float = 0.0, margin: float = DEFAULT_MARGIN, params=None,
                  payload_radius_m: float = 0.0, dt: float = CHECK_DT) -> LimitCheck:
    """Sample ``trajectory`` every ``dt`` and compare |qd| with margin x v_limit and the
    torques of ``ScaraModel(params.with_payload(payload_kg))`` (friction included) with
    margin x effort_limit (``params``: the packaged URDF's)."""

    params = params or _default_params_for(None)
    model = ScaraModel(params.with_payload(payload_kg, payload_radius_m))
    v_cap, tau_cap = _caps(params, margin)
    n = int(math.ceil(trajectory.duration / dt)) + 1
    t = np.linspace(0.0, trajectory.duration, n)
    q, qd, qdd = trajectory.evaluate(t)
    rv, rt, _ = _ratios(model, q, qd, qdd, v_cap, tau_cap)
    iv = np.unravel_index(np.argmax(rv), rv.shape)
    it = np.unravel_index(np.argmax(rt), rt.shape)
    return LimitCheck(float(rv[iv]), int(iv[1]), float(t[iv[0]]), float(rt[it]), int(it[1]), float(t[it[0]]), n)


# ====================================================================== planning
def _toppra_move(move: JointMove, plant, v_cap, tau_toppra, grid_points):

    options = CalcGridPointsOptions(max_err=1e-3, max_iter=100, max_seg_length=0.05, min_points=grid_points)
    grid = Toppra.CalcGridPoints(move.path, options)
    toppra = Toppra(move.path, plant, grid)
    toppra.AddJointVelocityLimit(-v_cap, v_cap)
    toppra.AddJointTorqueLimit(-tau_toppra, tau_toppra)
    s = toppra.SolvePathParameterization()
    if s is None:
        raise PlanningError(f"Toppra found no time scaling of the move from waypoint {move.start} to {move.end} "
                            "within the limits")
    return _SProfile.from_toppra(s, grid), len(grid)


def plan(task, *, payload_kg: float = 0.0, payload_radius_m: float = 0.0, margin: float = DEFAULT_MARGIN,
         elbow: str = "auto", urdf=None, tool_offset=(0.0, 0.0, 0.0),
         smoothing_s: float = DEFAULT_SMOOTHING_S, grid_points: int = DEFAULT_GRID_POINTS,
         fit_dt: float = DEFAULT_FIT_DT, position_tol: float = DEFAULT_POSITION_TOL,
         singular_margin: float = DEFAULT_SINGULAR_MARGIN, compute_bound: bool = True,
         name: str | None = None) -> TaskTrajectory:
    """Plan ``task`` (a :class:`TaskPath`, a list of waypoints or a :class:`JointPath`):
    IK on one branch, Toppra per move within ``margin`` x the URDF's velocity and effort
    limits for the nominal model plus ``payload_kg``, smoothed to C2 (see the module
    docstring). ``compute_bound`` also runs Toppra at margin 1.0 for
    ``report.time_optimal_bound_s``."""

    start = time.perf_counter()
    if not (math.isfinite(margin) and 0 < margin <= 1):
        raise PlanningError(f"margin = {margin!r}: must be in (0, 1] (a fraction of the URDF limits)")
    if not (math.isfinite(smoothing_s) and MIN_SMOOTHING_S <= smoothing_s <= 1.0):
        raise PlanningError(f"smoothing_s = {smoothing_s!r}: must be in [{MIN_SMOOTHING_S:g}, 1] s (the width of "
                            "the moving average that makes the acceleration continuous)")
    if not (math.isfinite(fit_dt) and 1e-5 <= fit_dt <= 0.1):
        raise PlanningError(f"fit_dt = {fit_dt!r}: must be in [1e-5, 0.1] s")
    if int(grid_points) < 10:
        raise PlanningError(f"grid_points = {grid_points!r}: must be >= 10")
    urdf_key = None if urdf is None else str(urdf)
    params = _default_params_for(urdf_key)
    plant = toppra_plant(payload_kg, payload_radius_m, urdf)
    if isinstance(task, JointPath):
        jp = task
    else:
        kin = _kinematics_for(urdf_key, tuple(float(v) for v in tool_offset))
        jp = joint_path(task, kin, elbow, position_tol=position_tol, singular_margin=singular_margin,
                        v_limit=params.v_limit)
    model = ScaraModel(params.with_payload(payload_kg, payload_radius_m))
    b = np.array(params.b, dtype=float)

    def toppra_caps(m):
        v_cap, tau_cap = _caps(params, m)
        tau_toppra = tau_cap - b * v_cap  # reserve the friction at the velocity cap
        g = np.abs(model.gravity(jp.q_waypoints)).max(axis=0)
        if np.any(tau_toppra <= g):
            j = int(np.argmax(tau_toppra - g <= 0))
            raise PlanningError(
                f"payload {payload_kg:g} kg: {_JOINT_NAMES[j]} needs {g[j]:.4g} {_EFFORT_UNITS[j]} to hold it "
                f"against gravity, more than the {tau_toppra[j]:.4g} {_EFFORT_UNITS[j]} left of margin {m:g} x "
                f"effort limit {params.effort_limit[j]:g} {_EFFORT_UNITS[j]} after the friction reserve")
        return v_cap, tau_cap, tau_toppra

    v_cap, tau_cap, tau_toppra = toppra_caps(margin)
    timed, grids, raw_ratios, raw_jumps = [], [], [], np.zeros(4)
    for move in jp.moves:
        profile, n_grid = _toppra_move(move, plant, v_cap, tau_toppra, int(grid_points))
        grids.append(n_grid)
        raw = _TimedMove(move, profile, 0.0)
        # the raw profile against the limits (Toppra's discretization) and its q-ddot jumps
        t = np.linspace(0.0, raw.duration, max(400, int(math.ceil(raw.duration / CHECK_DT)) + 1))
        rv, rt, _ = _ratios(model, *raw.q_of_t(t), v_cap, tau_cap)
        raw_ratios.append((rv.max(), rt.max()))
        knots = profile.t[1:-1]
        if len(knots):
            eps = 1e-9 * max(raw.duration, 1.0)
            jump = np.abs(raw.q_of_t(knots + eps)[2] - raw.q_of_t(knots - eps)[2]).max(axis=0)
            raw_jumps = np.maximum(raw_jumps, jump)
        tm = _TimedMove(move, profile, smoothing_s)
        _stretch_to_limits(tm, model, v_cap, tau_cap)
        timed.append(tm)
    toppra_time = sum(tm.profile.T for tm in timed)

    bound = None
    if compute_bound:
        _, _, tau_toppra_1 = toppra_caps(1.0)
        v_cap_1, _ = _caps(params, 1.0)
        bound = sum(_toppra_move(m, plant, v_cap_1, tau_toppra_1, int(grid_points))[0].T for m in jp.moves)

    # ---- timeline: dwell at waypoint 0, move, dwell at its end, ...
    wps = jp.task.waypoints
    dwell_total = sum(w.dwell_s for w in wps)
    fit_dt = min(fit_dt, smoothing_s / 4)  # >= 4 Hermite pieces across the smoothing window
    traj_name = name or jp.task.name
    description = (f"task-space path '{jp.task.name}': {len(wps)} waypoints, {len(timed)} moves, elbow {jp.elbow}, "
                   f"payload {payload_kg:g} kg, margin {margin:g}")
    for attempt in range(4):  # the polynomial fit can add a little to the exact composition's peaks
        timeline = _timeline(wps, jp, timed)
        pp, jump = _fit_polynomial(timeline, fit_dt)
        traj = TaskTrajectory(traj_name, description, pp, timeline, jp, None)
        check = verify_limits(traj, payload_kg, margin, params, payload_radius_m)
        if max(check.worst_velocity_ratio, check.worst_torque_ratio) <= 1.0 or attempt == 3:
            break
        for t0, tm, d, _ in timeline:  # slow down each move that exceeds a cap on the polynomial
            if tm is not None:
                t = np.linspace(t0, t0 + d, max(400, int(math.ceil(d / CHECK_DT)) + 1))
                rv, rt, _ = _ratios(model, *traj.evaluate(t), v_cap, tau_cap)
                factor = max(rv.max(), math.sqrt(rt.max()))
                if factor > 1.0:
                    tm.stretch = float(tm.stretch * factor * (1.0 + 1e-4))
    traj.report = PlanReport(
        margin=float(margin), payload_kg=float(payload_kg), elbow=jp.elbow, smoothing_s=float(smoothing_s),
        planning_time_s=0.0, cycle_time_s=float(pp.end_time()),
        time_optimal_bound_s=None if bound is None else float(bound + dwell_total),
        toppra_time_s=float(toppra_time + dwell_total),
        move_durations_s=tuple(float(tm.duration) for tm in timed), stretch=tuple(float(tm.stretch) for tm in timed),
        grid_points=tuple(grids), ik_samples=tuple(m.samples for m in jp.moves),
        max_path_deviation_m=float(max(m.max_deviation_m for m in jp.moves)),
        worst_velocity_ratio=check.worst_velocity_ratio, worst_torque_ratio=check.worst_torque_ratio,
        worst_velocity_ratio_raw=float(max(r[0] for r in raw_ratios)),
        worst_torque_ratio_raw=float(max(r[1] for r in raw_ratios)),
        max_acceleration_jump=float(jump), max_acceleration_jump_raw=tuple(float(v) for v in raw_jumps),
        max_jerk=tuple(float(v) for v in np.max(np.abs(pp.derivative(3).vector_values(
            np.linspace(0.0, traj.duration, int(math.ceil(traj.duration / CHECK_DT)) + 1))), axis=1)))
    traj.report.planning_time_s = time.perf_counter() - start
    return traj


def _timeline(wps, jp, timed):
    """[(t0, _TimedMove or None for a dwell, duration, held q)]: dwell at waypoint 0, move,
    dwell at its end, ..."""
    timeline = []
    t0 = 0.0
    if wps[0].dwell_s > 0:
        timeline.append((t0, None, wps[0].dwell_s, jp.q_waypoints[0]))
        t0 += wps[0].dwell_s
    for tm in timed:
        timeline.append((t0, tm, tm.duration, None))
        t0 += tm.duration
        end = tm.move.end
        if wps[end].dwell_s > 0:
            timeline.append((t0, None, wps[end].dwell_s, jp.q_waypoints[end]))
            t0 += wps[end].dwell_s
    return timeline


def _fit_polynomial(timeline, fit_dt):
    """One PiecewisePolynomial of quintic Hermite pieces through (q, qd, qdd) of every move
    (knots: :meth:`_TimedMove.knot_times`), and constant pieces for the dwells; also the largest jump of q-ddot
    between adjacent pieces (from the coefficients: 0 up to rounding)."""

    breaks = [0.0]
    coeffs = []  # (6, 4) per piece
    for t0, tm, d, q_hold in timeline:
        if tm is None:
            c = np.zeros((6, 4))
            c[0] = q_hold
            coeffs.append(c)
            breaks.append(t0 + d)
            continue
        t = tm.knot_times(fit_dt)
        q, qd, qdd = tm.q_of_t(t)
        # exact rest at the ends (the smoothed profile gives 0 up to rounding)
        qd[0] = qd[-1] = qdd[0] = qdd[-1] = 0.0
        h = np.diff(t)[:, None]
        c = _quintic_coeffs(h, q[:-1], qd[:-1], qdd[:-1], q[1:], qd[1:], qdd[1:])  # (6, n, 4)
        coeffs.extend(np.moveaxis(c, 1, 0))
        breaks.extend((t0 + t[1:]).tolist())
    polys = [np.array([[Polynomial(c[:, j])] for j in range(4)]) for c in coeffs]
    h = np.diff(breaks)[:, None]
    c = np.array(coeffs)  # (pieces, 6, 4)
    qdd_end = 2 * c[:, 2] + 6 * c[:, 3] * h + 12 * c[:, 4] * h ** 2 + 20 * c[:, 5] * h ** 3
    jump = float(np.max(np.abs(qdd_end[:-1] - 2 * c[1:, 2]))) if len(c) > 1 else 0.0
    return PiecewisePolynomial(polys, breaks), jump


# ====================================================================== the datasheet cycle
ADEPT_DISTANCE_M = 0.305
ADEPT_HEIGHT_M = 0.025
#: default start of the cycle: 0.40 m in front of the shoulder axis, the 305 mm stroke along
#: +y centred on the x axis, so the tool stays 0.400..0.428 m from the shoulder (theta2 about
#: 81..89 deg with elbow up, far from the stretched arm and from theta2's 150 deg limit;
#: theta1 -61..-19 deg, inside +-105 deg)
ADEPT_START_XY = (0.40, -0.1525)


def repeat_path(path: TaskPath, cycles: int) -> TaskPath:
    """``path`` driven ``cycles`` times in a row: its waypoints after the first appended
    again (a repetition starts where the last one ended, without the first waypoint's
    dwell). Only a closed path repeats: it must end where it starts (pose and yaw)."""
    if not is_integer_in(cycles, 1, MAX_CYCLES):
        raise WaypointError(f"cycles = {cycles!r}: must be an integer in [1, {MAX_CYCLES}]")
    if cycles == 1:
        return path
    first, last = path.waypoints[0], path.waypoints[-1]
    if not (np.allclose(first.p, last.p, rtol=0, atol=1e-9) and abs(first.yaw - last.yaw) <= 1e-9):
        raise WaypointError(f"task path '{path.name}': cycles = {cycles} needs a closed path (the last waypoint "
                            f"{tuple(round(float(v), 6) for v in last.p)} must be the first "
                            f"{tuple(round(float(v), 6) for v in first.p)}, with the same yaw)")
    return TaskPath(path.waypoints + path.waypoints[1:] * (cycles - 1), name=path.name)


def adept_cycle_path(distance_m: float = ADEPT_DISTANCE_M, height_m: float = ADEPT_HEIGHT_M,
                     start_xy=ADEPT_START_XY, z_low: float | None = None, direction_rad: float = math.pi / 2,
                     yaw_rad: float = 0.0, rotation_rad: float = 0.0, dwell_s: float = 0.0,
                     kinematics: ScaraKinematics | None = None) -> TaskPath:
    """The standard SCARA cycle of datasheets ("Adept cycle"): from A up ``height_m``, across
    ``distance_m`` along ``direction_rad`` (in the x-y plane; default +y), down ``height_m``
    to B, and back the same way: 7 waypoints, 6 straight moves, stops at the corners.

    ``z_low`` (default: the middle of the quill's stroke minus height/2, so the cycle has
    equal headroom above and below) is the height of A and B; the tool keeps ``yaw_rad``
    at A and turns by ``rotation_rad`` on the way to B (0: no rotation, as in the
    datasheets' plain cycle). ``dwell_s`` holds at B and at the end.
    """
    for label, v in (("distance_m", distance_m), ("height_m", height_m)):
        if not (math.isfinite(v) and v > 0):
            raise WaypointError(f"adept cycle: {label} = {v!r}: must be finite and > 0")
    kin = kinematics or _default_kinematics()
    if z_low is None:
        lo, hi = kin.z_range
        z_low = lo + 0.5 * (hi - lo - height_m)
    x0, y0 = (float(v) for v in start_xy)
    ex, ey = math.cos(direction_rad), math.sin(direction_rad)
    a = (x0, y0)
    b = (x0 + distance_m * ex, y0 + distance_m * ey)
    z_hi = z_low + height_m
    yaw_b = yaw_rad + rotation_rad
    pts = [(a, z_low, yaw_rad, 0.0), (a, z_hi, yaw_rad, 0.0), (b, z_hi, yaw_b, 0.0), (b, z_low, yaw_b, dwell_s),
           (b, z_hi, yaw_b, 0.0), (a, z_hi, yaw_rad, 0.0), (a, z_low, yaw_rad, dwell_s)]
    return TaskPath(tuple(TaskWaypoint(xy[0], xy[1], z, yaw, "linear", d) for xy, z, yaw, d in pts),
                    name="adept cycle")


def plan_adept_cycle(payload_kg: float = 2.0, margin: float = DEFAULT_MARGIN, **kwargs) -> TaskTrajectory:
    """Plan :func:`adept_cycle_path` (its keyword arguments pass through) at ``payload_kg``
    (default 2 kg, the payload datasheets quote the cycle at) and ``margin``; the other
    keywords go to :func:`plan`."""
    path_keys = {"distance_m", "height_m", "start_xy", "z_low", "direction_rad", "yaw_rad", "rotation_rad",
                 "dwell_s"}
    path_kwargs = {k: kwargs.pop(k) for k in list(kwargs) if k in path_keys}
    return plan(adept_cycle_path(**path_kwargs), payload_kg=payload_kg, margin=margin, **kwargs)


__all__ = [
    "BranchError", "JointMove", "JointPath", "LimitCheck", "PlanReport", "PlanningError", "TaskPath",
    "TaskSpaceError", "TaskTrajectory", "TaskWaypoint", "WaypointError", "WaypointFileError", "WorkspaceError",
    "adept_cycle_path", "joint_path", "load_waypoints", "plan", "plan_adept_cycle", "toppra_plant",
    "verify_limits",
]
