"""Benchmarks (issue #6): every figure and every ratio is measured in the same run.

``scara-drake bench [--json FILE] [--quick]`` prints, after the machine (CPU, cores: the speed
figures are absolute, so compare runs on the same CPU), these tables, issue #13's targets beside:

1. the controller update (Jacobian + Riccati + gain) along a recorded closed-loop
   trajectory: the project's warm Newton-Kleinman path against the reference path (same
   analytic Jacobian, scipy's Riccati solver, full validation), the naive Drake path
   (``FirstOrderTaylorApproximation`` + ``scipy.linalg.solve_continuous_are``), Drake autodiff
   for the Jacobian alone, and python-control/slycot ``care`` when installed;
2. per sample, the numba kernels the LeafSystems call: the filter, the controller, both;
3. closed-loop speed: simulated seconds per wall second of 10 s runs at 1 kHz, beside the
   plant alone (the station driven by recorded torques) measured in the same run, and where a
   sample of each loop goes (:mod:`scara_drake.perf.loop_profile`: each Python callback, the kernels,
   Drake's rest) with what one idle leaf system costs per sample;
4. sweep scaling: wall time of ``reproduce --quick`` with 1 and 2 workers;
5. start-up and memory: ``--help`` of the CLI and of every subcommand (fresh processes), and
   the peak memory of a 120 s ``simulate`` with figures.

The CLI pins BLAS to one thread before numpy loads (:mod:`scara_drake.base.threads`); the JSON
records the variables as the run saw them.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from scara_drake.base.state import drake_from_paper
from scara_drake.base.threads import blas_threads

TARGETS = {"update_median_us": 30.0, "update_p99_us": 100.0, "kf_plus_controller_median_us": 40.0,
           "loop_realtime_factor": 10.0, "other_loops_realtime_factor": 15.0, "loop_over_plant": 0.4,
           "speedup_vs_naive": 15.0, "help_s": 0.25, "simulate_peak_mib": 300.0}


def _timed(fn, items, repeat=1):
    times = []
    out = None
    for item in items:
        for _ in range(repeat):
            t0 = time.perf_counter()
            out = fn(*item)
            times.append(time.perf_counter() - t0)
    t = np.array(times) * 1e6
    return {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)),
            "mean_us": float(t.mean()), "n": int(t.size)}, out


def recorded_trajectory(duration: float = 2.5, reference: str = "setpoint5"):
    """(x_hat, u_op) pairs of a real closed-loop run of the default controller: the states and
    the torques it linearizes at (u_ref, the reference's torque on the nominal model: ERRATA E27)."""
    from scara_drake.robot.model import ScaraModel
    from scara_drake.robot.reference import resolve
    from scara_drake.sim.simulate import simulate

    r = simulate(reference, duration_s=duration, noise_std=1e-5, figures=False)
    q_d, v_d, a_d = resolve(reference).evaluate(r.t)
    return r.x_hat, ScaraModel().inverse_dynamics(q_d, v_d, a_d)


def best_of_rounds(rounds: list[dict]) -> dict:
    """Per row, the round with the lowest median (as timeit: this VM's slow phases only ever add
    time, and one can double a row measured while it lasts), with every round's median beside."""
    best = {}
    for name in rounds[0]:
        timed = [r[name] for r in rounds if "median_us" in r[name]]
        if not timed:
            best[name] = rounds[0][name]
            continue
        best[name] = dict(min(timed, key=lambda row: row["median_us"]),
                          round_medians_us=[row["median_us"] for row in timed])
    return best


def bench_controller_update(n_updates: int = 2000, naive_updates: int = 300, rounds: int = 3):
    """The update's paths along a recorded run, each timed ``rounds`` times in turn (the
    round with the lowest median is kept: :func:`best_of_rounds`); returns (rows, the fast
    path's worst relative gain error against the reference path)."""
    import scipy.linalg as sla
    from pydrake.systems.framework import OutputPortSelection
    from pydrake.systems.primitives import FirstOrderTaylorApproximation

    from scara_drake.base.state import drake_from_paper, paper_matrix_from_drake
    from scara_drake.control.hinf_controller import default_hinf_weights
    from scara_drake.control.riccati import HinfRiccatiSolver, as_weight_matrix, hinf_gain, solve_hinf_riccati
    from scara_drake.robot.crosscheck import DrakeReference
    from scara_drake.robot.model import ScaraModel

    model = ScaraModel()
    Q, R, rho = default_hinf_weights(model)
    Q = as_weight_matrix(Q, 8, "Q", allow_semidefinite=True)
    x_hat, u_prev = recorded_trajectory(duration=max(n_updates, naive_updates) / 1000.0 + 0.01)
    items = list(zip(x_hat[:n_updates], u_prev[:n_updates]))
    ref = DrakeReference()
    port = ref.plant.get_actuation_input_port()

    def measure_once() -> dict:
        rows = {}
        solver = HinfRiccatiSolver(Q, R, rho)
        state = {"P": None}

        def fast(x, u):
            A, B = model.jacobians(x, u)
            state["P"] = solver.solve(A, B, state["P"])
            return solver.gain(B, state["P"])

        fast(*items[0])  # the very first solve has no warm start: not a per-step cost
        row, _ = _timed(fast, items)
        row["newton_share"] = solver.stats["newton"] / max(1, solver.stats["newton"] + solver.stats["fallback"])
        rows["fast: analytic Jacobian + warm Newton-Kleinman + certificate"] = row

        def reference(x, u):
            A, B = model.jacobians(x, u)
            return hinf_gain(B, R, solve_hinf_riccati(A, B, Q, R, rho))

        rows["reference: analytic Jacobian + scipy CARE (validated)"], _ = _timed(reference, items[:naive_updates])

        def naive(x, u):
            ref.plant.SetPositionsAndVelocities(ref.context, drake_from_paper(x))
            port.FixValue(ref.context, u)
            lin = FirstOrderTaylorApproximation(ref.plant, ref.context, input_port_index=port.get_index(),
                                                output_port_index=OutputPortSelection.kNoOutput)
            A = paper_matrix_from_drake(lin.A())
            B = paper_matrix_from_drake(lin.B(), columns=False)
            P = sla.solve_continuous_are(A, np.hstack([B, np.eye(8)]), Q,
                                         sla.block_diag(R / 2, -(rho**2) * np.eye(8)))
            return np.linalg.solve(R, B.T @ P)

        rows["naive Drake: FirstOrderTaylorApproximation + scipy CARE"], _ = _timed(naive, items[:naive_updates])
        rows["Jacobian only: analytic"], _ = _timed(lambda x, u: model.jacobians(x, u), items)
        rows["Jacobian only: Drake autodiff"], _ = _timed(ref.autodiff, items[:naive_updates])
        try:
            import control

            def slycot_care(x, u):
                A, B = model.jacobians(x, u)
                P, _, _ = control.care(A, np.hstack([B, np.eye(8)]), Q,
                                       sla.block_diag(R / 2, -(rho**2) * np.eye(8)))
                return np.linalg.solve(R, B.T @ P)

            rows["python-control/slycot care + analytic Jacobian"], _ = _timed(slycot_care, items[:naive_updates])
        except ImportError:
            rows["python-control/slycot care + analytic Jacobian"] = {"skipped": "python-control/slycot not installed"}
        except Exception as err:  # slycot refuses the indefinite weight on some versions
            rows["python-control/slycot care + analytic Jacobian"] = {"skipped": f"failed: {err}"}
        return rows

    rows = best_of_rounds([measure_once() for _ in range(rounds)])

    # accuracy of the fast path in this run
    solver2 = HinfRiccatiSolver(Q, R, rho)
    P = None
    worst = 0.0
    for k, (x, u) in enumerate(items[:n_updates]):
        A, B = model.jacobians(x, u)
        P = solver2.solve(A, B, P)
        if k % 50 == 0:
            K_ref = hinf_gain(B, R, solve_hinf_riccati(A, B, Q, R, rho))
            worst = max(worst, float(np.abs(solver2.gain(B, P) - K_ref).max() / np.abs(K_ref).max()))
    return rows, worst


def bench_per_sample(duration: float = 2.5, reference: str = "setpoint5", rounds: int = 3) -> dict:
    """What the closed loop computes per 1 ms sample, timed outside Drake along a recorded run
    of the default controller: the filter's kernel (:func:`scara_drake.kernels.hinf_filter.step`), the
    controller's update (:func:`scara_drake.kernels.laws.hinf_step`: Jacobian, warm Riccati, gain,
    feedforward, and Python in the rare periods it leaves) and both; ``rounds`` rounds, the
    best kept (:func:`best_of_rounds`)."""
    from scara_drake.robot.reference import resolve
    from scara_drake.sim.closed_loop import build_closed_loop
    from scara_drake.sim.simulate import simulate

    r = simulate(reference, duration_s=duration, noise_std=1e-5, figures=False)
    y = r.x[:, [0, 2, 4, 6]] + np.random.default_rng(0).normal(0.0, 1e-5, (len(r.t), 4))
    u_prev = np.vstack([np.zeros((1, 4)), r.u[:-1]])  # the torque applied over the last period
    _, _, a_ref = resolve(reference).evaluate(r.t)
    loop = build_closed_loop(reference, noise_std=1e-5)
    kf, ctrl = loop.estimator, loop.controller
    msize = kf._msize
    mem0 = kf.CreateDefaultContext().get_discrete_state_vector().CopyToVector()
    mem = mem0.copy()
    parts = kf.posterior_parts()
    out = np.zeros(sum(parts.values()))  # the new memory, theta_hat (9), d_hat (4), x_hat (8, [q; v])
    x_ref_qv = np.ascontiguousarray(drake_from_paper(r.x_ref))  # the result is in the paper's order
    estimates = []

    def kf_step(k):
        kf._step(kf._cfg, mem, y[k], u_prev[k], out)
        mem[:] = out[:msize]
        estimates.append(out.copy())

    cctx = ctrl.CreateDefaultContext()
    state0 = [cctx.get_discrete_state(i).get_value().copy() for i in range(3)]
    u, V, cmem = (value.copy() for value in state0)

    def ctrl_step(k):
        est = estimates[k]
        ctrl._kernel_step(est[msize + 13:msize + 21], x_ref_qv[k], a_ref[k], est[msize:msize + 9],
                          est[msize + 9:msize + 13], u, V, cmem)

    def measure_once() -> dict:  # each round from the run's start: the same states, the same work
        mem[:] = mem0
        estimates.clear()
        kf_row, _ = _timed(kf_step, [(k,) for k in range(len(r.t))])
        for value, start in zip((u, V, cmem), state0):
            value[:] = start
        ctrl_row, _ = _timed(ctrl_step, [(k,) for k in range(len(r.t))])
        return {FILTER_ROW: kf_row, CONTROLLER_ROW: ctrl_row}

    rows = best_of_rounds([measure_once() for _ in range(rounds)])
    kf_row, ctrl_row = rows[FILTER_ROW], rows[CONTROLLER_ROW]
    both = {k: kf_row[k] + ctrl_row[k] for k in ("median_us", "p99_us", "mean_us")}
    rows[BOTH_ROW] = both | {"n": kf_row["n"]}
    return rows


FILTER_ROW = "filter: hinf_filter.step (kernel)"
CONTROLLER_ROW = "controller: the H-inf update (kernel)"
BOTH_ROW = "filter + controller (kernels; sum)"


def bench_plant_alone(recorded, duration: float, reference: str = "setpoint3", idle_systems: int = 0) -> dict:
    """The limit of any closed loop here: the station (plant, joint stops, sensor) with the
    scenario's integrator, driven for ``duration`` s by the torques of ``recorded`` (a
    closed-loop SimulationResult on ``reference``) through a C++ TrajectorySource sampled by a
    ZeroOrderHold at Ts instead of the filter and the controller: the same sampling events,
    so the error-controlled integrator takes the closed loop's steps. ``idle_systems``
    unconnected C++ sources added beside it measure what a leaf system costs by being there."""
    from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource, TrajectorySource, ZeroOrderHold
    from pydrake.trajectories import PiecewisePolynomial

    from scara_drake.perf.loop_profile import leaf_systems
    from scara_drake.sim.scenario import resolve_scenario
    from scara_drake.sim.station import add_scara_station

    scenario = resolve_scenario(reference).replace(noise_std=1e-5, duration_s=duration)
    builder = DiagramBuilder()
    station = add_scara_station(builder, scenario)
    torque = builder.AddSystem(TrajectorySource(PiecewisePolynomial.ZeroOrderHold(
        np.r_[recorded.t, recorded.t[-1] + scenario.Ts], np.vstack([recorded.u, recorded.u[-1]]).T)))
    hold = builder.AddSystem(ZeroOrderHold(scenario.Ts, 4))
    builder.Connect(torque.get_output_port(), hold.get_input_port())
    builder.Connect(hold.get_output_port(), station.GetInputPort("u"))
    for _ in range(idle_systems):
        builder.AddSystem(ConstantVectorSource(np.zeros(4)))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    simulator.Initialize()
    t0 = time.perf_counter()
    simulator.AdvanceTo(duration)
    wall = time.perf_counter() - t0
    return {"simulated_s": duration, "wall_s": wall, "realtime_factor": duration / wall,
            "leaf_systems": leaf_systems(diagram)}


#: the closed loops benchmarked: row name, registry name
LOOPS = (("H-inf + KF", "hinf"), ("flatness + KF", "flatness"), ("computed torque + KF", "computed-torque"))
#: closed-loop runs per row; the row is the fastest (as timeit: noise only ever adds time)
LOOP_REPEATS = 3


def bench_closed_loop(duration: float = 10.0, repeats: int = LOOP_REPEATS):
    """The three loops on setpoint3, then the plant alone driven by the H-inf run's torques;
    each the fastest of ``repeats`` runs, the runs' walls kept beside it."""
    from scara_drake.sim.simulate import simulate

    rows, recorded = {}, None
    for name, controller in LOOPS:
        walls = []
        for _ in range(repeats):
            r = simulate("setpoint3", controller=controller, duration_s=duration, noise_std=1e-5, figures=False)
            walls.append(r.wall_time_s)
        rows[name] = {"simulated_s": duration, "wall_s": min(walls), "realtime_factor": duration / min(walls),
                      "walls_s": walls}
        if controller == "hinf":
            recorded = r  # its torques drive the plant alone (every run's are the same)
    plant = [bench_plant_alone(recorded, duration) for _ in range(repeats)]
    best = min(plant, key=lambda row: row["wall_s"])
    return {"plant alone (recorded torques)": best | {"walls_s": [row["wall_s"] for row in plant]}, **rows}


#: unconnected C++ sources added to the plant alone to measure what a leaf system costs
IDLE_SYSTEMS = 20


def bench_loop_breakdown(duration: float = 3.0, repeats: int = 2) -> dict:
    """Where a sample of each loop goes (:func:`scara_drake.perf.loop_profile.profile_loop`:
    instrumented runs of ``duration`` s of setpoint3, the fastest of ``repeats``), and what a
    leaf system costs per sample by being in the diagram: the plant alone with and without
    IDLE_SYSTEMS unconnected sources, alternated, the fastest of ``repeats`` runs each."""
    from scara_drake.perf.loop_profile import profile_loop
    from scara_drake.sim.scenario import resolve_scenario
    from scara_drake.sim.simulate import simulate

    samples = round(duration / resolve_scenario("setpoint3").Ts)
    profiles = [{name: profile_loop("setpoint3", controller, duration, noise_std=1e-5) for name, controller in LOOPS}
                for _ in range(repeats)]  # alternated, each loop's fastest run kept: a slow phase only adds
    loops = {name: min((p[name] for p in profiles), key=lambda row: row["total_us_per_sample"]) for name, _ in LOOPS}
    recorded = simulate("setpoint3", controller="hinf", duration_s=duration, noise_std=1e-5, figures=False)
    runs = {0: [], IDLE_SYSTEMS: []}
    for _ in range(repeats):
        for idle, rows in runs.items():
            rows.append(bench_plant_alone(recorded, duration, idle_systems=idle))
    best = {idle: min(rows, key=lambda row: row["wall_s"]) for idle, rows in runs.items()}
    plant_us = {idle: row["wall_s"] / samples * 1e6 for idle, row in best.items()}
    return {"loops": loops, "plant_alone_us_per_sample": plant_us[0],
            "plant_alone_leaf_systems": best[0]["leaf_systems"], "idle_systems": IDLE_SYSTEMS,
            "idle_system_us_per_sample": (plant_us[IDLE_SYSTEMS] - plant_us[0]) / IDLE_SYSTEMS}


SWEEP_VARIANTS = ("hinf", "computed-torque")


def bench_sweep():
    """``reproduce --quick`` for two controllers (20 runs of 3 s), no cache, no figures,
    with 1 and 2 worker processes."""
    from scara_drake.studies import reproduce

    rows = {}
    for jobs in (1, 2):
        t0 = time.perf_counter()
        reproduce.run_reproduce(out=None, quick=True, jobs=jobs, use_cache=False, variants=list(SWEEP_VARIANTS),
                                progress=None, figures=False)
        rows[f"{jobs} worker(s)"] = {"wall_s": time.perf_counter() - t0}
    if all("wall_s" in v for v in rows.values()):
        rows["speedup"] = rows["1 worker(s)"]["wall_s"] / rows["2 worker(s)"]["wall_s"]
    return rows


def _cli(*args) -> list:
    return [sys.executable, "-m", "scara_drake", *map(str, args)]


def bench_startup(repeats: int = 3) -> dict:
    """Wall time of ``scara-drake --help`` and of each subcommand's ``--help``, each the
    fastest of ``repeats`` fresh processes (what a user waits for at the prompt)."""
    from scara_drake.app.cli import COMMANDS

    rows = {}
    for command in ("", *(name.replace("_", "-") for name in COMMANDS)):
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            subprocess.run(_cli(*([command] if command else []), "--help"), check=True, stdout=subprocess.DEVNULL)
            walls.append(time.perf_counter() - t0)
        rows[f"scara-drake {command} --help".replace("  ", " ")] = {"wall_s": min(walls)}
    return rows


#: the run whose peak memory is measured (issue #13: <= 300 MiB)
MEMORY_RUN = ("simulate", "--scenario", "setpoint3", "--duration", "120")


#: runs the CLI and writes the process's peak resident memory (VmHWM, kB) to the file argv[1]:
#: the kernel's ru_maxrss of a child started by a large parent counts the parent's pages
#: (exec keeps the high-water mark of the vfork'ed image), so the child reports its own
_PEAK = ("import atexit, runpy, sys\n"
         "path = sys.argv.pop(1)\n"
         "def peak():\n"
         "    with open('/proc/self/status') as f:\n"
         "        kb = next(line.split()[1] for line in f if line.startswith('VmHWM:'))\n"
         "    with open(path, 'w') as f:\n"
         "        f.write(kb)\n"
         "atexit.register(peak)\n"
         "sys.argv[0] = 'scara-drake'\n"
         "runpy.run_module('scara_drake', run_name='__main__', alter_sys=True)\n")


def bench_memory() -> dict:
    """Peak resident memory (VmHWM) of ``scara-drake simulate --scenario setpoint3 --duration
    120`` with its figures, in a fresh process (the kernels as that process finds them)."""
    import tempfile

    with tempfile.TemporaryDirectory() as out:
        peak = Path(out) / "peak_kb"
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", _PEAK, str(peak), *MEMORY_RUN, "--out", out],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0 or not peak.is_file():
            raise RuntimeError(f"{' '.join(MEMORY_RUN)} failed ({proc.returncode}): {proc.stderr}")
        figures = len(list(Path(out).glob("*.png")))
        peak_mib = int(peak.read_text()) / 1024.0
    return {"command": "scara-drake " + " ".join(MEMORY_RUN), "peak_mib": peak_mib, "wall_s": wall,
            "figures": figures}


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """What the figures depend on: the CPU, its cores, Python, the BLAS threads, the kernels.
    Speed targets are absolute (x real time): compare runs of the same CPU."""
    from scara_drake.kernels.compiled import kernels

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(), "blas_threads": blas_threads(),
            "kernels": kernels().origin}


