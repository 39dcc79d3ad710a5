"""``scara-drake montecarlo``: tracking of a perturbed real robot, many runs."""

from scara_drake.commands.args import positive_float, positive_int


def add_parser(sub):
    from scara_drake.experiments import VARIANTS

    p = sub.add_parser("montecarlo", help="robustness to perturbed masses, payload and friction (seeded, resumable)")
    p.add_argument("--runs", type=positive_int, required=True)
    p.add_argument("--jobs", type=positive_int, default=1, help="local worker processes (default 1)")
    p.add_argument("--scheduler", default=None, help="address of a Dask distributed scheduler (optional extra)")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--controller", default="hinf-ff", choices=list(VARIANTS))
    p.add_argument("--reference", default="setpoint3")
    p.add_argument("--duration", type=positive_float, default=5.0)
    p.add_argument("--bound", type=positive_float, default=1e-2,
                   help="worst 2nd-half position RMSE [rad or m] that counts as tracking (default 1e-2)")
    p.set_defaults(func=run)


def run(args) -> int:
    from scara_drake.montecarlo import run_montecarlo

    s = run_montecarlo(args.out, args.runs, jobs=args.jobs, scheduler=args.scheduler, seed=args.seed,
                       variant=args.controller, reference=args.reference, duration=args.duration,
                       bound=args.bound, progress=lambda line: print(line, flush=True))
    worst = s["worst_cases"][0] if s["worst_cases"] else None
    print(f"scara-drake montecarlo: {s['runs']} runs, {s['fraction_within_bound']:.1%} within "
          f"{s['bound_rad_or_m']:g}; median worst RMSE {s['median_worst_position_rmse']:.3g}"
          + (f"; worst {worst['worst_position_rmse']:.3g} (seed {worst['seed']})" if worst else "")
          + f"; wrote {args.out}/montecarlo.json and montecarlo.md")
    return 0
