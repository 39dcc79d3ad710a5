"""``scara-drake reproduce``: the paper's Tables I-X and figures, beside the printed values.

Runs tests 1-8 (the packaged scenarios setpoint1..setpoint8) for every registered controller
(``hinf`` and ``flatness`` beside the paper's tables, the others in their own tables), all
with the H-infinity KF, and the m2 sweep of Tables II/VII; writes CSV and Markdown tables,
figures and REPRODUCTION.md. Each run is a :class:`~scara_drake.sim.scenario.Scenario`; independent
runs go through :mod:`scara_drake.studies.executor` (``--jobs`` local processes, or ``--scheduler``
for Dask) and are cached by the hash of the scenario's YAML.
"""

from __future__ import annotations

import csv
import io
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from scara_drake.base.errors import ConfigError  # noqa: E402
from scara_drake.base.io import atomic_savefig, atomic_write_text, ensure_writable_dir, results_folder  # noqa: E402
from scara_drake.control import registry  # noqa: E402
from scara_drake.robot.reference import setpoint_names  # noqa: E402
from scara_drake.sim.plots import controller_title, plot_result  # noqa: E402
from scara_drake.sim.scenario import Scenario  # noqa: E402
from scara_drake.studies.cache import ResultCache  # noqa: E402
from scara_drake.studies.executor import run_all  # noqa: E402
from scara_drake.studies.experiments import Run, series_to_result  # noqa: E402
from scara_drake.studies.paper_tables import PAPER_TABLES, ROMAN, read_paper_table, tables_dir  # noqa: E402
from scara_drake.studies.reproduction_doc import render  # noqa: E402

M2_TEST = "setpoint3"  # the paper's Table II 0 % row is Table I's test 3 (up to E25)


@dataclass
class Plan:
    """The runs of a reproduction: every controller on every test, and the m2 sweep.

    Each run is ``base`` (default ``Scenario()``: noise 1e-5, seed 0, the packaged robot)
    with the test's reference, the controller, the duration and, for the sweep, the real m2
    multiplied by (1 + change) on top of the base robot."""

    variants: list  # registry controller names
    tests: list
    m2_changes: list
    duration: float
    base: Scenario = field(default_factory=Scenario)
    studies: bool = False  # the equal-bandwidth comparison and the rho sweep (robustness.py)
    study_duration: float = 5.0
    rho_runs: int = 40
    #: random initial states per test for the initial-conditions claim (claims.py)
    initial_runs: int = 20

    @property
    def noise_std(self) -> float:
        return self.base.noise_std

    @property
    def seed(self) -> int:
        return self.base.seed

    def scenario(self, controller: str, test: str, m2_change: float = 0.0) -> Scenario:
        robot = self.base.robot
        if m2_change:
            scale = {**robot.scale, "m2": round(robot.scale.get("m2", 1.0) * (1.0 + m2_change), 12)}
            robot = robot.replace(scale=scale)
        return self.base.replace(reference=test, controller=controller, duration_s=self.duration, robot=robot)

    def keyed(self) -> list[tuple[str, object, Run]]:
        """[(section, key, Run)]: "tables" runs (key None: found by their spec), "compare" runs
        keyed (column, perturbation) and "rho" runs keyed (rho factor, robot index)."""
        out = []
        for variant in self.variants:
            for test in self.tests:
                out.append(("tables", None, Run.of(self.scenario(variant, test), label=f"{variant}/{test}")))
            for change in self.m2_changes:
                if change != 0.0:
                    out.append(("tables", None, Run.of(self.scenario(variant, M2_TEST, change),
                                                       label=f"{variant}/{M2_TEST}/m2{change:+.0%}")))
        if self.studies:
            for variant in CLAIM_VARIANTS:
                for test in self.tests:
                    for i, q in enumerate(random_starts(test, self.initial_runs, self.seed)):
                        # 10 s also with --quick: a verdict on convergence must not depend on it
                        sc = self.scenario(variant, test).replace(initial_q=[float(v) for v in q],
                                                                  duration_s=INITIAL_DURATION)
                        out.append(("initial", (variant, test, i), Run.of(sc, label=f"{variant}/{test}/start {i}",
                                                                           decimate=50)))
            from scara_drake.studies.claims import TRACKED_WITHOUT_X7, WRIST_MOTOR_REMOVED

            for variant in CLAIM_VARIANTS:
                for test in self.tests:
                    # the fewer-inputs claim: the wrist motor removed (ERRATA E23); 10 s as above
                    options = {"actuated": list(WRIST_MOTOR_REMOVED), "tracked": list(TRACKED_WITHOUT_X7)}
                    sc = self.scenario(variant, test).replace(duration_s=INITIAL_DURATION, controller_options={
                        **self.base.controller_options, **options})
                    out.append(("underactuated", (variant, test), Run.of(sc, label=f"{variant}/{test}/no wrist motor",
                                                                          decimate=50)))
            from scara_drake.robot.model import ScaraModel
            from scara_drake.studies import tradeoff
            from scara_drake.studies.comparison import comparison_specs, rho_specs

            out += [("compare", key, run) for key, run in comparison_specs(self.base, self.study_duration)]
            out += [("tradeoff", key, run) for key, run in tradeoff.specs(self.base, ScaraModel(), self.study_duration)]
            out += [("rho", key, run) for key, run in
                    rho_specs(self.base, ScaraModel(), self.rho_runs, self.study_duration, seed=self.seed)]
        return out

    def specs(self) -> list[Run]:
        return [run for _, _, run in self.keyed()]