def run(quick: bool = False, progress=None) -> dict:
    """All the measurements. ``progress`` receives a line as each stage starts (with the
    elapsed time and the ETA); on a terminal a tqdm bar shows the stages too."""
    from scara_drake.base.progress import Progress

    stages = ["controller update", "per-sample kernels", "closed loop", "loop breakdown"] + (
        [] if quick else ["sweep scaling (reproduce --quick)"]) + ["start-up", "memory"]
    # rough shares of the wall time, measured on the 2-core machine: the ETA's weights
    weights = {"controller update": 1.0, "per-sample kernels": 0.5, "closed loop": 2.0, "loop breakdown": 0.5,
               "sweep scaling (reproduce --quick)": 6.0, "start-up": 0.3, "memory": 1.5}
    meter = Progress(sum(weights[s] for s in stages), desc="bench", unit="stage", lines=progress)

    def stage(name):
        meter.line(f"bench: {name} ({stages.index(name) + 1}/{len(stages)}; {meter.status()})")

    try:
        n = 400 if quick else 2000
        stage("controller update")
        update, worst = bench_controller_update(n_updates=n, naive_updates=100 if quick else 300,
                                                rounds=1 if quick else 3)
        meter.advance(weights["controller update"])
        fast = update["fast: analytic Jacobian + warm Newton-Kleinman + certificate"]
        naive = update["naive Drake: FirstOrderTaylorApproximation + scipy CARE"]
        stage("per-sample kernels")
        per_sample = bench_per_sample(duration=1.0 if quick else 2.5, rounds=1 if quick else 3)
        meter.advance(weights["per-sample kernels"])
        stage("closed loop")
        loop = bench_closed_loop(duration=2.0 if quick else 10.0, repeats=1 if quick else LOOP_REPEATS)
        meter.advance(weights["closed loop"])
        stage("loop breakdown")
        breakdown = bench_loop_breakdown(duration=1.0 if quick else 3.0, repeats=1 if quick else 2)
        meter.advance(weights["loop breakdown"])
        if quick:
            sweep = {"skipped": "not run with --quick"}
        else:
            stage("sweep scaling (reproduce --quick)")
            sweep = bench_sweep()
            meter.advance(weights["sweep scaling (reproduce --quick)"])
        stage("start-up")
        startup = bench_startup(repeats=1 if quick else 3)
        meter.advance(weights["start-up"])
        stage("memory")
        memory = bench_memory()
        meter.advance(weights["memory"])
    finally:
        meter.close()
    hinf = loop.get("H-inf + KF", {})
    plant = loop["plant alone (recorded torques)"]
    ctrl = per_sample.get(CONTROLLER_ROW, {})
    both = per_sample.get(BOTH_ROW, {})
    others = [loop[k]["realtime_factor"] for k in ("flatness + KF", "computed torque + KF")]
    results = {
        "machine": machine_info(),
        "controller_update": update,
        "per_sample": per_sample,
        "fast_path_max_relative_gain_error": worst,
        "closed_loop": loop,
        "loop_breakdown": breakdown,
        "sweep": sweep,
        "startup": startup,
        "memory": memory,
        "ratios": {
            "speedup_vs_naive": naive["median_us"] / fast["median_us"],
            "speedup_vs_reference": update["reference: analytic Jacobian + scipy CARE (validated)"]["median_us"]
            / fast["median_us"],
            "jacobian_autodiff_over_analytic": update["Jacobian only: Drake autodiff"]["median_us"]
            / update["Jacobian only: analytic"]["median_us"],
            "loop_over_plant": hinf.get("realtime_factor", 0.0) / plant["realtime_factor"],
        },
        "targets": TARGETS,
    }
    results["targets_met"] = {
        "update_median_us": ctrl.get("median_us", np.inf) <= TARGETS["update_median_us"],
        "update_p99_us": ctrl.get("p99_us", np.inf) <= TARGETS["update_p99_us"],
        "kf_plus_controller_median_us": both.get("median_us", np.inf) <= TARGETS["kf_plus_controller_median_us"],
        "loop_realtime_factor": hinf.get("realtime_factor", 0.0) >= TARGETS["loop_realtime_factor"],
        "other_loops_realtime_factor": min(others) >= TARGETS["other_loops_realtime_factor"],
        "loop_over_plant": results["ratios"]["loop_over_plant"] >= TARGETS["loop_over_plant"],
        "speedup_vs_naive": results["ratios"]["speedup_vs_naive"] >= TARGETS["speedup_vs_naive"],
        "help_s": max(row["wall_s"] for row in startup.values()) <= TARGETS["help_s"],
        "simulate_peak_mib": memory["peak_mib"] <= TARGETS["simulate_peak_mib"],
    }
    return results


