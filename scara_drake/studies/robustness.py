"""``scara-drake robustness``: the controllers against what their models do not contain (issue #22).

The in-class Monte Carlo (:mod:`scara_drake.studies.montecarlo`: masses, payload and friction, the
span of the filter's regressor) says how well a controller identifies; these cases say how it
copes with the rest: external torques, Coulomb friction, a payload picked up mid-run, an
actuation delay, a misstated noise level, a sensor bias. Each case runs on setpoint3 and
setpoint5 (5 s, noise 1e-5 unless the case says otherwise) for every controller, and once
more without sensor noise for the torque noise the noise causes. Drake's own
``InverseDynamicsController`` on the true state (``drake-idc``, kp 100, kd 20, ki 0 and 100,
sampled at Ts) is the anchor.

Per case and controller (the worst over the tests):

* ``worst_rmse``: the worst position RMSE (rad or m) over the case's window (the second half,
  or the last second of the pick-up run);
* ``max_error``: the largest position error over the same window;
* ``rejected_share``: the share of samples with a measurement the filter rejected or gated;
* ``torque_noise_rms``: RMS over the window of u minus the noise-free run's u (N m or N), the
  largest joint;
* for the pick-up: ``peak_quill_error_m`` (after the pick) and ``time_on_a_stop_s``.

Every case is also a packaged scenario (``scara-drake scenarios`` lists them as
``robust_*``). Runs are cached and resumed like montecarlo's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scara_drake.base.errors import ConfigError
from scara_drake.base.io import atomic_write_json, atomic_write_text, ensure_writable_dir
from scara_drake.control import registry
from scara_drake.sim.scenario import Scenario
from scara_drake.studies.cache import ResultCache
from scara_drake.studies.executor import run_all
from scara_drake.studies.experiments import Run

POSITIONS = (0, 2, 4, 6)
TESTS = ("setpoint3", "setpoint5")
#: the decimation of the stored series (every 5th sample of 1 ms: enough for RMS figures)
DECIMATE = 5


@dataclass(frozen=True)
class Case:
    """One perturbation: a packaged scenario (``scenario``, whose perturbation fields are the
    case), the window its error is measured over (None: the second half), the issue's target
    for the default controller."""

    name: str
    scenario: str
    window: tuple | None = None
    target: float | None = None
    note: str = ""

    def changes(self) -> dict:
        """The packaged scenario's fields that make the case (not its reference or controller)."""
        from scara_drake.sim.scenario import packaged_scenarios

        sc = packaged_scenarios()[self.scenario]
        return {"duration_s": sc.duration_s, "noise_std": sc.noise_std, "robot": sc.robot,
                "disturbance": sc.disturbance, "sensor": sc.sensor, "estimator": sc.estimator}


CASES = (
    Case("nominal", "robust_nominal", target=2e-6),
    Case("m2 +5 %", "robust_m2_plus5", target=5e-5),
    Case("m2 +10 %", "robust_m2_plus10", target=5e-5),
    Case("2 N m sine at 3 Hz on joint 1", "robust_sine_joint1", target=5e-4),
    Case("5 N sine at 3 Hz on the quill", "robust_sine_quill", target=2e-4),
    Case("Coulomb 2, 1, 5, 0.05", "robust_coulomb", target=1e-3),
    Case("2 kg picked up at 2.5 s", "robust_pickup", window=(7.0, 8.0), target=5e-5,
         note="RMSE over 7-8 s of an 8 s run"),
    Case("1 ms actuation delay", "robust_delay", target=1e-4),
    Case("noise 1e-4, the filter told 1e-5", "robust_noise_underestimated", target=3e-5),
    Case("noise 1e-6, the filter told 1e-5", "robust_noise_overestimated"),
    Case("R told 100x too large", "robust_r_too_large"),
    Case("R told 100x too small", "robust_r_too_small"),
    Case("sensor bias 1e-4 m on the quill", "robust_bias",
         note="not observable from positions: the error equals the bias; no target"),
)
#: the controllers of the table: label -> (registry name, options, scenario fields); the
#: anchors are Drake's; "computed-torque 30 rad/s" has the default's bandwidth, estimator and
#: shaped start (the comparison at equal bandwidth)
CONTROLLERS = {
    "hinf": ("hinf", {}, {}),
    "hinf-parameters": ("hinf-parameters", {}, {}),
    "hinf-nominal": ("hinf-nominal", {}, {}),
    "computed-torque": ("computed-torque", {}, {}),
    "computed-torque 30 rad/s": ("computed-torque", {"omega": 30.0}, {"start_wn": 8.0, "estimator": {
        "disturbance": "forces", "force_model": "adaptive", "noise": "estimated", "gate_mode": "adaptive"}}),
    "drake-idc ki 0": ("drake-idc", {"ki": 0.0}, {}),
    "drake-idc ki 100": ("drake-idc", {"ki": 100.0}, {}),
}