#: the claims are judged on the paper's method as the errata correct it and on the default
CLAIM_VARIANTS = ("hinf-nominal", "hinf")
#: frozen points per reference of the attenuation claim, and the random starts' run length
ATTENUATION_POINTS = 8
INITIAL_DURATION = 10.0


def random_starts(test: str, count: int, seed: int = 0) -> np.ndarray:
    """``count`` joint positions at rest drawn uniformly within the middle 80 % of the joint
    ranges (seeded by the test's name and ``seed``): the initial-conditions claim's starts."""
    from scara_drake.robot.parameters import ScaraParameters

    p = ScaraParameters.from_urdf()
    lo, hi = np.asarray(p.q_lower, float), np.asarray(p.q_upper, float)
    mid, half = 0.5 * (lo + hi), 0.4 * (hi - lo)
    rng = np.random.default_rng([seed, sum(map(ord, test))])
    return mid + half * rng.uniform(-1.0, 1.0, size=(count, 4))


def make_plan(quick: bool = False, variants=None, base: Scenario | None = None, studies: bool | None = None) -> Plan:
    """The full reproduction (10 s runs, m2 0..60 % in steps of 10; the studies with 40 Monte
    Carlo robots of 5 s per rho) or ``quick`` (3 s, m2 0/30/60 %, 3 robots of 3 s). ``studies``
    defaults to True when every controller is reproduced (no ``variants``)."""
    available = registry.names()
    unknown = [v for v in (variants or []) if v not in available]
    if unknown:
        raise ConfigError(f"unknown controller(s) {', '.join(unknown)}; choose from {', '.join(available)}")
    chosen = list(variants) if variants else available
    base = (base or Scenario()).validate()
    studies = (not variants) if studies is None else bool(studies)
    if quick:
        return Plan(chosen, setpoint_names(), [0.0, 0.3, 0.6], duration=3.0, base=base, studies=studies,
                    study_duration=3.0, rho_runs=3, initial_runs=3)
    return Plan(chosen, setpoint_names(), [round(0.1 * k, 1) for k in range(7)], duration=10.0, base=base,
                studies=studies)


def _lookup(results, variant, reference, m2=0.0):
    for r in results:
        s = r["spec"]
        if s["controller"] == variant and s["reference"] == reference and abs(s["m2_change"] - m2) < 1e-9:
            return r
    return None


def table_rows(results, plan: Plan, variant: str, kind: str, scale: float):
    """{row label: {column: value in the table's printed unit}} for one variant. ``kind`` is a
    metrics.json key, or ``rmse_m2`` / ``rmse_m2_second_half`` for the m2 sweep."""
    rows = {}
    if kind.startswith("rmse_m2"):
        metric = "rmse_second_half" if kind.endswith("second_half") else "rmse"
        for change in plan.m2_changes:
            r = _lookup(results, variant, M2_TEST, change)
            if r:
                rows[str(int(round(change * 100)))] = {k: _scaled(v, scale) for k, v in r["metrics"][metric].items()}
        return rows
    for i, test in enumerate(plan.tests, start=1):
        r = _lookup(results, variant, test)
        if r:
            rows[str(i)] = {k: _scaled(v, scale) for k, v in r["metrics"][kind].items()}
    return rows


