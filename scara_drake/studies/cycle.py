"""A task-space cycle as users judge it: cycle time, tool-point error, torque headroom.

``scara-drake cycle`` (and :func:`run_cycle`) simulates a scenario whose reference is a
:class:`~scara_drake.sim.scenario.TaskReference` (the standard SCARA cycle, or the user's tool
waypoints), then writes beside the usual results ``cycle.json`` (:func:`cycle_metrics`) and
``cycle.png`` (:func:`plot_cycle`): the tool path in the x-y plane, reference and actual with
the error coloured, and the error over time in mm. With Meshcat, the planned tool path is a
line in the scene (and so in ``replay.html``).
"""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from pydrake.geometry import Rgba  # noqa: E402

from scara_drake.base.errors import ScenarioError  # noqa: E402
from scara_drake.base.io import atomic_write_bytes, atomic_write_json, check_output_dir, results_folder  # noqa: E402
from scara_drake.base.state import POSITION_INDICES  # noqa: E402
from scara_drake.robot.kinematics import ScaraKinematics  # noqa: E402
from scara_drake.sim.closed_loop import plan_task  # noqa: E402
from scara_drake.sim.plots import log_limits  # noqa: E402
from scara_drake.sim.scenario import TaskReference  # noqa: E402
from scara_drake.sim.simulate import SIMULATE_OUTPUTS, SimulationResult, simulate  # noqa: E402

PATH_LINE = "/cycle/path"
#: what run_cycle writes beside a simulation's outputs
CYCLE_OUTPUTS = ("cycle.json", "cycle.png")


def tool_errors_mm(result: SimulationResult, kinematics: ScaraKinematics) -> np.ndarray:
    """|p(x) - p(x_ref)| of the tool point at every sample [mm] (forward kinematics)."""
    p, _ = kinematics.forward(result.x[:, POSITION_INDICES])
    p_ref, _ = kinematics.forward(result.x_ref[:, POSITION_INDICES])
    return 1e3 * np.linalg.norm(p - p_ref, axis=1)


def cycle_bounds(trajectory, cycles: int) -> list:
    """[(start, end)] of each of ``cycles`` repetitions of the path [s]: a repetition starts
    with its first move (the first at 0, with the first waypoint's dwell)."""
    if cycles == 1:
        return [(0.0, float(trajectory.duration))]
    moves = trajectory.move_intervals
    per = len(moves) // cycles
    starts = [0.0] + [moves[c * per][0] for c in range(1, cycles)]
    return list(zip(starts, starts[1:] + [float(trajectory.duration)]))


def _errors(err, t, inside, dwell_ends) -> dict:
    """The error figures of the samples ``inside`` and at the ends of ``dwell_ends`` (times on
    the run's clock, the sample at or nearest each)."""
    dt = t[1] - t[0]
    k = [min(int(round(te / dt)), len(t) - 1) for te in dwell_ends]
    e = err[inside]
    return {"max_tool_error_mm": float(e.max()), "rms_tool_error_mm": float(np.sqrt(np.mean(e**2))),
            "place_times_s": [float(te) for te in dwell_ends], "place_errors_mm": [float(err[i]) for i in k],
            "max_place_error_mm": float(max((err[i] for i in k), default=0.0))}