#: what each part of the default buys: the default with one part removed (not in the default
#: table; ``--controllers`` takes these labels too, e.g. ``--controllers hinf,hinf-no-forces``)
ABLATIONS = {
    "hinf-random-walk-forces": ("hinf", {}, {"estimator": {"force_model": "random-walk"}}),
    "hinf-noise-stated": ("hinf", {}, {"estimator": {"noise": "stated"}}),
    "hinf-fixed-gate": ("hinf", {}, {"estimator": {"gate_mode": "fixed"}}),
    "hinf-no-forces": ("hinf", {}, {"estimator": {"disturbance": "none"}}),
    "hinf-no-shaped-start": ("hinf", {}, {"start_wn": 0.0}),
    "hinf-10-rad-s": ("hinf", {"bandwidth": 10.0}, {}),
}


def controller_spec(label: str) -> tuple[str, dict, dict]:
    """(registry name, options, scenario fields) of a table label, an ablation or a registry name."""
    return CONTROLLERS.get(label) or ABLATIONS.get(label) or (label, {}, {})
DEFAULT_CONTROLLER = "hinf"


def case_scenario(case: Case, base: Scenario, test: str, controller: str, options: dict,
                  duration: float | None = None, fields: dict | None = None) -> Scenario:
    """The scenario of ``case`` on ``test`` for ``controller``: the base with the case's
    perturbation fields (and its duration, unless ``duration``) and the controller's own
    ``fields`` (its estimator settings on top of the case's, a shaped start)."""
    changes = case.changes()
    fields = dict(fields or {})
    if "estimator" in fields:
        changes["estimator"] = changes["estimator"].replace(**fields.pop("estimator"))
    sc = base.replace(reference=test, controller=controller, controller_options={**base.controller_options, **options},
                      **changes, **fields)
    return (sc if duration is None else sc.replace(duration_s=duration)).validate()


def plan(controllers, base: Scenario, cases=CASES, tests=TESTS, quick: bool = False) -> list[tuple[tuple, Run]]:
    """[((label, case name, test, noisy), Run)]: each case on each test for each controller,
    with sensor noise and without (the torque noise); the true-state anchors only once."""
    out = []
    for label in controllers:
        name, options, fields = controller_spec(label)
        registry.get(name)
        true_state = registry.get(name).estimator.get("kind") == "true-state"
        for case in cases:
            for test in tests:
                sc = case_scenario(case, base, test, name, options, duration=quick_duration(case) if quick else None,
                                   fields=fields)
                for noisy in ((True,) if true_state else (True, False)):
                    run_sc = sc if noisy else sc.replace(noise_std=0.0, disturbance=[
                        d for d in sc.disturbance if d.kind != "noise"])
                    out.append(((label, case.name, test, noisy),
                                Run.of(run_sc, label=f"{label}/{case.name}/{test}{'' if noisy else '/noise-free'}",
                                       decimate=DECIMATE)))
    return out


def _window(case: Case, t: np.ndarray) -> np.ndarray:
    if case.window is None:
        return t >= 0.5 * (t[-1] + (t[1] - t[0]))
    return (t >= case.window[0] - 1e-9) & (t < case.window[1] - 1e-9)


