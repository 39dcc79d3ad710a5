"""The figures users read (issue #25): log |e| error plots with a second-half panel, the
controllers compared as dots on a log axis with the legend outside the data, the Monte Carlo
figure, and the cycle figure with its phases. Each test builds a figure from made-up data
whose answer is known and reads the figure back: its axes, its lines and its labels."""

from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from scara_drake.sim.simulate import SimulationResult  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def made_up_result(n=4000, dt=1e-3, offsets=(0.5, -0.8, 0.07, 0.7), floor=1e-6):
    """Errors e_k(t) = offset_k exp(-t / 0.1 s) + floor (1 + 0.5 sin 37 t): a transient of
    0.07-0.8 and a steady state of 0.5-1.5 floor, never zero."""
    t = np.arange(n) * dt
    x_ref = np.zeros((n, 8))
    x = np.zeros((n, 8))
    steady = floor * (1.0 + 0.5 * np.sin(37.0 * t))
    for k, offset in enumerate(offsets):
        x[:, 2 * k] = offset * np.exp(-t / 0.1) + np.sign(offset) * steady
    return SimulationResult(t=t, x=x, x_hat=x, x_ref=x_ref, u=np.zeros((n, 4)), V=np.zeros(n),
                            config={"controller": "hinf", "reference": "setpoint3"})


def test_error_plots_are_log_magnitudes_with_a_second_half_panel():
    from scara_drake.sim.plots import error_figure

    r = made_up_result()
    fig = error_figure(r, "made up")
    axes = np.array(fig.axes).reshape(4, 2)
    half = len(r.t) // 2
    for k in range(4):
        whole, late = axes[k]
        e = np.abs(r.x[:, 2 * k] - r.x_ref[:, 2 * k])
        assert whole.get_yscale() == "log" and late.get_yscale() == "log"
        # the whole run shows the transient and the 1e-6 steady state on one axis
        lo, hi = whole.get_ylim()
        assert hi >= e.max() and lo <= e[half:].min()
        np.testing.assert_allclose(whole.lines[0].get_ydata(), e)
        # the second half has its own decades: the steady state fills the panel
        assert late.get_xlim() == pytest.approx((r.t[half], r.t[-1]))
        lo, hi = late.get_ylim()
        assert lo <= e[half:].min() and e[half:].max() <= hi <= 1e-5  # the whole run's top is 0.07-0.8
        np.testing.assert_allclose(late.lines[0].get_ydata(), e[half:])
        (rmse,) = [line for line in late.lines if str(line.get_label()).startswith("RMSE")]
        assert rmse.get_ydata()[0] == pytest.approx(np.sqrt(np.mean(e[half:] ** 2)), rel=1e-12)


def test_error_plot_of_a_long_run_keeps_the_peaks():
    """Decimated for the screen (at most MAX_LINE_POINTS a line), the largest error stays."""
    from scara_drake.sim.plots import MAX_LINE_POINTS, error_figure

    r = made_up_result(n=60_000)
    r.x[45_123, 0] = 3e-4  # one spike in the steady state
    fig = error_figure(r, "long")
    whole, late = np.array(fig.axes).reshape(4, 2)[0]
    for ax in (whole, late):
        t, e = ax.lines[0].get_xdata(), ax.lines[0].get_ydata()
        assert len(e) <= MAX_LINE_POINTS
        assert np.nanmax(e[t > 1.0]) == pytest.approx(3e-4)  # after the transient
        assert ax.get_ylim()[1] >= 3e-4


def test_an_error_that_is_zero_throughout_says_so():
    from scara_drake.sim.plots import error_figure

    r = made_up_result()
    r.x[:] = 0.0
    fig = error_figure(r, "zero")
    assert all(ax.get_yscale() == "log" for ax in fig.axes)
    assert all(any(t.get_text() == "zero throughout" for t in ax.texts) for ax in fig.axes)


def comparison_results(plan, values):
    return [{"spec": {"controller": v, "reference": test, "m2_change": 0.0},
             "metrics": {"rmse_second_half": {"x1": values[v][i], "x3": values[v][i] / 2, "x5": 0.0, "x7": 0.0}}}
            for v in plan.variants for i, test in enumerate(plan.tests)]


