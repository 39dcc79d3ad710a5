"""scara-drake montecarlo and the executor interface (issue #7, items 4-5)."""

import json
import os

import numpy as np
import pytest

from scara_drake.studies.montecarlo import MASS_RANGE, draw_robot, summarize


def test_draws_are_seeded_per_run_and_in_range():
    a, b = draw_robot(3, 7), draw_robot(3, 7)
    assert a == b and draw_robot(3, 8) != a and draw_robot(4, 7) != a
    draws = [draw_robot(0, i) for i in range(200)]
    masses = np.array([[d[f"m{k}"] for k in range(1, 5)] for d in draws])
    assert masses.min() >= MASS_RANGE[0] and masses.max() <= MASS_RANGE[1]
    assert masses.max() - masses.min() > 1.0  # the whole range is used
    assert all(0.0 <= d["payload"] <= 2.0 for d in draws)


def test_summary_counts_runs_within_the_bound():
    results = [{"spec": {"seed": i, "scale": {}, "payload_kg": 0.0}, "metrics": {
        "rmse_second_half": {"x1": v, "x3": 0.0, "x5": 0.0, "x7": 0.0}, "finite": True, "counters": {}}}
        for i, v in enumerate([1e-4, 5e-3, 2e-2, 0.3])]
    s = summarize(results, bound=1e-2)
    assert s["fraction_within_bound"] == 0.5
    assert [w["seed"] for w in s["worst_cases"][:2]] == [3, 2]


def test_montecarlo_cli_is_resumable(tmp_path, cli_process):
    args = ["montecarlo", "--runs", "3", "--jobs", "2", "--duration", "1.0", "--out", tmp_path]
    first = cli_process(*args)
    assert first.code == 0, first.err[-2000:]
    assert "[3/3] hinf/setpoint3/robot" in first.out and "ETA" in first.out  # a progress line per finished run
    summary = json.loads((tmp_path / "montecarlo.json").read_text())
    assert summary["runs"] == 3 and 0.0 <= summary["fraction_within_bound"] <= 1.0
    assert (tmp_path / "montecarlo.md").read_text().startswith("# Monte Carlo")
    assert "](montecarlo.png)" in (tmp_path / "montecarlo.md").read_text()
    assert (tmp_path / "montecarlo.png").read_bytes().startswith(b"\x89PNG")  # tests/test_figures.py reads it
    again = cli_process(*args[:2], 5, *args[3:])
    assert again.code == 0
    assert "3/5 runs already in the cache, 2 to run" in again.out  # the first three are reused
    assert json.loads((tmp_path / "montecarlo.json").read_text())["runs"] == 5


@pytest.mark.dask
def test_dask_cluster_gives_the_same_results_as_local_processes():
    try:
        from dask.distributed import LocalCluster
    except ImportError:
        if os.environ.get("CI"):
            pytest.fail("dask[distributed] is a dev dependency: CI must have it")
        pytest.skip("dask[distributed] not installed (pip install 'scara_drake[dask]')")
    from scara_drake.sim.scenario import Scenario
    from scara_drake.studies.executor import run_all
    from scara_drake.studies.experiments import Run

    specs = [Run.of(Scenario(reference=r, duration_s=0.3)) for r in ("setpoint1", "setpoint2")]
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        remote = run_all(specs, scheduler=cluster.scheduler_address)
    local = run_all(specs, jobs=1)
    for a, b in zip(remote, local):
        assert a["metrics"]["rmse"] == b["metrics"]["rmse"]  # bit-identical: seeded and deterministic
        np.testing.assert_array_equal(a["series"]["u"], b["series"]["u"])


@pytest.mark.dask
def test_bad_scheduler_address_is_a_clear_error(tmp_path, cli_process):
    pytest.importorskip("dask.distributed")
    proc = cli_process("montecarlo", "--runs", "1", "--out", tmp_path, "--scheduler", "tcp://127.0.0.1:1",
                       "--duration", "0.2", timeout=120)
    assert proc.code == 2, proc.err[-1000:]
    assert "scheduler" in proc.err and "Traceback" not in proc.err
