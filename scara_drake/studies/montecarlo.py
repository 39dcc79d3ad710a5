"""``scara-drake montecarlo``: robustness of a controller to a perturbed real robot.

Each run draws a true robot around the URDF's nominal one (all four masses x U(0.4, 1.6),
a payload of U(0, 2) kg on the tool, every friction coefficient x U(0.5, 1.5)) while the
controller and the filter keep the nominal model, simulates one setpoint test, and counts
whether it tracks within the stated bound: the worst second-half position RMSE (rad or m)
below ``bound``. Draws are seeded per run (seed, run index), so a run's robot does not depend
on how many runs there are; results are cached, so an interrupted study resumes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scara_drake.base.errors import ConfigError
from scara_drake.base.io import (
    atomic_savefig,
    atomic_write_json,
    atomic_write_text,
    ensure_writable_dir,
    results_folder,
)
from scara_drake.base.numbers import is_integer_in
from scara_drake.control import registry
from scara_drake.sim.scenario import Scenario
from scara_drake.studies.cache import ResultCache
from scara_drake.studies.executor import run_all
from scara_drake.studies.experiments import Run

#: what a study writes into its folder beside cache/
MONTECARLO_OUTPUTS = ("montecarlo.json", "montecarlo.md", "montecarlo.png")
MASS_RANGE = (0.4, 1.6)
PAYLOAD_RANGE = (0.0, 2.0)
FRICTION_RANGE = (0.5, 1.5)


def draw_robot(seed: int, index: int) -> dict:
    """The perturbation of run ``index``: ScaraParameters.scaled keys plus ``payload`` [kg]."""
    rng = np.random.default_rng([seed, index])
    masses = rng.uniform(*MASS_RANGE, 4)
    friction = rng.uniform(*FRICTION_RANGE, 4)
    changes = {f"m{i + 1}": float(masses[i]) for i in range(4)}
    changes.update({f"b{i + 1}": float(friction[i]) for i in range(4)})
    changes["payload"] = float(rng.uniform(*PAYLOAD_RANGE))
    return changes


def perturbed_scenario(base: Scenario, seed: int, index: int) -> Scenario:
    """Run ``index``'s scenario: ``base`` with the perturbation of :func:`draw_robot` on top of
    its robot (factors multiply its ``robot.scale``, the payload adds to its payload) and the
    noise seed ``seed + index``."""
    changes = draw_robot(seed, index)
    payload = changes.pop("payload")
    scale = dict(base.robot.scale)
    for key, factor in changes.items():
        scale[key] = scale.get(key, 1.0) * factor
    robot = base.robot.replace(payload_kg=base.robot.payload_kg + payload, scale=scale)
    return base.replace(seed=seed + index, robot=robot)


#: the most runs one study plans (planning costs ~7 ms a run; 10000 runs of 5 s are a day on 2 cores)
MAX_RUNS = 10_000


def plan(runs: int, seed: int = 0, variant: str = "hinf", reference: str = "setpoint3",
         duration: float = 5.0, noise_std: float = 1e-5, base: Scenario | None = None,
         progress=None) -> list[Run]:
    """The runs of a study: ``base`` (default: the reference with the controller, duration and
    noise given) on ``runs`` perturbed robots (1..MAX_RUNS). ``progress`` (a
    :class:`~scara_drake.base.progress.Progress`) advances once per planned run."""
    if not is_integer_in(runs, 1, MAX_RUNS):
        raise ConfigError(f"runs = {runs!r}: must be an integer within [1, {MAX_RUNS}]")
    registry.get(variant)
    if base is None:
        base = Scenario(reference=reference, controller=variant, duration_s=duration, noise_std=noise_std)
    base.validate()
    out = []
    for i in range(runs):
        out.append(Run.of(perturbed_scenario(base, seed, i), label=f"{base.controller}/{base.reference}/robot {i}",
                          decimate=50))
        if progress is not None:
            progress.advance()
    return out


def summarize(results, bound: float) -> dict:
    rows = []
    for r in results:
        m = r["metrics"]
        worst = max(m["rmse_second_half"][k] for k in ("x1", "x3", "x5", "x7"))
        robot = {**r["spec"]["scale"], "payload": r["spec"]["payload_kg"]}
        counters = m["counters"]
        attenuation = (m.get("attenuation") or {}).get("run") or {}
        rows.append({"seed": r["spec"]["seed"], "robot": robot, "worst_position_rmse": worst,
                     "finite": m["finite"], "saturation_time_s": m.get("saturation_time_s", 0.0),
                     "riccati_failures": counters.get("controller_riccati_failures", 0),
                     "rejected_or_gated_share": (m.get("measurements") or {}).get("rejected_or_gated_share"),
                     "on_a_stop": any(counters.get(f"joint{j}_at_limit_updates", 0) for j in range(1, 5)),
                     "degraded": m.get("degraded"), "degraded_reasons": m.get("degraded_reasons", []),
                     "gamma2": attenuation.get("gamma2"), "rho2": attenuation.get("rho2")})
    within = [row for row in rows if row["finite"] and row["worst_position_rmse"] <= bound]
    ordered = sorted(rows, key=lambda row: -row["worst_position_rmse"] if row["finite"] else -np.inf)
    shares = [row["rejected_or_gated_share"] for row in rows if row["rejected_or_gated_share"] is not None]
    return {
        "runs": len(rows),
        "bound_rad_or_m": bound,
        "fraction_within_bound": len(within) / len(rows) if rows else 0.0,
        "median_worst_position_rmse": float(np.median([r["worst_position_rmse"] for r in rows])) if rows else None,
        "max_worst_position_rmse": float(max(r["worst_position_rmse"] for r in rows)) if rows else None,
        "nonfinite_runs": sum(not r["finite"] for r in rows),
        "runs_on_a_stop": sum(r["on_a_stop"] for r in rows),
        "degraded_runs": sum(bool(r["degraded"]) for r in rows),
        "max_rejected_or_gated_share": max(shares) if shares else None,
        "worst_cases": ordered[:5],
        "all": rows,
    }


#: the figure's panels: each perturbed quantity, in words (keys of a row's ``robot``)
FIGURE_PANELS = (("m1", "arm 1 mass m1"), ("m2", "arm 2 mass m2"), ("m3", "quill mass m3"), ("m4", "tool mass m4"),
                 ("b1", "shoulder friction b1"), ("b2", "elbow friction b2"), ("b3", "quill friction b3"),
                 ("b4", "wrist friction b4"), ("payload", "payload"))


def montecarlo_figure(summary: dict):
    """The worst second-half position RMSE of every run against each perturbed quantity (a
    mass or friction factor of the URDF's value, the payload in kg), on a log axis with the
    bound drawn: which perturbation the misses line up with. Runs within the bound are blue
    dots, the others orange; the five worst are ringed; a run that is not finite is a red
    cross at the top of every panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, bound = summary["all"], float(summary["bound_rad_or_m"])
    worst = np.array([r["worst_position_rmse"] if r["finite"] else np.nan for r in rows], dtype=float)
    finite = np.isfinite(worst) & (worst > 0)
    within = finite & (worst <= bound)
    ringed = {r["seed"] for r in summary["worst_cases"] if r["finite"]}  # a run's seed is its own
    ringed = np.array([r["seed"] in ringed for r in rows], dtype=bool)
    fig, axes = plt.subplots(3, 3, figsize=(12, 9), sharey=True, layout="constrained")
    values = np.concatenate([worst[finite], [bound]])
    lo, hi = np.log10(values.min()), np.log10(values.max())
    ylim = (10 ** np.floor(lo - 0.1), 10 ** np.ceil(hi + 0.1))
    for ax, (key, words) in zip(axes.ravel(), FIGURE_PANELS):
        x = np.array([float(r["robot"].get(key, 0.0 if key == "payload" else 1.0)) for r in rows])
        ax.set_yscale("log")
        ax.axhline(bound, color="k", ls="--", lw=1.0, label=f"bound {bound:g}")
        ax.plot(x[within], worst[within], "o", color="tab:blue", ms=4, label="within the bound")
        ax.plot(x[finite & ~within], worst[finite & ~within], "o", color="tab:orange", ms=4, label="beyond it")
        ax.plot(x[ringed], worst[ringed], "o", mfc="none", mec="k", ms=9, label="the 5 worst")
        if (~finite).any():
            ax.plot(x[~finite], [ylim[1]] * int((~finite).sum()), "x", color="red", ms=8, clip_on=False,
                    label="not finite")
        ax.set_ylim(*ylim)
        ax.set_xlabel(f"{words} [kg]" if key == "payload" else f"{words}, factor of the URDF's (dimensionless)",
                      fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("worst position RMSE, 2nd half [rad or m]", fontsize=8)
    handles, labels = [], []
    for ax in axes.ravel():  # each label once, and only for what is drawn (no "beyond it" if none is)
        for h, label in zip(*ax.get_legend_handles_labels()):
            if label not in labels and len(np.atleast_1d(h.get_xdata())):
                handles.append(h)
                labels.append(label)
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=8, frameon=False)
    fig.suptitle(f"Monte Carlo: {summary.get('variant', '')} on {summary.get('reference', '')}, {len(rows)} robots, "
                 f"{summary['fraction_within_bound']:.0%} within {bound:g}")
    return fig


def run_montecarlo(out, runs: int, jobs: int = 1, scheduler=None, seed: int = 0, variant: str = "hinf",
                   reference: str = "setpoint3", duration: float = 5.0, bound: float = 1e-2, progress=print,
                   base: Scenario | None = None, bar: bool | None = None):
    """Everything ``scara-drake montecarlo`` does; ``base`` (a scenario) replaces the
    reference/controller/duration arguments as the scenario every run perturbs.

    Checks before any run: the output paths, and the base scenario built in this process
    (:func:`~scara_drake.studies.experiments.preflight`), so a scenario that cannot run fails once,
    before the workers start. ``progress`` receives the per-run lines (None: silent); ``bar``
    as in :func:`~scara_drake.studies.executor.run_all`."""
    from scara_drake.base.io import check_output_dir, check_output_file
    from scara_drake.base.progress import Progress
    from scara_drake.studies.experiments import preflight

    check_output_dir(out)
    for name in ("montecarlo.json", "montecarlo.md", "montecarlo.png"):
        check_output_file(Path(out) / name)
    check_output_dir(Path(out) / "cache", "cache directory")
    if scheduler:
        from scara_drake.studies.executor import check_scheduler

        check_scheduler(scheduler)
    if base is None:
        base = Scenario(reference=reference, controller=variant, duration_s=duration)
    base = base.validate()
    preflight(base)
    variant, reference, duration = base.controller, base.reference, base.duration_s
    with Progress(runs, desc="planning", lines=None, bar=bar if runs >= 200 else False) as planning:
        specs = plan(runs, seed, base=base, progress=planning)
    out = ensure_writable_dir(out)
    results = run_all(specs, cache=ResultCache(out / "cache"), jobs=jobs, scheduler=scheduler,
                      progress=progress, bar=bar, series=False)  # the summary reads specs and metrics
    summary = summarize(results, bound)
    summary.update({"variant": variant, "reference": reference, "duration_s": duration, "seed": seed,
                    "perturbation": {"masses": MASS_RANGE, "payload_kg": PAYLOAD_RANGE, "friction": FRICTION_RANGE}})
    lines = [f"# Monte Carlo: {variant} on {reference}, {runs} perturbed robots", "",
             f"Masses x U{MASS_RANGE}, payload U{PAYLOAD_RANGE} kg, friction x U{FRICTION_RANGE}; "
             f"bound: worst 2nd-half position RMSE <= {bound:g} rad or m.", "",
             f"* fraction within the bound: {summary['fraction_within_bound']:.1%}",
             f"* median worst RMSE: {summary['median_worst_position_rmse']:.3g}, "
             f"largest: {summary['max_worst_position_rmse']:.3g}",
             f"* runs with a non-finite value: {summary['nonfinite_runs']}; on a joint stop: "
             f"{summary['runs_on_a_stop']}; degraded (health.py): {summary['degraded_runs']}",
             "* most measurements rejected or gated in one run: "
             + ("n/a" if summary["max_rejected_or_gated_share"] is None
                else f"{summary['max_rejected_or_gated_share']:.3%}"),
             "",
             "![worst RMSE against each perturbation, the bound dashed](montecarlo.png)", "", "Worst cases:", "",
             "| seed | worst RMSE | m1..m4 factors | payload kg |", "|---|---|---|---|"]
    for row in summary["worst_cases"]:
        robot = row["robot"]
        lines.append(f"| {row['seed']} | {row['worst_position_rmse']:.3g} | "
                     + ", ".join(f"{robot[f'm{i}']:.2f}" for i in range(1, 5)) + f" | {robot['payload']:.2f} |")
    with results_folder(out, MONTECARLO_OUTPUTS):  # the study replaces the old one whole; cache/ is kept
        atomic_write_json(out / "montecarlo.json", summary)
        figure = montecarlo_figure(summary)
        try:
            atomic_savefig(figure, out / "montecarlo.png", dpi=90)
        finally:
            import matplotlib.pyplot as plt

            plt.close(figure)
        atomic_write_text(out / "montecarlo.md", "\n".join(lines) + "\n")
    return summary
