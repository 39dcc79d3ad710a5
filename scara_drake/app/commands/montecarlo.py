"""``scara-drake montecarlo``: tracking of a perturbed real robot, many runs."""

from scara_drake.app.commands.args import (
    MAX_JOBS,
    MAX_RUNS,
    add_controller_argument,
    add_scenario_argument,
    duration_float,
    jobs_int,
    name_text,
    noise_float,
    number,
    runs_int,
    scenario_overrides,
    seed_int,
)

HELP = "robustness to perturbed masses, payload and friction (seeded, resumable)"
DESCRIPTION = ("Runs a scenario (default: setpoint3, 5 s, the default controller) on N robots "
               "drawn around its own: masses x U(0.4, 1.6), payload + U(0, 2) kg, friction x "
               "U(0.5, 1.5); counts the runs whose worst 2nd-half position RMSE is within "
               "--bound.")


def add_arguments(p):
    p.add_argument("--runs", type=runs_int, required=True, help=f"robots to draw, 1..{MAX_RUNS}")
    p.add_argument("--jobs", type=jobs_int, default=1, help=f"local worker processes, 1..{MAX_JOBS} (default 1)")
    p.add_argument("--scheduler", type=name_text, default=None,
                   help="address of a trusted Dask distributed scheduler (optional extra; Dask unpickles what it "
                        "receives)")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the robot draws; run i has noise seed SEED + i")
    add_scenario_argument(p, "the scenario every run perturbs (default: setpoint3 for 5 s)")
    add_controller_argument(p, help=None)
    p.add_argument("--reference", default=None)
    p.add_argument("--duration", type=duration_float, default=None, help="seconds (default 5)")
    p.add_argument("--noise", type=noise_float, default=None)
    p.add_argument("--bound", type=number(0.0, 1e6, open_lo=True), default=1e-2,
                   help="worst 2nd-half position RMSE [rad or m] that counts as tracking (default 1e-2)")


def run(args) -> int:
    from scara_drake.sim.scenario import Scenario, resolve_scenario
    from scara_drake.studies.montecarlo import run_montecarlo

    base = resolve_scenario(args.scenario) if args.scenario else Scenario(reference="setpoint3", duration_s=5.0)
    overrides = scenario_overrides(args, base)
    overrides.pop("seed", None)  # --seed seeds the draws, not one run
    base = base.replace(**overrides).validate()
    s = run_montecarlo(args.out, args.runs, jobs=args.jobs, scheduler=args.scheduler, seed=args.seed,
                       bound=args.bound, progress=lambda line: print(line, flush=True), base=base)
    worst = s["worst_cases"][0] if s["worst_cases"] else None
    print(f"scara-drake montecarlo: {s['runs']} runs, {s['fraction_within_bound']:.1%} within "
          f"{s['bound_rad_or_m']:g}; median worst RMSE {s['median_worst_position_rmse']:.3g}"
          + (f"; worst {worst['worst_position_rmse']:.3g} (seed {worst['seed']})" if worst else "")
          + f"; wrote {args.out}/montecarlo.json and montecarlo.md")
    share = s["max_rejected_or_gated_share"]
    print(f"non-finite runs {s['nonfinite_runs']}, on a joint stop {s['runs_on_a_stop']}, degraded "
          f"{s['degraded_runs']}; most measurements rejected or gated in a run: "
          + ("n/a" if share is None else f"{share:.3%}"))
    return 0