def case_figures(case: Case, noisy: dict, quiet: dict | None) -> dict:
    """The figures of one run (and its noise-free twin) of ``case`` (see the module)."""
    s = noisy["series"]
    t, x, x_ref, u = (np.asarray(s[k]) for k in ("t", "x", "x_ref", "u"))
    w = _window(case, t)
    e = (x - x_ref)[:, POSITIONS]
    rmse = np.sqrt(np.mean(e[w] ** 2, axis=0))
    out = {"worst_rmse": float(rmse.max()), "rmse": rmse.tolist(), "max_error": float(np.abs(e[w]).max()),
           "rejected_share": (noisy["metrics"].get("measurements") or {}).get("rejected_or_gated_share") or 0.0,
           "finite": bool(noisy["metrics"]["finite"])}
    counters = noisy["metrics"]["counters"]
    Ts = float(noisy["metrics"]["config"].get("Ts", 1e-3))
    out["time_on_a_stop_s"] = sum(counters.get(f"joint{j}_at_limit_updates", 0) for j in range(1, 5)) * Ts
    events = case.changes()["robot"].payload_events
    if events:
        after = t >= events[0].t_s
        out["peak_quill_error_m"] = float(np.abs(e[after, 2]).max())
    if quiet is not None:
        u0 = np.asarray(quiet["series"]["u"])
        n = min(len(u), len(u0))
        out["torque_noise_rms"] = float(np.sqrt(np.mean((u[:n] - u0[:n])[w[:n]] ** 2, axis=0)).max())
    else:
        out["torque_noise_rms"] = 0.0
    return out


def summarize(keyed_results, controllers, cases=CASES, tests=TESTS) -> dict:
    """{case: {label: figures, the worst over the tests (and which test)}}."""
    by_key = dict(keyed_results)
    table = {}
    for case in cases:
        row = {}
        for label in controllers:
            per_test = []
            for test in tests:
                noisy = by_key.get((label, case.name, test, True))
                if noisy is None:
                    continue
                per_test.append((test, case_figures(case, noisy, by_key.get((label, case.name, test, False)))))
            if not per_test:
                continue
            test, worst = max(per_test, key=lambda item: item[1]["worst_rmse"] if item[1]["finite"] else np.inf)
            row[label] = {**worst, "test": test,
                          "rejected_share": max(f["rejected_share"] for _, f in per_test),
                          "torque_noise_rms": max(f["torque_noise_rms"] for _, f in per_test),
                          "max_error": max(f["max_error"] for _, f in per_test)}
        table[case.name] = row
    return table


def verdicts(table: dict, cases=CASES, default: str = DEFAULT_CONTROLLER, anchor: str = "drake-idc ki 100") -> dict:
    """Per case: the default controller's figure against the issue's target, and against the
    anchor (>= 10x better)."""
    out = {}
    for case in cases:
        row = table.get(case.name, {})
        mine = row.get(default, {}).get("worst_rmse")
        theirs = row.get(anchor, {}).get("worst_rmse")
        out[case.name] = {
            "target": case.target,
            "meets_target": None if case.target is None or mine is None else bool(mine <= case.target),
            "ratio_to_anchor": None if mine is None or not theirs else float(theirs / mine),
        }
    return out