def test_comparison_chart_draws_dots_on_a_log_axis_with_the_legend_outside():
    from matplotlib.patches import Rectangle

    from scara_drake.sim.plots import controller_title
    from scara_drake.studies.reproduce import comparison_figure, make_plan

    plan = make_plan(variants=["hinf", "pd", "lqr"])
    values = {"hinf": np.geomspace(1e-6, 5e-6, 8), "pd": np.geomspace(1e-2, 1e-1, 8), "lqr": np.full(8, 3e-2)}
    values["lqr"][4] = np.nan  # a run that diverged
    fig = comparison_figure(comparison_results(plan, values), plan)
    (ax,) = fig.axes
    assert ax.get_yscale() == "log"
    assert not ax.containers and not [p for p in ax.patches if isinstance(p, Rectangle)]  # no bars
    for variant in plan.variants:
        (line,) = [line for line in ax.lines if line.get_label() == controller_title(variant)]
        assert line.get_linestyle() == "None" and line.get_marker() not in (None, "None", "")
        finite = np.isfinite(values[variant])
        np.testing.assert_allclose(line.get_ydata(), values[variant][finite])
        # within its test's slot, beside the other controllers
        np.testing.assert_allclose(np.round(line.get_xdata()), np.arange(8)[finite])
    xs = [line.get_xdata()[0] for line in ax.lines if line.get_label() in map(controller_title, plan.variants)]
    assert len(set(np.round(xs, 9))) == 3
    (cross,) = [line for line in ax.lines if "not finite" in str(line.get_label())]
    assert round(cross.get_xdata()[0]) == 4 and cross.get_ydata()[0] == ax.get_ylim()[1]
    # no dot on the frame, and the legend is outside the axes
    lo, hi = np.log10(ax.get_ylim())
    for line in ax.lines[:3]:
        y = np.log10(line.get_ydata())
        assert (y > lo + 0.05).all() and (y < hi - 0.05).all()
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    (legend,) = fig.legends
    assert not legend.get_window_extent(renderer).overlaps(ax.get_window_extent(renderer))


def montecarlo_summary():
    from scara_drake.studies.montecarlo import draw_robot, summarize

    results = []
    for i in range(12):
        draw = draw_robot(0, i)
        payload = draw.pop("payload")
        worst = 1e-6 * 10 ** (4 * draw["m2"] - 1.6) if i != 7 else np.nan  # grows with m2; run 7 diverged
        results.append({"spec": {"seed": i, "scale": draw, "payload_kg": payload},
                        "metrics": {"rmse_second_half": {"x1": worst, "x3": 0.0, "x5": 0.0, "x7": 0.0},
                                    "finite": i != 7, "counters": {}}})
    return summarize(results, bound=1e-4)


def test_montecarlo_figure_plots_the_worst_rmse_against_each_perturbation():
    from scara_drake.studies.montecarlo import FIGURE_PANELS, montecarlo_figure

    summary = montecarlo_summary()
    fig = montecarlo_figure(summary)
    rows = summary["all"]
    assert len(fig.axes) == len(FIGURE_PANELS) == 9
    for ax, (key, words) in zip(fig.axes, FIGURE_PANELS):
        assert words in ax.get_xlabel() and ax.get_yscale() == "log"
        (bound,) = [line for line in ax.lines if str(line.get_label()).startswith("bound")]
        assert set(bound.get_ydata()) == {1e-4}
        within = next(line for line in ax.lines if line.get_label() == "within the bound")
        beyond = next(line for line in ax.lines if line.get_label() == "beyond it")
        drawn = sorted(zip(np.r_[within.get_xdata(), beyond.get_xdata()], np.r_[within.get_ydata(),
                                                                                  beyond.get_ydata()]))
        expected = sorted((r["robot"][key], r["worst_position_rmse"]) for r in rows if r["finite"])
        np.testing.assert_allclose(drawn, expected)
        assert (within.get_ydata() <= 1e-4).all() and (beyond.get_ydata() > 1e-4).all()
        (cross,) = [line for line in ax.lines if line.get_label() == "not finite"]
        assert cross.get_xdata()[0] == rows[7]["robot"][key] and cross.get_ydata()[0] == ax.get_ylim()[1]
    assert "payload [kg]" in fig.axes[-1].get_xlabel()


def waypoint(x, y, z, dwell=0.0):
    from scara_drake.planning.task_space import TaskWaypoint

    return TaskWaypoint(x, y, z, dwell_s=dwell)


def made_up_trajectory(waypoints, segments):
    return SimpleNamespace(task=SimpleNamespace(waypoints=tuple(waypoints)), segments=tuple(segments),
                           duration=segments[-1][1])


def test_cycle_phases_of_the_standard_cycle():
    from scara_drake.sim.closed_loop import plan_task
    from scara_drake.sim.scenario import packaged_scenarios
    from scara_drake.studies.cycle import cycle_phases

    scenario = packaged_scenarios()["cycle"]  # 50 ms dwells at B and back at A
    phases = cycle_phases(plan_task(scenario.reference, scenario))
    assert [p["name"] for p in phases] == ["pick", "lift", "move", "lower", "place", "lift", "move", "lower", "pick"]
    assert phases[0]["t0"] == phases[0]["t1"] == 0.0  # no dwell at the start: an instant
    assert phases[4]["t1"] - phases[4]["t0"] == pytest.approx(scenario.reference.dwell_s)
    assert all(a["t1"] == pytest.approx(b["t0"]) for a, b in zip(phases, phases[1:]))