def cycle_metrics(result: SimulationResult, trajectory, kinematics: ScaraKinematics, effort_limit,
                  cycles: int = 1) -> dict:
    """The numbers ``cycle.json`` holds (times in s, errors in mm, torques as fractions of the
    URDF effort limits). ``place_errors_mm``: the tool error at the end of every dwell (the
    place and pick points, after the dwell the scenario asks for). The errors are over the
    whole run (every cycle: the worst is the headline); with ``cycles`` > 1, ``per_cycle``
    has each repetition's, and ``cycle_time_s`` and ``time_optimal_bound_s`` are per cycle
    (the first's duration; the whole path's bound / cycles)."""
    err = tool_errors_mm(result, kinematics)
    report = trajectory.report
    fraction = np.abs(result.u).max(axis=0) / np.asarray(effort_limit, dtype=float)
    dwell_ends = [t1 for t0, t1 in trajectory.dwell_intervals]
    saturated = bool(result.counters.get("controller_saturated_updates", 0) > 0 or np.any(fraction >= 1.0 - 1e-9))
    bounds = cycle_bounds(trajectory, cycles)
    cycle_time = bounds[0][1] - bounds[0][0]
    bound = None if report.time_optimal_bound_s is None else report.time_optimal_bound_s / cycles
    per_cycle = []
    for c, (t0, t1) in enumerate(bounds):
        inside = (result.t >= t0 - 1e-9) & (result.t < t1 - 1e-9) if c < cycles - 1 else result.t >= t0 - 1e-9
        ends = [te for te in dwell_ends if t0 < te <= t1 + 1e-9]
        per_cycle.append({"cycle": c + 1, "start_s": float(t0), "end_s": float(t1),
                          **_errors(err, result.t, inside, ends)})
    return {
        "cycle_time_s": float(cycle_time),
        "cycles": int(cycles),
        "total_time_s": float(trajectory.duration),
        "time_optimal_bound_s": None if bound is None else float(bound),
        "cycle_over_bound": None if not bound else float(cycle_time / bound),
        "planning_time_s": float(report.planning_time_s),
        "margin": float(report.margin),
        "planned_payload_kg": float(report.payload_kg),
        "plan_worst_velocity_ratio": float(report.worst_velocity_ratio),
        "plan_worst_torque_ratio": float(report.worst_torque_ratio),
        **_errors(err, result.t, np.ones(len(err), bool), dwell_ends),
        "per_cycle": per_cycle,
        "peak_torque_fraction": {f"u{j + 1}": float(v) for j, v in enumerate(fraction)},
        "saturated": saturated,
        "controller": result.config.get("controller"),
        "true_payload_kg": float(result.config.get("robot", {}).get("payload_kg", 0.0)),
        "finite": bool(np.all(np.isfinite(err))),
    }


#: the phases of a cycle (:func:`cycle_phases`) and their colours in cycle.png
PHASE_COLORS = {"pick": "tab:red", "lift": "tab:green", "move": "tab:blue", "lower": "tab:purple",
                "place": "tab:orange", "dwell": "0.5"}


def cycle_phases(trajectory) -> list[dict]:
    """The phases of a planned task path, in time order: ``{"name", "t0", "t1"}`` [s].

    A move is a *lift* or a *lower* when it is mostly vertical (|dz| larger than its
    horizontal distance), otherwise a *move*. A stop the tool comes down to (or starts at)
    and leaves upwards (or ends at) is where it picks or places, alternately: the first such
    stop is a *pick* (the standard cycle: pick at A, place at B, back to A). A pick or place
    lasts its waypoint's dwell (t0 == t1 without one); a dwell elsewhere is a *dwell*."""
    waypoints = trajectory.task.waypoints
    segments = trajectory.segments
    moves = [seg for seg in segments if seg[2] != seg[3]]

    def kind(a, b):
        d = waypoints[b].p - waypoints[a].p
        horizontal = float(np.hypot(d[0], d[1]))
        return "lift" if d[2] > horizontal else "lower" if -d[2] > horizontal else "move"

    kinds = [kind(a, b) for _, _, a, b in moves]
    # the stops in the order visited: (arrival time, arriving kind, leaving kind)
    visits = [(0.0, None, kinds[0] if kinds else None)]
    visits += [(moves[i][1], kinds[i], kinds[i + 1] if i + 1 < len(kinds) else None) for i in range(len(moves))]
    contacts, count = {}, 0
    for t, arriving, leaving in visits:
        if arriving in (None, "lower") and leaving in (None, "lift") and not (arriving is None and leaving is None):
            contacts[round(t, 9)] = "pick" if count % 2 == 0 else "place"
            count += 1
    dwell_at = {round(t0, 9) for t0, _, a, b in segments if a == b}
    phases, i = [], 0
    for t0, t1, a, b in segments:
        if a != b:
            if round(t0, 9) in contacts and round(t0, 9) not in dwell_at:
                phases.append({"name": contacts[round(t0, 9)], "t0": t0, "t1": t0})
            phases.append({"name": kinds[i], "t0": t0, "t1": t1})
            i += 1
        else:
            phases.append({"name": contacts.get(round(t0, 9), "dwell"), "t0": t0, "t1": t1})
    end = float(trajectory.duration)
    if round(end, 9) in contacts and round(end, 9) not in dwell_at:
        phases.append({"name": contacts[round(end, 9)], "t0": end, "t1": end})
    return phases