def _rounds(row: dict) -> str:
    return " ".join(f"{m:.1f}" for m in row.get("round_medians_us", []))


def format_breakdown(breakdown: dict) -> list[str]:
    """The loop breakdown's table: a row per part, a column per loop."""
    from scara_drake.perf.loop_profile import ROWS

    runs = breakdown["loops"]
    lines = ["where a 1 ms sample goes, us (the fastest instrumented run of each loop; a timer adds ~0.2 us per call)",
             f"{'part':<72}" + "".join(f"{name:>22}" for name in runs)]
    for part in ROWS:
        cells = [f"{row['us_per_sample'][part]:>22.1f}" if part in row["us_per_sample"] else f"{'-':>22}"
                 for row in runs.values()]
        lines.append(f"{part:<72}" + "".join(cells))
    lines.append(f"{'total (instrumented)':<72}"
                 + "".join(f"{row['total_us_per_sample']:>22.1f}" for row in runs.values()))
    lines.append(f"{'leaf systems in the diagram':<72}"
                 + "".join(f"{row['leaf_systems']:>22d}" for row in runs.values()))
    lines.append(f"plant alone: {breakdown['plant_alone_us_per_sample']:.1f} us per sample with "
                 f"{breakdown['plant_alone_leaf_systems']} leaf systems; each idle leaf system adds "
                 f"{breakdown['idle_system_us_per_sample']:.2f} us per sample ({breakdown['idle_systems']} "
                 "unconnected sources added)")
    return lines