def test_cycle_phases_of_other_paths():
    from scara_drake.studies.cycle import cycle_phases

    # in the plane: no pick or place
    flat = made_up_trajectory([waypoint(0.4, 0.0, 0.1), waypoint(0.4, 0.2, 0.1), waypoint(0.3, 0.2, 0.1)],
                              [(0.0, 0.5, 0, 1), (0.5, 1.0, 1, 2)])
    assert [p["name"] for p in cycle_phases(flat)] == ["move", "move"]
    # a dwell in the air is a dwell; down to a point and up again is a pick, the next a place
    path = [waypoint(0.4, 0.0, 0.15), waypoint(0.4, 0.0, 0.10), waypoint(0.4, 0.0, 0.15, dwell=0.2),
            waypoint(0.4, 0.2, 0.15), waypoint(0.4, 0.2, 0.10, dwell=0.1)]
    segments = [(0.0, 0.1, 0, 1), (0.1, 0.2, 1, 2), (0.2, 0.4, 2, 2), (0.4, 0.8, 2, 3), (0.8, 0.9, 3, 4),
                (0.9, 1.0, 4, 4)]
    phases = cycle_phases(made_up_trajectory(path, segments))
    assert [(p["name"], p["t0"], p["t1"]) for p in phases] == [
        ("lower", 0.0, 0.1), ("pick", 0.1, 0.1), ("lift", 0.1, 0.2), ("dwell", 0.2, 0.4), ("move", 0.4, 0.8),
        ("lower", 0.8, 0.9), ("place", 0.9, 1.0)]


def test_cycle_figure_marks_the_phases_along_the_path():
    """On the along-path axis, the place is a line at the distance the reference travels to
    B (25 mm up, 305 mm across, 25 mm down), the picks at 0 and at the end; on the time axis
    every phase with a duration is a shaded span."""
    from scara_drake.base.state import join
    from scara_drake.robot.kinematics import ScaraKinematics
    from scara_drake.sim.closed_loop import plan_task
    from scara_drake.sim.scenario import packaged_scenarios
    from scara_drake.studies.cycle import cycle_figure, cycle_phases

    scenario = packaged_scenarios()["cycle"]
    trajectory = plan_task(scenario.reference, scenario)
    t = np.arange(0.0, trajectory.duration, 1e-3)
    q, qd, _ = trajectory.evaluate(t)
    x_ref = join(q, qd)
    x = x_ref.copy()
    x[:, 4] += 2e-5  # the quill 20 um high: a tool error of 0.02 mm
    result = SimulationResult(t=t, x=x, x_hat=x, x_ref=x_ref, u=np.zeros((len(t), 4)), V=np.zeros(len(t)))
    fig = cycle_figure(result, ScaraKinematics.from_urdf(), trajectory, "made up")
    ax_path, ax_z, ax_t = fig.axes[:3]
    assert "along the path" in ax_path.get_title() and "over the cycle" in ax_t.get_title()
    assert ax_path.get_yscale() == "log" and ax_t.get_yscale() == "log"
    np.testing.assert_allclose(ax_path.lines[0].get_ydata(), 0.02, rtol=1e-6)
    labels = [(text.get_text().strip(), float(text.get_position()[0])) for text in ax_path.texts]
    stroke = 1e3 * (2 * scenario.reference.height_m + scenario.reference.distance_m)  # 355 mm

    def at(name, distance):
        return any(n == name and abs(x - distance) < 0.5 for n, x in labels)

    assert at("pick", 0.0) and at("place", stroke) and at("pick", 2 * stroke), labels
    assert [n for n, _ in labels].count("move") == 2
    spans = [p for p in cycle_phases(trajectory) if p["t1"] > p["t0"]]
    assert len(ax_t.patches) == len(spans)
    # every phase is named in the figure's legend
    (legend,) = fig.legends
    assert [text.get_text() for text in legend.get_texts()] == ["pick", "lift", "move", "lower", "place"]


def test_a_results_metrics_are_computed_once(monkeypatch):
    """SimulationResult.metrics() computes on its first call and copies after (the CLI wrote
    and then printed them: a 120 s simulate peaked 21 MiB higher, 266 against 245 MiB);
    each caller gets its own dict to change."""
    from scara_drake.sim import simulate as simulate_module

    calls = []
    real = simulate_module.compute_metrics
    monkeypatch.setattr(simulate_module, "compute_metrics", lambda *a: calls.append(1) or real(*a))
    r = made_up_result()
    first = r.metrics()
    first["rmse"]["x1"] = -1.0
    second = r.metrics()
    assert len(calls) == 1 and second["rmse"]["x1"] == real(r.t, r.x, r.x_hat, r.x_ref, r.u)["rmse"]["x1"] > 0