def _mark_phases(ax, phases, to_x, label: bool = True) -> None:
    """Shade each phase of ``phases`` on ``ax`` (x = ``to_x(t)``), a line for an instant, and
    name it at the top of the axes."""
    import matplotlib.transforms as mtransforms

    top = mtransforms.blended_transform_factory(ax.transData, ax.transAxes)
    span = ax.get_xlim()[1] - ax.get_xlim()[0] if ax.get_xlim()[1] > ax.get_xlim()[0] else 1.0
    for phase in phases:
        x0, x1 = float(to_x(phase["t0"])), float(to_x(phase["t1"]))
        color = PHASE_COLORS.get(phase["name"], "0.5")
        if x1 - x0 > 2e-3 * span:  # wider than a pixel or so
            ax.axvspan(x0, x1, color=color, alpha=0.12, lw=0)
            if label and (x1 - x0) >= 0.06 * span:  # the narrow ones are told by their colour (the legend)
                ax.text(0.5 * (x0 + x1), 0.98, phase["name"], transform=top, ha="center", va="top", fontsize=8,
                        color=color, clip_on=True)
        else:  # an instant (a pick or place without dwell; any of them along the path)
            ax.axvline(x0, color=color, lw=2.0, alpha=0.8)
            if label:
                ax.text(x0, 0.98, f" {phase['name']}", transform=top, ha="left", va="top", fontsize=8,
                        color=color, rotation=90, clip_on=True)