def _scaled(v, scale):
    return None if v is None else v / scale


def _fmt(v):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    if v == 0:
        return "0"
    return f"{v:.4g}" if 1e-3 <= abs(v) < 1e5 else f"{v:.2e}"


def write_table(out_dir: Path, stem: str, caption: str, rows: dict, paper: dict | None, row_title: str):
    """CSV (long form: row, column, ours, paper, ratio) and Markdown (ours / paper (ratio))."""
    columns = list(next(iter(rows.values())).keys()) if rows else []
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow([row_title, "column", "ours", "paper", "ratio_ours_over_paper"])
    lines = [f"**{caption}**", "", f"| {row_title} | " + " | ".join(columns) + " |",
             "|---" * (len(columns) + 1) + "|"]
    for label, values in rows.items():
        cells = []
        for c in columns:
            ours = values[c]
            printed = paper.get(label, {}).get(c) if paper else None
            ratio = ours / printed if printed and ours is not None else None
            w.writerow([label, c, "" if ours is None else f"{ours:.6g}", "" if printed is None else f"{printed:g}",
                        "" if ratio is None else f"{ratio:.4g}"])
            cells.append(_fmt(ours) if printed is None else f"{_fmt(ours)} / {_fmt(printed)} ({_fmt(ratio)}x)")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    atomic_write_text(out_dir / f"{stem}.csv", buf.getvalue())
    md = "\n".join(lines) + "\n"
    atomic_write_text(out_dir / f"{stem}.md", md)
    return md


#: the paper's H-infinity tables (I-V) are shown a second time for the printed law
PRINTED_LAW = "hinf-printed"
#: what a reproduction writes into its folder beside cache/ (io.results_folder)
REPRODUCE_OUTPUTS = ("tables", "figures", "REPRODUCTION.md")


def table_readings(results, plan: Plan, number: int, variant: str) -> dict:
    """Our readings of printed table ``number`` for ``variant``: {"": rows} (:func:`table_rows`),
    or for an RMSE table {"whole run": rows, "second half": rows}: the printed values look like
    post-transient errors, so both readings are shown beside them."""
    _, _, kind, scale, _ = PAPER_TABLES[number]
    if kind not in ("rmse", "rmse_m2"):
        return {"": table_rows(results, plan, variant, kind, scale)}
    second = "rmse_second_half" if kind == "rmse" else "rmse_m2_second_half"
    return {"whole run": table_rows(results, plan, variant, kind, scale),
            "second half": table_rows(results, plan, variant, second, scale)}


def _paper_table(results, plan, tables_dir, number, variant, reference_dir, stem_prefix=""):
    """{number: markdown, number + 0.5: the 2nd-half reading} of one paper table for ``variant``."""
    fname, _, kind, _, caption = PAPER_TABLES[number]
    paper = read_paper_table(fname, reference_dir)
    stem = stem_prefix + Path(fname).stem.replace("paper_", "")
    who = f" - {variant}" if stem_prefix else ""
    row_title = "m2 change %" if kind == "rmse_m2" else "test"
    readings = list(table_readings(results, plan, number, variant).values())
    out = {number: write_table(tables_dir, stem, f"Table {ROMAN[number]}{who}: {caption} (ours / paper (ratio))",
                               readings[0], paper, row_title)}
    if len(readings) > 1:
        out[number + 0.5] = write_table(
            tables_dir, stem + "_second_half",
            f"Table {ROMAN[number]}{who}, our RMSE over the second half of each run (ours / paper (ratio))",
            readings[1], paper, row_title)
    return out


