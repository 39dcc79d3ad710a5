"""``scara-drake robustness``: the controllers against what their models do not contain."""

from scara_drake.app.commands.args import MAX_JOBS, MAX_RUNS, jobs_int, name_text, runs_int

HELP = ("external torques, Coulomb friction, a payload pick-up, delay, a misstated "
        "noise level: every controller against Drake's InverseDynamicsController")
DESCRIPTION = ("Runs the robustness cases (scara_drake.studies.robustness.CASES) on setpoint3 and "
               "setpoint5 for each controller, with and without sensor noise, plus the in-class "
               "Monte Carlo; writes robustness.json, robustness.md and a figure. Seeded, cached "
               "and resumable like montecarlo.")


def add_arguments(p):
    p.add_argument("--out", required=True)
    p.add_argument("--controllers", type=name_text, default=None,
                   help="comma-separated: hinf, hinf-nominal, computed-torque, 'drake-idc ki 0', 'drake-idc ki 100' "
                        "(the default: all of them) or any registry name")
    p.add_argument("--jobs", type=jobs_int, default=1, help=f"local worker processes, 1..{MAX_JOBS} (default 1)")
    p.add_argument("--scheduler", type=name_text, default=None,
                   help="address of a trusted Dask distributed scheduler (optional extra)")
    p.add_argument("--quick", action="store_true",
                   help="setpoint3 only, 2 s runs (4 s for the pick-up), 20 Monte Carlo robots")
    p.add_argument("--montecarlo-runs", type=lambda text: 0 if text.strip() == "0" else runs_int(text), default=None,
                   help=f"in-class Monte Carlo robots per controller, 0..{MAX_RUNS} (default 200, --quick 20)")
    p.add_argument("--cases", type=name_text, default=None,
                   help="comma-separated packaged scenario names of the cases to run (default: all; "
                        "scara-drake scenarios lists them as robust_*)")
    p.add_argument("--figure-format", choices=("png", "svg", "pdf"), default="png")


def run(args) -> int:
    from scara_drake.studies.robustness import DEFAULT_CONTROLLER, check_controllers, run_robustness

    controllers = check_controllers(args.controllers) if args.controllers else None
    s = run_robustness(args.out, controllers, jobs=args.jobs, scheduler=args.scheduler, quick=args.quick,
                       progress=lambda line: print(line, flush=True), montecarlo_runs=args.montecarlo_runs,
                       figure_format=args.figure_format,
                       cases=[c.strip() for c in args.cases.split(",") if c.strip()] if args.cases else None)
    labels = s["controllers"]
    print("case".ljust(40) + "".join(f"{c[:16]:>17}" for c in labels) + ("   target  met" if s["verdicts"] else ""))
    for case in s["cases"]:
        row = s["table"].get(case["name"], {})
        line = case["name"][:39].ljust(40) + "".join(
            f"{row[c]['worst_rmse']:>17.2e}" if c in row else f"{'-':>17}" for c in labels)
        v = s["verdicts"].get(case["name"])
        if v:
            met = {None: "-", True: "yes", False: "NO"}[v["meets_target"]]
            line += f"   {case['target']:>6g}  {met}" if case["target"] is not None else "        -    -"
        print(line)
    for label, mc in s["montecarlo"].items():
        print(f"in-class Monte Carlo, {label}: {mc['runs']} robots, {mc['fraction_within_bound']:.1%} within 1e-3, "
              f"median {mc['median_worst_position_rmse']:.3g}")
    wrote = ", ".join(n for n in ("robustness.json", "robustness.md") if n != "robustness.md" or s["verdicts"])
    print(f"scara-drake robustness: wrote {args.out}/{wrote} and {s['figure']}"
          + ("" if DEFAULT_CONTROLLER in labels else f" (no targets: {DEFAULT_CONTROLLER} not among the controllers)"))
    return 0