def cycle_figure(result: SimulationResult, kinematics: ScaraKinematics, trajectory=None, title: str = ""):
    """The figure of cycle.png (:func:`plot_cycle`): the tool-point error along the path (the
    distance the reference tool point travels, so a move's error sits over its stretch of
    path) and over time, both on log axes with the phases of :func:`cycle_phases` marked, and
    the tool height along the path, the actual coloured by its error."""
    err = tool_errors_mm(result, kinematics)
    p, _ = kinematics.forward(result.x[:, POSITION_INDICES])
    p_ref, _ = kinematics.forward(result.x_ref[:, POSITION_INDICES])
    t = np.asarray(result.t)
    along = 1e3 * np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p_ref, axis=0), axis=1))])
    phases = cycle_phases(trajectory) if trajectory is not None else []
    step = max(1, len(t) // 4000)  # enough points for a screen
    shown = np.where(err > 0, err, np.nan)
    fig = plt.figure(figsize=(15, 7.5), layout="constrained")
    grid = fig.add_gridspec(2, 2, width_ratios=[1.25, 1])
    ax_path = fig.add_subplot(grid[0, 0])
    ax_z = fig.add_subplot(grid[1, 0], sharex=ax_path)
    ax_t = fig.add_subplot(grid[:, 1])
    limits = log_limits(err) or (1e-6, 1.0)
    ax_path.plot(along[::step], shown[::step], "b", lw=1)
    ax_path.set_yscale("log")
    ax_path.set_ylim(*limits)
    ax_path.set_xlim(along[0], along[-1] if along[-1] > along[0] else along[0] + 1.0)
    ax_path.set_ylabel("tool-point error [mm]")
    ax_path.set_title("Tool-point error along the path")
    ax_path.grid(alpha=0.3)
    ax_z.plot(along[::step], 1e3 * p_ref[::step, 2], color="0.6", lw=3, label="reference", zorder=1)
    points = ax_z.scatter(along[::step], 1e3 * p[::step, 2], c=err[::step], s=4, cmap="viridis", zorder=2,
                          label="actual")
    fig.colorbar(points, ax=ax_z, label="tool-point error [mm]")
    ax_z.set_xlabel("distance travelled by the reference tool point [mm]")
    ax_z.set_ylabel("tool z [mm]")
    ax_z.set_title("Tool height along the path")
    ax_z.legend(loc="lower right", fontsize=8)
    ax_z.grid(alpha=0.3)
    ax_t.plot(t[::step], shown[::step], "b", lw=1)
    ax_t.set_yscale("log")
    ax_t.set_ylim(*limits)
    ax_t.set_xlim(t[0], t[-1] if len(t) > 1 else t[0] + 1.0)
    ax_t.set_xlabel("time [s]")
    ax_t.set_ylabel("tool-point error [mm]")
    ax_t.set_title("Tool-point error over the cycle")
    ax_t.grid(alpha=0.3)
    if phases:
        def distance_at(time):
            return np.interp(time, t, along)

        _mark_phases(ax_path, phases, distance_at)
        _mark_phases(ax_z, phases, distance_at, label=False)
        _mark_phases(ax_t, phases, lambda time: time)
        places = [ph for ph in phases if ph["name"] in ("pick", "place")]
        if places:
            k = [min(int(np.searchsorted(t, ph["t1"] - 1e-9)), len(t) - 1) for ph in places]
            ax_t.plot(t[k], err[k], "o", mfc="none", mec="k", ms=7, label="at the end of a pick or place")
            ax_t.legend(loc="lower right", fontsize=8)
        from matplotlib.patches import Patch

        names = list(dict.fromkeys(ph["name"] for ph in phases))
        fig.legend([Patch(color=PHASE_COLORS.get(n, "0.5"), alpha=0.35) for n in names], names, ncol=len(names),
                   loc="outside lower center", fontsize=9, frameon=False, title_fontsize=8,
                   title="phases (a line where the tool does not travel: a pick or place)")
    if title:
        fig.suptitle(title)
    return fig


def plot_cycle(result: SimulationResult, kinematics: ScaraKinematics, path, title: str = "",
               trajectory=None) -> Path:
    """Write :func:`cycle_figure` to ``path`` (atomically; the format from its suffix)."""
    fig = cycle_figure(result, kinematics, trajectory, title)
    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, dpi=100, format=Path(path).suffix.lstrip(".") or "png")
    finally:
        plt.close(fig)
    return atomic_write_bytes(path, buffer.getvalue())


def draw_path(meshcat, trajectory, samples: int = 400) -> None:
    """The planned tool path as a line in the Meshcat scene (kept in replay.html)."""
    t = np.linspace(0.0, trajectory.duration, samples)
    p, _ = trajectory.tool_pose(t)
    meshcat.SetLine(PATH_LINE, np.asarray(p).T, 2.0, Rgba(0.95, 0.55, 0.1, 1.0))


def run_cycle(scenario, out, meshcat=None, figures: bool = True) -> dict:
    """Simulate a task-space scenario, write the usual results plus cycle.json and cycle.png
    into ``out``; returns the cycle metrics."""
    if not isinstance(scenario.reference, TaskReference):
        raise ScenarioError(f"scenario field reference = {scenario.reference!r}: a cycle needs a task-space "
                            "reference (reference: {waypoints_file: FILE.csv}, or {} for the standard cycle)")
    out = check_output_dir(out)
    trajectory = plan_task(scenario.reference, scenario)  # once: for the run, the line and the metrics
    if meshcat is not None:
        draw_path(meshcat, trajectory)
    with results_folder(out, SIMULATE_OUTPUTS + CYCLE_OUTPUTS):  # replaced whole (io.py)
        result = simulate(scenario, reference=trajectory, meshcat=meshcat, out=out, figures=figures)
        kinematics = ScaraKinematics.from_urdf(scenario.robot.urdf)
        metrics = cycle_metrics(result, trajectory, kinematics, scenario.true_params().effort_limit,
                                cycles=scenario.reference.cycles)
        atomic_write_json(out / "cycle.json", metrics)
        if figures:
            plot_cycle(result, kinematics, out / "cycle.png", trajectory=trajectory,
                       title=f"{metrics['controller']}: {trajectory.name}, payload {metrics['true_payload_kg']:g} kg")
    return metrics