def write_tables(results, plan: Plan, out_dir: Path, reference_dir=None):
    """(paper tables of the default controllers {number: md}, the same H-infinity tables for the
    printed law {number: md}, the other controllers' tables {(variant, kind): md})."""
    tables_dir = ensure_writable_dir(out_dir / "tables")
    markdown, printed = {}, {}
    for number, (_, variant, _, _, _) in PAPER_TABLES.items():
        if variant in plan.variants:
            markdown.update(_paper_table(results, plan, tables_dir, number, variant, reference_dir))
        if variant == "hinf" and PRINTED_LAW in plan.variants:
            printed.update(_paper_table(results, plan, tables_dir, number, PRINTED_LAW, reference_dir,
                                        stem_prefix="printed_law_"))
    extra = {}
    kinds = [("rmse", 1e-3, "tracking RMSE x 1e-3"), ("rmse_second_half", 1e-3, "tracking RMSE x 1e-3, 2nd half"),
             ("rmse_m2_second_half", 1e-3, "RMSE x 1e-3, 2nd half, m2 changed (setpoint3)"),
             ("estimation_rmse", 1e-5, "KF estimation RMSE x 1e-5"),
             ("convergence_time_s", 1.0, "convergence time [s]"),
             ("energy_share_percent", 1.0, "actuator energy [%]")]
    for variant in plan.variants:
        if variant in ("hinf", "flatness", PRINTED_LAW):
            continue
        for kind, scale, caption in kinds:
            rows = table_rows(results, plan, variant, kind, scale)
            if rows:
                row_title = "m2 change %" if kind.startswith("rmse_m2") else "test"
                extra[(variant, kind)] = write_table(tables_dir, f"{variant}_{kind}", f"{variant}: {caption}",
                                                     rows, None, row_title)
    return markdown, printed, extra


#: ours and the paper's agree on a table when the median of ours / printed over its cells lies
#: within this factor either way (the same order of magnitude; fixed before the runs)
AGREE_FACTOR = 3.0
#: an m2 table's trend agrees when our largest move (0 -> the largest change) is at most this
#: times the printed largest move plus these points
TREND_FACTOR, TREND_POINTS = 2.0, 0.05


def _cells(ours: dict, paper: dict) -> list[float]:
    """ours / printed over the cells both have (finite, the printed one non-zero)."""
    out = []
    for row, cols in (paper or {}).items():
        mine = ours.get(row) or {}
        for col, printed in cols.items():
            v = mine.get(col)
            if v is not None and np.isfinite(v) and printed and np.isfinite(printed):
                out.append(v / printed)
    return out


def _moves(rows: dict) -> tuple[float, float] | None:
    """The smallest and largest |cell at the largest change / cell at 0 - 1| of an m2 table."""
    keys = sorted(rows, key=float)
    if len(keys) < 2:
        return None
    first, last = rows[keys[0]], rows[keys[-1]]
    moves = [abs(last[c] / first[c] - 1.0) for c in first if first[c] and last.get(c) is not None]
    return (min(moves), max(moves)) if moves else None


def agreement(results, plan: Plan, reference_dir=None) -> dict:
    """{"factor", "trend_rule", "tables"}: the rules (:data:`AGREE_FACTOR`, :data:`TREND_FACTOR`,
    :data:`TREND_POINTS`) and per printed table of a reproduced controller how ours compare
    with the paper's cells (the median of ours / printed, the share within the factor, for each
    of :func:`table_readings`), the trend of the m2 tables (how far their cells move from 0 to
    the largest change) and the energy shares' ranges per actuator. Every number from the runs
    and the packaged CSVs."""
    out = []
    for number, (fname, variant, kind, _, caption) in PAPER_TABLES.items():
        paper = read_paper_table(fname, reference_dir)
        if variant not in plan.variants or not paper:
            continue
        readings = table_readings(results, plan, number, variant)
        row = {"table": ROMAN[number], "variant": variant, "kind": kind, "caption": caption, "readings": {}}
        for name, rows in readings.items():
            ratios = _cells(rows, paper)
            if ratios:
                median = float(np.median(ratios))
                within = sum(1.0 / AGREE_FACTOR <= r <= AGREE_FACTOR for r in ratios)
                row["readings"][name] = {"median_ratio": median, "cells": len(ratios), "within": within,
                                         "agree": 1.0 / AGREE_FACTOR <= median <= AGREE_FACTOR}
        if kind == "rmse_m2":
            row["moves_paper"] = _moves(paper)
            row["moves_ours"] = _moves(readings["second half"])
            row["top_change"] = max(float(k) for k in paper)
            pm, om = row["moves_paper"], row["moves_ours"]
            row["trend_agrees"] = pm is not None and om is not None and om[1] <= TREND_FACTOR * pm[1] + TREND_POINTS
        if kind == "energy_share_percent":
            ours = readings[""]
            row["shares"] = {c: ((min(r[c] for r in paper.values()), max(r[c] for r in paper.values())),
                                 (min(r[c] for r in ours.values()), max(r[c] for r in ours.values())) if ours else None)
                             for c in next(iter(paper.values()))}
        out.append(row)
    return {"factor": AGREE_FACTOR, "trend_rule": (TREND_FACTOR, TREND_POINTS), "tables": out}