def write_markdown(summary: dict, path: Path) -> None:
    table, controllers = summary["table"], summary["controllers"]
    lines = [f"# Robustness: {', '.join(controllers)} on {', '.join(summary['tests'])}", "",
             "Worst position RMSE (rad or m) over the second half unless the case says, the worst of the tests. "
             f"Targets are issue #22's for `{DEFAULT_CONTROLLER}`; the anchor is Drake's InverseDynamicsController on "
             "the true state.", "",
             "| case | " + " | ".join(controllers) + " | target | met | anchor / default |",
             "|---|" + "---|" * (len(controllers) + 3)]
    cases = [c for c in CASES if c.name in table]
    for case in cases:
        row = table.get(case.name, {})
        v = summary["verdicts"][case.name]
        cells = [f"{row[c]['worst_rmse']:.2g}" if c in row else "-" for c in controllers]
        met = {None: "-", True: "yes", False: "**no**"}[v["meets_target"]]
        ratio = "-" if v["ratio_to_anchor"] is None else f"{v['ratio_to_anchor']:.3g}x"
        lines.append(f"| {case.name}{' (' + case.note + ')' if case.note else ''} | " + " | ".join(cells)
                     + f" | {'-' if case.target is None else format(case.target, 'g')} | {met} | {ratio} |")
    for metric, title, fmt in (("max_error", "Largest position error over the window (rad or m)", ".2g"),
                               ("rejected_share", "Samples with a measurement rejected or gated", ".3%"),
                               ("torque_noise_rms", "Torque noise: RMS of u - u(noise-free), largest joint "
                                                    "(N m or N)", ".3g")):
        lines += ["", f"## {title}", "", "| case | " + " | ".join(controllers) + " |",
                  "|---|" + "---|" * len(controllers)]
        for case in cases:
            row = table.get(case.name, {})
            lines.append(f"| {case.name} | " + " | ".join(format(row[c][metric], fmt) if c in row else "-"
                                                          for c in controllers) + " |")
    pick = table.get("2 kg picked up at 2.5 s", {})
    if pick:
        lines += ["", "## The pick-up", "",
                  "| controller | peak quill error after the pick [mm] | time on a stop [s] |", "|---|---|---|"]
        for c in controllers:
            if c in pick:
                lines.append(f"| {c} | {1e3 * pick[c].get('peak_quill_error_m', float('nan')):.3g} | "
                             f"{pick[c]['time_on_a_stop_s']:.3g} |")
    mc = summary.get("montecarlo") or {}
    if mc:
        lines += ["", f"## In-class Monte Carlo ({next(iter(mc.values()))['runs']} robots: masses x U(0.4, 1.6), "
                      "payload U(0, 2) kg, friction x U(0.5, 1.5))", "",
                  "| controller | within 1e-3 | median worst RMSE | largest |", "|---|---|---|---|"]
        for c, s in mc.items():
            lines.append(f"| {c} | {s['fraction_within_bound']:.1%} | {s['median_worst_position_rmse']:.3g} | "
                         f"{s['max_worst_position_rmse']:.3g} |")
    atomic_write_text(path, "\n".join(lines) + "\n")