def format_table(results: dict) -> str:
    m = results["machine"]
    lines = [f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']} (speed figures are this CPU's)", "",
             "controller update (Jacobian + Riccati + gain), along a recorded setpoint5 run",
             f"{'path':<64}{'median us':>11}{'p99 us':>10}{'n':>7}{'x fast':>9}  rounds' medians"]
    fast = results["controller_update"]["fast: analytic Jacobian + warm Newton-Kleinman + certificate"]
    for name, row in results["controller_update"].items():
        if "skipped" in row:
            lines.append(f"{name:<64}  ({row['skipped']})")
            continue
        ratio = row["median_us"] / fast["median_us"]
        lines.append(f"{name:<64}{row['median_us']:>11.1f}{row['p99_us']:>10.1f}{row['n']:>7}{ratio:>8.1f}x"
                     f"  {_rounds(row)}")
    worst = results["fast_path_max_relative_gain_error"]
    lines.append(f"fast path: max relative gain error vs the reference path {worst:.1e}")
    lines.append("")
    lines.append("per 1 ms sample, timed outside Drake along a recorded setpoint5 run (kernels: "
                 f"{results['machine']['kernels']})")
    lines.append(f"{'step':<64}{'median us':>11}{'p99 us':>10}{'n':>7}  rounds' medians")
    for name, row in results["per_sample"].items():
        if "skipped" in row:
            lines.append(f"{name:<64}  ({row['skipped']})")
        else:
            lines.append(f"{name:<64}{row['median_us']:>11.1f}{row['p99_us']:>10.1f}{row['n']:>7}  {_rounds(row)}")
    lines.append("")
    lines.append("closed loop, setpoint3 at 1 kHz, noise 1e-5 (the fastest of the runs; every run's wall beside)")
    lines.append(f"{'loop':<30}{'simulated s':>12}{'wall s':>10}{'x real time':>13}  runs' wall s")
    for name, row in results["closed_loop"].items():
        if "skipped" in row:
            lines.append(f"{name:<30}  ({row['skipped']})")
        else:
            walls = " ".join(f"{w:.2f}" for w in row.get("walls_s", []))
            lines.append(f"{name:<30}{row['simulated_s']:>12.1f}{row['wall_s']:>10.2f}{row['realtime_factor']:>12.1f}x"
                         f"  {walls}")
    lines.append("")
    lines.extend(format_breakdown(results["loop_breakdown"]))
    lines.append("")
    sweep = results["sweep"]
    if "skipped" in sweep:
        lines.append(f"sweep scaling: {sweep['skipped']}")
    else:
        for name, row in sweep.items():
            lines.append(f"reproduce --quick ({', '.join(SWEEP_VARIANTS)}, 20 runs), {name}: {row['wall_s']:.1f} s"
                         if isinstance(row, dict) else f"reproduce --quick speedup 1 -> 2 workers: {row:.2f}x")
    lines.append("")
    slowest_help = max(results["startup"].items(), key=lambda kv: kv[1]["wall_s"])
    fastest_help = min(results["startup"].items(), key=lambda kv: kv[1]["wall_s"])
    lines.append(f"start-up: {len(results['startup'])} --help commands, {fastest_help[1]['wall_s']:.3f} s "
                 f"({fastest_help[0]}) to {slowest_help[1]['wall_s']:.3f} s ({slowest_help[0]})")
    mem = results["memory"]
    lines.append(f"memory: {mem['command']} (with its {mem['figures']} figures): peak {mem['peak_mib']:.0f} MiB, "
                 f"{mem['wall_s']:.1f} s wall")
    lines.append("")
    r, t, met = results["ratios"], results["targets"], results["targets_met"]

    def verdict(key):
        return "met" if met[key] else "NOT met"

    ctrl = results["per_sample"].get(CONTROLLER_ROW, {})
    both = results["per_sample"].get(BOTH_ROW, {})
    loops = results["closed_loop"]
    slowest = min(loops["flatness + KF"]["realtime_factor"], loops["computed torque + KF"]["realtime_factor"])
    lines.append("targets: " + "; ".join([
        f"controller update median {ctrl.get('median_us', float('nan')):.1f} us (<= {t['update_median_us']:.0f}: "
        f"{verdict('update_median_us')})",
        f"p99 {ctrl.get('p99_us', float('nan')):.1f} us (<= {t['update_p99_us']:.0f}: {verdict('update_p99_us')})",
        f"filter + controller {both.get('median_us', float('nan')):.1f} us (<= "
        f"{t['kf_plus_controller_median_us']:.0f}: {verdict('kf_plus_controller_median_us')})",
        f"H-inf loop / plant alone {r['loop_over_plant']:.2f} (>= {t['loop_over_plant']}: "
        f"{verdict('loop_over_plant')})",
        f"flatness and computed-torque loops {slowest:.1f}x "
        f"(>= {t['other_loops_realtime_factor']:.0f}: {verdict('other_loops_realtime_factor')})",
        f"{r['speedup_vs_naive']:.1f}x the naive path (>= {t['speedup_vs_naive']:.0f}: "
        f"{'met' if met['speedup_vs_naive'] else 'NOT met'})",
        f"H-inf loop {results['closed_loop'].get('H-inf + KF', {}).get('realtime_factor', 0):.1f}x real time "
        f"(>= {t['loop_realtime_factor']:.0f}: {'met' if met['loop_realtime_factor'] else 'NOT met'})",
        f"slowest --help {slowest_help[1]['wall_s']:.3f} s (<= {t['help_s']}: {verdict('help_s')})",
        f"120 s simulate peak {mem['peak_mib']:.0f} MiB (<= {t['simulate_peak_mib']:.0f}: "
        f"{verdict('simulate_peak_mib')})"]))
    return "\n".join(lines)


def write_json(results: dict, path) -> None:
    from scara_drake.base.io import atomic_write_json

    atomic_write_json(path, json.loads(json.dumps(results, default=float)))