def _max_or_unsettled(rows):
    values = [v for row in rows for v in row.values()]
    return "unsettled" if any(v is None for v in values) else float(max(values))


def comparison_rows(results, plan: Plan):
    """Per variant: the mean over the 8 tests of the position RMSE (whole run and second
    half), worst KF velocity RMSE, and max |u|."""
    out = {}
    for variant in plan.variants:
        runs = [_lookup(results, variant, t) for t in plan.tests]
        runs = [r for r in runs if r]
        if not runs:
            continue
        pos = ["x1", "x3", "x5", "x7"]
        out[variant] = {
            "position RMSE, whole run (mean of tests)": float(np.mean([[r["metrics"]["rmse"][k] for k in pos]
                                                                     for r in runs])),
            "position RMSE, 2nd half (mean of tests)": float(np.mean([[r["metrics"]["rmse_second_half"][k]
                                                                     for k in pos] for r in runs])),
            "quill RMSE, 2nd half (max of tests)": float(max(r["metrics"]["rmse_second_half"]["x5"] for r in runs)),
            "max convergence time [s]": _max_or_unsettled(r["metrics"]["convergence_time_s"] for r in runs),
            "max abs u1 [N m]": float(max(r["metrics"]["max_abs_u"]["u1"] for r in runs)),
            "saturated updates (sum)": int(sum(r["metrics"]["counters"].get("controller_saturated_updates", 0)
                                               for r in runs)),
        }
    return out


#: one marker per controller in the comparison chart (with the colour: readable in grey print)
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "h")


def worst_rmse_second_half(run) -> float:
    """The largest second-half position RMSE of a stored run [rad or m] (the quantity of the
    comparison chart and of the Monte Carlo bound); NaN for a missing run or value."""
    if not run:
        return float("nan")
    values = [run["metrics"]["rmse_second_half"].get(k) for k in ("x1", "x3", "x5", "x7")]
    values = [np.nan if v is None else float(v) for v in values]
    return float("nan") if any(np.isnan(values)) else float(max(values))


def comparison_figure(results, plan: Plan):
    """Every controller's worst second-half position RMSE on every test, as dots on a log
    axis (a bar on a log axis starts at an arbitrary floor, so its length means nothing).
    The controllers sit side by side within each test; the legend is outside the axes, right
    of the data. A run whose value is not finite is a red cross at the top."""
    fig, ax = plt.subplots(figsize=(12, 4.2), layout="constrained")
    n = max(1, len(plan.variants))
    spread = 0.6  # of the unit distance between two tests
    offsets = (np.arange(n) - (n - 1) / 2) * (spread / max(1, n - 1)) if n > 1 else np.zeros(1)
    positions = np.arange(len(plan.tests))
    finite_values, missing = [], []
    for j, variant in enumerate(plan.variants):
        values = np.array([worst_rmse_second_half(_lookup(results, variant, test)) for test in plan.tests])
        ok = np.isfinite(values) & (values > 0)
        finite_values += values[ok].tolist()
        missing += [positions[k] + offsets[j] for k in np.nonzero(~ok)[0]
                    if _lookup(results, variant, plan.tests[k])]
        ax.plot(positions[ok] + offsets[j], values[ok], ls="none", marker=MARKERS[j % len(MARKERS)], ms=6,
                label=controller_title(variant))
    ax.set_yscale("log")
    if finite_values:
        # whole decades, with a tenth of a decade to spare so that no dot sits on the frame
        lo, hi = np.log10(min(finite_values)), np.log10(max(finite_values))
        ax.set_ylim(10 ** np.floor(lo - 0.1), 10 ** np.ceil(hi + 0.1))
    if missing:
        top = ax.get_ylim()[1]
        ax.plot(missing, [top] * len(missing), ls="none", marker="x", color="red", ms=8, clip_on=False,
                label="not finite (diverged)")
    for k in positions[:-1]:
        ax.axvline(k + 0.5, color="0.85", lw=0.8)
    ax.set_xlim(-0.5, len(plan.tests) - 0.5)
    ax.set_xticks(positions)
    ax.set_xticklabels([f"test {i}" for i in range(1, len(plan.tests) + 1)])
    ax.set_xlabel("setpoint test")
    ax.set_ylabel("worst position RMSE, 2nd half [rad or m]")
    ax.grid(alpha=0.3, axis="y", which="major")
    ax.set_title("Controllers compared: tracking after the initial transient")
    fig.legend(loc="outside right upper", fontsize=8, frameon=False)
    return fig