def plot(summary: dict, path: Path, figure_format: str = "png"):
    """Dots on a log axis: each case's worst RMSE per controller, the targets as bars' ends."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from scara_drake.base.io import atomic_savefig

    table, controllers = summary["table"], summary["controllers"]
    names = [c.name for c in CASES if c.name in table]
    fig, ax = plt.subplots(figsize=(10, 0.45 * len(names) + 1.5))
    markers = "os^vDPX*"
    for k, label in enumerate(controllers):
        xs = [table[n][label]["worst_rmse"] if label in table[n] else np.nan for n in names]
        ax.semilogx(xs, np.arange(len(names)) + 0.08 * (k - len(controllers) / 2), markers[k % len(markers)],
                    label=label, ms=6, alpha=0.85)
    for i, case in enumerate(c for c in CASES if c.name in table):
        if case.target is not None:
            ax.plot([case.target] * 2, [i - 0.35, i + 0.35], color="k", lw=1.5)
    ax.set_yticks(np.arange(len(names)), names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("worst position RMSE over the window [rad or m] (black: the target)")
    ax.grid(alpha=0.3, which="both", axis="x")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("Robustness beyond the model: each case's worst error, per controller")
    fig.tight_layout()
    out = atomic_savefig(fig, path.with_suffix(f".{figure_format}"), dpi=100)
    plt.close(fig)
    return out


def run_robustness(out, controllers=None, jobs: int = 1, scheduler=None, quick: bool = False, progress=print,
                   base: Scenario | None = None, montecarlo_runs: int | None = None, bar: bool | None = None,
                   figure_format: str = "png", cases=None) -> dict:
    """Everything ``scara-drake robustness`` does (see the module). ``quick``: setpoint3 only,
    2 s (4 s for the pick-up), 20 Monte Carlo robots; otherwise 5 s (8 s), 200 robots.
    ``cases``: the names of the cases to run (default: all of :data:`CASES`)."""
    from scara_drake.base.io import check_output_dir, check_output_file
    from scara_drake.studies import montecarlo
    from scara_drake.studies.experiments import preflight

    controllers = list(controllers or CONTROLLERS)
    for label in controllers:
        registry.get(controller_spec(label)[0])
    check_output_dir(out)
    for name in ("robustness.json", "robustness.md", f"robustness.{figure_format}"):
        check_output_file(Path(out) / name)
    duration = 2.0 if quick else 5.0
    base = base or Scenario()
    tests = TESTS[:1] if quick else TESTS
    chosen = [c for c in CASES if cases is None or c.name in cases or c.scenario in cases]
    unknown = sorted(set(cases or ()) - {c.name for c in CASES} - {c.scenario for c in CASES})
    if unknown or not chosen:
        raise ConfigError(f"cases {', '.join(map(repr, unknown or cases))}: choose from "
                          + ", ".join(c.scenario for c in CASES))
    cases = tuple(Case(c.name, c.scenario, (3.0, 4.0), c.target, c.note) if quick and c.window else c for c in chosen)
    keyed = plan(controllers, base, cases, tests, quick)
    preflight(keyed[0][1].scenario)
    mc_runs = montecarlo_runs if montecarlo_runs is not None else (20 if quick else 200)
    mc_specs = {}
    for label in controllers:
        name, options, fields = controller_spec(label)
        fields = dict(fields)
        if "estimator" in fields:
            fields["estimator"] = base.estimator.replace(**fields["estimator"])
        mc_base = base.replace(reference="setpoint3", controller=name, duration_s=duration,
                               controller_options={**base.controller_options, **options}, **fields)
        mc_specs[label] = montecarlo.plan(mc_runs, seed=0, base=mc_base) if mc_runs else []
    out = ensure_writable_dir(out)
    specs = [run for _, run in keyed] + [run for runs in mc_specs.values() for run in runs]
    results = run_all(specs, cache=ResultCache(out / "cache"), jobs=jobs, scheduler=scheduler, progress=progress,
                      bar=bar)
    table = summarize(zip([k for k, _ in keyed], results[:len(keyed)]), controllers, cases, tests)
    done = len(keyed)
    mc = {}
    for label, runs in mc_specs.items():
        if runs:
            mc[label] = {k: v for k, v in montecarlo.summarize(results[done:done + len(runs)], 1e-3).items()
                         if k != "all"}
            done += len(runs)
    summary = {"controllers": controllers, "tests": list(tests), "duration_s": duration, "quick": quick,
               "cases": [{"name": c.name, "scenario": c.scenario, "window": c.window, "target": c.target,
                          "note": c.note} for c in cases],
               "table": table, "verdicts": verdicts(table, cases) if DEFAULT_CONTROLLER in controllers else {},
               "montecarlo": mc}
    atomic_write_json(out / "robustness.json", summary)
    if summary["verdicts"]:
        write_markdown(summary, out / "robustness.md")
    summary["figure"] = str(plot(summary, out / "robustness", figure_format))
    return summary


def quick_duration(case: Case) -> float:
    """``--quick``'s run length: 2 s, and 4 s for a case measured over a window of its own."""
    return 4.0 if case.window else 2.0


def check_controllers(text: str) -> list[str]:
    """``--controllers`` as a list: labels of :data:`CONTROLLERS` or :data:`ABLATIONS`, or
    registry names."""
    labels = [c.strip() for c in text.split(",") if c.strip()]
    if not labels:
        raise ConfigError(f"--controllers {text!r}: give one or more controllers, separated by commas")
    for label in labels:
        if label not in CONTROLLERS and label not in ABLATIONS:
            registry.get(label)
    return labels
