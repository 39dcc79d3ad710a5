"""The fast control step is the reference one, to stated tolerances (issue #6, item 3).

Speed itself is measured by ``scara-drake bench``, not asserted here: these tests check
that the fast path computes the same thing, and that the bench produces its figures.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from scara_drake import ScaraModel
from scara_drake.app.cli import COMMANDS
from scara_drake.control.hinf_controller import NonlinearHinfController
from scara_drake.control.riccati import HinfRiccatiSolver, hinf_gain, solve_hinf_riccati
from scara_drake.kernels.compiled import kernels
from scara_drake.perf.bench import (
    BOTH_ROW,
    CONTROLLER_ROW,
    FILTER_ROW,
    LOOPS,
    best_of_rounds,
    format_table,
    recorded_trajectory,
)
from scara_drake.sim.simulate import simulate


def test_fast_riccati_step_equals_the_reference_along_a_real_run():
    """Along a recorded setpoint5 run (x_hat, u_ref: where it linearizes) the warm-started, certified Newton
    step on the default controller's Riccati problem (the scheduled design: B = E, R = I, the
    tuned Q and rho) gives the gain of scipy's validated solution to 5e-7 relative (measured),
    bound 5e-6; every step took the fast path."""
    model = ScaraModel()
    c = NonlinearHinfController(model)
    solver = HinfRiccatiSolver(c.Q, c.R, c.rho, L=c.L, input_factor=c.solver.input_factor)
    x_hat, u_prev = recorded_trajectory(duration=1.0)
    P = None
    worst = 0.0
    for k, (x, u) in enumerate(zip(x_hat, u_prev)):
        A, B = c.linearized(x, u)
        P = solver.solve(A, B, P)
        if k % 20 == 0:
            P_ref = solve_hinf_riccati(A, B, c.Q, c.R, c.rho, c.L, input_factor=c.solver.input_factor)
            K_ref = hinf_gain(B, solver.R, P_ref)
            worst = max(worst, np.abs(solver.gain(B, P) - K_ref).max() / np.abs(K_ref).max())
    assert worst < 5e-6
    assert solver.stats["fallback"] == 1  # only the first solve, which has no warm start


def test_closed_loop_is_unchanged_by_the_fast_path():
    """setpoint3, 3 s: the fast path against scipy's solver at every step. Measured: states
    within 9e-7, torques within 5e-6 N m (of 27); bounds 1e-5 and 1e-4."""
    fast = simulate("setpoint3", duration_s=3.0, noise_std=1e-5)
    slow = simulate("setpoint3", duration_s=3.0, noise_std=1e-5, controller_options={"warm_start": False})
    assert np.abs(fast.x - slow.x).max() < 1e-5
    assert np.abs(fast.u - slow.u).max() < 1e-4


def test_bench_quick_reports_figures_and_ratios_of_the_same_run(tmp_path, cli_process):
    out = tmp_path / "bench.json"
    proc = cli_process("bench", "--quick", "--json", out)
    assert proc.code == 0, proc.err
    results = json.loads(out.read_text())
    update = results["controller_update"]
    fast = update["fast: analytic Jacobian + warm Newton-Kleinman + certificate"]
    naive = update["naive Drake: FirstOrderTaylorApproximation + scipy CARE"]
    assert fast["n"] >= 400 and fast["median_us"] > 0
    assert results["ratios"]["speedup_vs_naive"] == pytest.approx(naive["median_us"] / fast["median_us"])
    assert results["closed_loop"]["H-inf + KF"]["realtime_factor"] > 0
    plant = results["closed_loop"]["plant alone (recorded torques)"]["realtime_factor"]
    assert results["ratios"]["loop_over_plant"] == pytest.approx(
        results["closed_loop"]["H-inf + KF"]["realtime_factor"] / plant)
    per_sample = results["per_sample"]
    kf, ctrl = per_sample[FILTER_ROW], per_sample[CONTROLLER_ROW]
    assert per_sample[BOTH_ROW]["median_us"] == pytest.approx(
        kf["median_us"] + ctrl["median_us"])
    assert kf["n"] == ctrl["n"] == 1000  # --quick: a 1 s recorded run
    assert results["machine"]["blas_threads"]["OPENBLAS_NUM_THREADS"] is not None  # the CLI pinned it
    assert set(results["targets_met"]) == set(results["targets"])
    memory, startup = results["memory"], results["startup"]
    assert memory["figures"] >= 1 and memory["peak_mib"] > 0  # a real 120 s simulate with its figures
    met, target = results["targets_met"]["simulate_peak_mib"], results["targets"]["simulate_peak_mib"]
    assert met == (memory["peak_mib"] <= target)
    assert len(startup) == len(COMMANDS) + 1 and all(row["wall_s"] > 0 for row in startup.values())
    assert results["machine"]["kernels"] == kernels().origin
    assert results["machine"]["cpu"] and results["machine"]["cores"] >= 1
    breakdown = results["loop_breakdown"]
    assert set(breakdown["loops"]) == {name for name, _ in LOOPS}
    for name, row in breakdown["loops"].items():  # the parts of one run add up to its total
        assert sum(row["us_per_sample"].values()) == pytest.approx(row["total_us_per_sample"])
        assert row["leaf_systems"] == (19 if name == "H-inf + KF" else 17)  # + the shaped start's 2
    # the plant alone: plant, SceneGraph, sensor, effort limits, 5 stops; torque source, hold
    assert breakdown["plant_alone_leaf_systems"] == 11
    assert proc.out.startswith(f"machine: {results['machine']['cpu']}, ")
    assert "where a 1 ms sample goes" in proc.out and "each idle leaf system adds" in proc.out
    assert "targets:" in proc.out and "x fast" in proc.out
    assert format_table(results).splitlines()[0] == proc.out.splitlines()[0]


def test_best_of_rounds_keeps_each_rows_fastest_round_and_lists_every_round():
    slow = {"a": {"median_us": 2.0, "p99_us": 9.0, "n": 5}, "b": {"median_us": 1.0, "p99_us": 1.5, "n": 5},
            "c": {"skipped": "not installed"}}
    fast = {"a": {"median_us": 1.0, "p99_us": 3.0, "n": 5}, "b": {"median_us": 4.0, "p99_us": 5.0, "n": 5},
            "c": {"skipped": "not installed"}}
    best = best_of_rounds([slow, fast])
    assert best["a"] == {"median_us": 1.0, "p99_us": 3.0, "n": 5, "round_medians_us": [2.0, 1.0]}
    assert best["b"] == {"median_us": 1.0, "p99_us": 1.5, "n": 5, "round_medians_us": [1.0, 4.0]}
    assert best["c"] == {"skipped": "not installed"}
    assert "round_medians_us" not in slow["a"]  # the rounds' rows are not modified


def test_a_simulation_without_figures_imports_no_optimizer_and_no_matplotlib(tmp_path):
    """Memory (issue #13): scipy.optimize (~25 MiB, only a re-tuning needs it) and matplotlib
    (~12 MiB, only figures) stay out of a run that draws nothing, and come when they are used."""
    code = (
        "import sys\n"
        "from scara_drake.sim.simulate import simulate\n"
        "r = simulate('setpoint3', duration_s=0.01, figures=False)\n"
        "print(sorted(m for m in ('scipy.optimize', 'matplotlib') if m in sys.modules))\n"
        "r.save(sys.argv[1], figures=True)\n"
        "print('matplotlib' in sys.modules)\n"
    )
    done = subprocess.run([sys.executable, "-c", code, tmp_path], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[:2] == ["[]", "True"]
    assert list(tmp_path.glob("*.png"))


def test_a_run_on_the_compiled_kernels_imports_no_scipy(tmp_path):
    """Memory: a default run (the H-inf controller's cold Riccati solve by the sign function,
    the filter's kernel without BLAS calls, the shaped start in closed form) loads no
    scipy.linalg (26 MiB: the 120 s simulate with figures 245 -> 232 MiB). On the JIT kernels
    numba itself imports it (its BLAS), so the check is for the compiled ones."""
    from scara_drake.kernels import compiled

    if compiled.load(quiet=True) is None:
        pytest.skip("no compiled kernels here (no C compiler): numba loads scipy itself")
    code = (
        "import sys\n"
        "from scara_drake.sim.simulate import simulate\n"
        "simulate('setpoint3', duration_s=0.05, figures=False)\n"
        "print('scipy.linalg' in sys.modules)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"


def test_blas_is_pinned_to_one_thread_unless_the_user_chose(monkeypatch):
    from scara_drake.base import threads

    for name in threads.THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # the user's choice is kept
    threads.pin_blas_threads()
    seen = threads.blas_threads()
    assert seen["OPENBLAS_NUM_THREADS"] == seen["MKL_NUM_THREADS"] == "1"
    assert seen["OMP_NUM_THREADS"] == "3"