def write_figures(results, plan: Plan, out_dir: Path, per_run_variants=("hinf", "flatness", "hinf-printed"),
                  figure_format: str = "png"):
    fig_dir = ensure_writable_dir(out_dir / "figures")
    written = []
    for variant in plan.variants:
        vdir = ensure_writable_dir(fig_dir / variant)
        fig, axes = plt.subplots(2, 4, figsize=(14, 5.5))
        for ax, (i, test) in zip(axes.ravel(), enumerate(plan.tests, start=1)):
            r = _lookup(results, variant, test)
            if not r:
                continue
            t, V = np.asarray(r["series"]["t"]), np.asarray(r["series"]["V"])
            ax.plot(t, V, "b", lw=1)
            ax.set_yscale("symlog", linthresh=1e-8)
            ax.set_title(f"Lyapunov function, setpoint test {i}", fontsize=9)
            ax.set_xlabel("time t [s]", fontsize=8)
            ax.set_ylabel("V = 1/2 e^T P e (dimensionless)", fontsize=8)
            ax.grid(alpha=0.3)
            if variant in per_run_variants:
                written += plot_result(series_to_result(r), ensure_writable_dir(vdir / test),
                                       label=f"{controller_title(variant)}, setpoint test {i}",
                                       figure_format=figure_format)
        fig.suptitle(f"{controller_title(variant)}: Lyapunov functions (cf. the paper's Figs. 19-20, 37-38)")
        fig.tight_layout()
        path = atomic_savefig(fig, vdir / f"lyapunov_all_tests.{figure_format}", dpi=90)
        plt.close(fig)
        written.append(path)
    fig = comparison_figure(results, plan)
    path = atomic_savefig(fig, fig_dir / f"comparison_rmse_second_half.{figure_format}", dpi=90)
    plt.close(fig)
    written.append(path)
    return written


def _check_outputs(out, doc, plan: Plan, figures: bool, figure_format: str) -> None:
    """Every path run_reproduce writes, checked before the first run (nothing is created)."""
    from scara_drake.base.io import check_output_dir, check_output_file

    if out is not None:
        check_output_dir(out)
        for sub in ("tables", "figures", "cache"):
            check_output_dir(Path(out) / sub, f"{sub} directory")
        for fname, variant, *_ in PAPER_TABLES.values():
            if variant in plan.variants:
                check_output_file(Path(out) / "tables" / fname.replace("paper_", ""))
        if figures:
            check_output_file(Path(out) / "figures" / f"comparison_rmse_second_half.{figure_format}")
    if doc is not None or out is not None:
        check_output_file(Path(doc) if doc else Path(out) / "REPRODUCTION.md", "--doc file")


