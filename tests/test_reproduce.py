"""scara-drake reproduce, quick path (issue #5, item 5): every table's shape, units and sanity,
the cache and resuming."""

import csv
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scara_drake.sim.scenario import RobotConfig, Scenario
from scara_drake.studies.experiments import Run
from scara_drake.studies.paper_tables import PAPER_TABLES

VARIANTS = ["hinf", "hinf-nominal", "flatness", "hinf-printed", "computed-torque", "lqr"]  # the claims' runs


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    proc = subprocess.run([sys.executable, "-m", "scara_drake", "reproduce", "--out", str(out), "--quick",
                           "--jobs", "2", "--variants", ",".join(VARIANTS), "--studies",
                           "--bench", str(Path(__file__).resolve().parents[1] / "docs" / "bench.json")],
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out, proc


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_every_table_has_its_shape_units_and_sane_values(quick):
    out, _ = quick
    for fname, variant, kind, _, _ in PAPER_TABLES.values():
        if variant not in VARIANTS:
            continue
        rows = _rows(out / "tables" / fname.replace("paper_", ""))
        labels = sorted({r[next(iter(r))] for r in rows}, key=float)
        columns = sorted({r["column"] for r in rows})
        if kind == "rmse_m2":
            assert labels == ["0", "30", "60"]  # --quick: three m2 changes
        else:
            assert labels == [str(i) for i in range(1, 9)]
        expected = [f"u{i}" for i in range(1, 5)] if kind == "energy_share_percent" else [f"x{i}" for i in range(1, 9)]
        assert columns == expected
        ours = np.array([float(r["ours"]) for r in rows])
        assert np.all(np.isfinite(ours)) and np.all(ours >= 0)
        # the printed value is beside ours, in the same unit, with the ratio
        paper = [r for r in rows if r["paper"]]
        if paper:
            for r in paper:
                assert float(r["ratio_ours_over_paper"]) == pytest.approx(float(r["ours"]) / float(r["paper"]),
                                                                          rel=1e-3)
        if kind == "energy_share_percent":
            for label in labels:
                total = sum(float(r["ours"]) for r in rows if r[next(iter(r))] == label)
                assert total == pytest.approx(100.0, abs=1e-3)  # 4 values printed to 6 significant digits
        if kind == "convergence_time_s":
            assert ours.max() <= 3.0  # a quick run lasts 3 s
    # units: RMSE is printed x 1e-3. Under the printed law the quill rests on its lower stop,
    # 0.05-0.18 m below the references: its RMSE must read 50-200 (measured median 119)
    printed = out / "tables" / "printed_law_table01_hinf_rmse_nominal.csv"
    quill = [float(r["ours"]) for r in _rows(printed) if r["column"] == "x5"]
    assert 50 < np.median(quill) < 200
    # the m2 tables come with their 2nd-half reading (issue #11)
    assert len(_rows(out / "tables" / "table02_hinf_rmse_m2_change_second_half.csv")) == 3 * 8


@pytest.mark.slow
def test_markdown_and_document(quick):
    out, proc = quick
    text = (out / "REPRODUCTION.md").read_text()
    assert "Table I:" in text and "Why our numbers differ" in text
    # the claims table leads, every claim with a verdict; the printed law has its own section
    claims = text[text.index("## The paper's claims, measured"):text.index("## Setup")]
    paper = claims[:claims.index("This project's claims")]
    rows = [line for line in paper.splitlines() if line.startswith("| ") and '"' in line]
    assert len(rows) == 10 and "not measured" not in claims  # the paper's ten claims, each quoted
    # it opens with the agreement summary: one line per printed table, each with a verdict
    summary = text[text.index("## Agreement with the printed tables"):text.index("## The paper's claims, measured")]
    lines = [line for line in summary.splitlines() if line.startswith("* **Table ")]
    assert len(lines) == 10 and all("**agree" in line or "**disagree" in line for line in lines)
    assert text.index("## Agreement with the printed tables") < text.index("## The paper's claims, measured")
    assert all(line.count("**yes**") + line.count("**no**") == 2 for line in rows)  # judged twice
    assert "## The printed law" in text and "### Tuning" in text and "rho = 32.34" in text
    assert "## What the H-infinity term buys: the rho sweep" in text
    assert "## Robustness at equal bandwidth" in text
    assert (out / "figures" / "rho_sweep.png").stat().st_size > 10_000
    assert "T1, T2, T3, T4, T5" in proc.stdout
    md = (out / "tables" / "table01_hinf_rmse_nominal.md").read_text()
    assert md.count("\n| ") == 9  # header + 8 tests
    assert (out / "figures" / "comparison_rmse_second_half.png").stat().st_size > 10_000
    assert (out / "figures" / "hinf" / "lyapunov_all_tests.png").is_file()
    assert (out / "figures" / "hinf" / "setpoint1" / "states_x1_x3_x5_x7.png").is_file()


@pytest.mark.slow
def test_rerun_uses_the_cache_and_progress_lines(quick):
    out, proc = quick
    total = int(re.search(r"0/(\d+) runs already in the cache, (\d+) to run", proc.stdout).group(1))
    # 10 table runs per controller, 16 comparison runs, 6 rho x 3 robots, 2 x 8 x 3 random starts,
    # the trade-off's 13 points x 5 cases + 13 noise-free twins (identical scenarios run once),
    # 2 x 8 runs without the wrist motor (the fewer-inputs claim)
    studies = 16 + 18 + 48 + 78 + 16
    assert 10 * len(VARIANTS) + studies - 6 <= total <= 10 * len(VARIANTS) + studies
    assert proc.stdout.count("] ") == total  # one progress line per finished run
    again = subprocess.run([sys.executable, "-m", "scara_drake", "reproduce", "--out", str(out), "--quick",
                            "--jobs", "2", "--variants", ",".join(VARIANTS), "--no-figures", "--studies"],
                           capture_output=True, text=True, timeout=600)
    assert again.returncode == 0
    assert f"{total}/{total} runs already in the cache, 0 to run" in again.stdout


def test_interrupted_sweep_resumes(tmp_path):
    """A cache entry is written as soon as a run finishes; a damaged or half-written entry
    is recomputed, not trusted."""
    from scara_drake.studies.cache import ResultCache
    from scara_drake.studies.executor import run_all

    cache = ResultCache(tmp_path / "cache")
    specs = [Run.of(Scenario(reference=r, duration_s=0.2)) for r in ("setpoint1", "setpoint2")]
    run_all(specs[:1], cache=cache)  # "interrupted" after the first run
    (tmp_path / "cache" / f"{specs[1].key()}.npz").write_bytes(b"half a file")  # a torn write without its .json
    lines = []
    results = run_all(specs, cache=cache, progress=lines.append)
    assert lines[0] == "1/2 runs already in the cache, 1 to run"
    assert len(results) == 2 and results[1]["spec"]["reference"] == "setpoint2"
    assert specs[1].key() in cache


def test_bad_input(tmp_path, cli):
    proc = cli("reproduce", "--out", tmp_path, "--variants", "hinf,nope")
    assert proc.code == 2 and "unknown controller(s) nope; choose from hinf" in proc.err


def test_cache_key_follows_the_configuration_and_the_result_code():
    base = Scenario(reference="setpoint1")
    a = Run.of(base)
    assert a.key() == Run.of(Scenario(reference="setpoint1")).key()
    assert a.key() != Run.of(base.replace(noise_std=2e-5)).key()
    assert a.key() != Run.of(base.replace(robot=RobotConfig(scale={"m2": 1.1}))).key()
    assert a.key() != Run.of(base.replace(controller="flatness")).key()
    assert a.key() != Run.of(base, decimate=2).key()
    assert a.key() == Run.of(base, label="another label").key()  # the label only names the run


def test_a_source_change_during_a_sweep_does_not_lose_results(tmp_path, monkeypatch):
    """Keys hash the source; editing it while a sweep runs must not orphan finished runs
    (it did once: KeyError at the end of a 40-run Monte Carlo)."""
    import itertools

    from scara_drake.studies import experiments
    from scara_drake.studies.cache import ResultCache
    from scara_drake.studies.executor import run_all

    counter = itertools.count()
    monkeypatch.setattr(experiments, "code_fingerprint", lambda: f"edit{next(counter)}")
    specs = [Run.of(Scenario(reference=r, duration_s=0.1)) for r in ("setpoint1", "setpoint2")]
    results = run_all(specs, cache=ResultCache(tmp_path))
    assert [r["spec"]["reference"] for r in results] == ["setpoint1", "setpoint2"]


#: modules a run imports whose code decides no number of it (so no cached run goes stale when
#: they change): errors, process set-up, file writing, number parsing and YAML shapes, the
#: kernels' provider (the same machine code either way), the LCM link, the figures
NOT_RESULT_CODE = {"base/errors.py", "base/interrupts.py", "base/io.py", "base/jit.py", "base/numbers.py",
                   "base/release.py", "base/yamlshape.py", "kernels/compiled.py", "sim/lcm_interface.py",
                   "sim/lcmtypes/__init__.py", "sim/plots.py", "sim/replay.py"}


def test_the_cache_key_hashes_every_module_a_run_imports():
    """The result code of the cache key (experiments._RESULT_CODE) covers every module that
    simulate() imports, at any depth (the import graph of tests/test_layers.py), but those of
    NOT_RESULT_CODE, and every controller and estimator (the registry loads them from strings).
    Before, sim/loop_reference.py (the loop's reference and initial state) was not hashed."""
    import fnmatch

    from test_layers import PACKAGE_DIR, import_graph, package_modules

    from scara_drake.studies import experiments

    edges, modules = import_graph(), package_modules()
    seen, todo = set(), ["sim.simulate"]
    while todo:
        name = todo.pop()
        if name not in seen:
            seen.add(name)
            todo += [b for a, b in edges if a == name]
    files = {modules[name].relative_to(PACKAGE_DIR).as_posix() for name in seen}
    files |= {p.relative_to(PACKAGE_DIR).as_posix() for layer in ("control", "estimation")
              for p in (PACKAGE_DIR / layer).glob("*.py")}
    hashed = {f for f in files if any(fnmatch.fnmatch(f, pattern) for pattern in experiments._RESULT_CODE)}
    assert files - NOT_RESULT_CODE == hashed, sorted(files - NOT_RESULT_CODE - hashed)
    assert "sim/loop_reference.py" in hashed