def read_bench(path=None, doc=None) -> dict | None:
    """The results of ``scara-drake bench`` (its JSON) at ``path``, else bench.json beside
    ``doc`` when it exists, else None (the computational claim is then not measured)."""
    import json

    from scara_drake.base.errors import ConfigError

    if path is None:
        if doc is None or not (Path(doc).parent / "bench.json").is_file():
            return None
        path = Path(doc).parent / "bench.json"
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ConfigError(f"--bench {str(path)!r}: not a readable JSON file of scara-drake bench ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("per_sample"), dict):
        raise ConfigError(f"--bench {str(path)!r}: not the JSON of scara-drake bench (no 'per_sample' section)")
    return data


def run_reproduce(out, quick: bool = False, jobs: int = 1, scheduler=None, variants=None, use_cache=True,
                  reference_dir=None, doc=None, progress=print, figures: bool = True, base: Scenario | None = None,
                  bar: bool | None = None, figure_format: str = "png", studies: bool | None = None, bench=None):
    """Everything ``scara-drake reproduce`` does; returns a summary dictionary.

    ``out=None`` writes into a temporary folder (the benchmark's use); ``progress=None``
    prints nothing; ``bar`` as in :func:`~scara_drake.studies.executor.run_all`; ``studies`` as in
    :func:`make_plan`; ``bench``: the JSON of ``scara-drake bench`` for the computational claim
    (default: bench.json beside the document, when there is one). The output paths and one
    scenario per controller (built in this process) are checked before any run."""
    from scara_drake.robot.model import ScaraModel
    from scara_drake.sim.plots import FIGURE_FORMATS
    from scara_drake.studies.claims import paper_claims, project_claims
    from scara_drake.studies.comparison import comparison_table, plot_rho_sweep, rho_sweep
    from scara_drake.studies.experiments import preflight

    if figure_format not in FIGURE_FORMATS:
        raise ConfigError(f"figure format {figure_format!r}: choose one of {', '.join(FIGURE_FORMATS)}")
    plan = make_plan(quick=quick, variants=variants, base=base, studies=studies)
    reference_dir = tables_dir(reference_dir)  # a missing folder fails before the runs, not after
    _check_outputs(out, doc, plan, figures, figure_format)
    if scheduler:
        from scara_drake.studies.executor import check_scheduler

        check_scheduler(scheduler)
    for variant in plan.variants:
        preflight(plan.scenario(variant, plan.tests[0]))
    if out is None:
        out = tempfile.mkdtemp(prefix="scara_reproduce_")
    out = ensure_writable_dir(out)
    bench_results = read_bench(bench, doc)
    cache = ResultCache(out / "cache") if use_cache else None
    keyed = plan.keyed()
    start = time.perf_counter()
    results = run_all([run for _, _, run in keyed], cache=cache, jobs=jobs, scheduler=scheduler, progress=progress,
                      bar=bar)
    wall = time.perf_counter() - start
    sections = {"tables": [], "compare": [], "rho": [], "initial": [], "tradeoff": [], "underactuated": []}
    for (section, key, _), result in zip(keyed, results):
        sections[section].append(result if key is None else (key, result))
    tables = sections["tables"]
    with results_folder(out, REPRODUCE_OUTPUTS):  # tables, figures and the document replace the old ones whole
        markdown, printed, extra = write_tables(tables, plan, out, reference_dir)
        agreed = agreement(tables, plan, reference_dir)
        paths = write_figures(tables, plan, out, figure_format=figure_format) if figures else []
        comparison = comparison_rows(tables, plan)
        model = ScaraModel()
        studies_out = {}
        if plan.studies:
            studies_out["compare"] = comparison_table(sections["compare"])
            studies_out["rho"] = rho_sweep(sections["rho"], model)
            from scara_drake.studies import tradeoff

            studies_out["tradeoff"] = tradeoff.fronts(sections["tradeoff"])
            studies_out["tradeoff_verdict"] = tradeoff.verdict(studies_out["tradeoff"])
            if figures and studies_out["tradeoff"]:
                paths.append(tradeoff.plot(studies_out["tradeoff"], ensure_writable_dir(out / "figures") / "tradeoff",
                                           figure_format))
            if figures and studies_out["rho"]:
                paths.append(plot_rho_sweep(studies_out["rho"], ensure_writable_dir(out / "figures") / "rho_sweep",
                                            figure_format))
        attenuation = None
        if plan.studies:
            from scara_drake.studies.hinf_norms import check

            # the same points with --quick: the verdict must not depend on it
            attenuation = {v: check(plan.base, v, points=ATTENUATION_POINTS, sine=False) for v in CLAIM_VARIANTS}
        claims = paper_claims(lambda v, t, m2=0.0: _lookup(tables, v, t, m2), plan.tests, plan.m2_changes, M2_TEST,
                              compare=studies_out.get("compare"), rho_rows=studies_out.get("rho"),
                              noise_std=plan.noise_std, effort_limits=model.params.effort_limit,
                              initial=sections["initial"], attenuation=attenuation, Ts=plan.base.Ts,
                              underactuated=sections["underactuated"], bench=bench_results)
        project = project_claims(lambda v, t, m2=0.0: _lookup(tables, v, t, m2), plan.tests, plan.m2_changes, M2_TEST,
                                 compare=studies_out.get("compare"), rho_rows=studies_out.get("rho"),
                                 tradeoff=studies_out.get("tradeoff_verdict"))
        doc_path = Path(doc) if doc else out / "REPRODUCTION.md"
        atomic_write_text(doc_path, render(plan, markdown, printed, extra, comparison, out, doc_path.parent, wall,
                                           quick, reference_dir.is_dir(), figure_format=figure_format,
                                           claims=(claims, project), agreement=agreed,
                                           studies=studies_out, model=model))
    return {"out": out, "doc": doc_path, "runs": len(results), "wall_s": wall, "figures": len(paths),
            "tables": sorted(markdown), "comparison": comparison, "claims": claims, "project_claims": project,
            "studies": studies_out}
