"""``scara-drake check-model``: the analytic model and Jacobians against Drake."""

from scara_drake.app.commands.args import name_text, number, seed_int

HELP = "cross-check the analytic model and Jacobians against Drake"


def add_arguments(p):
    p.add_argument("--states", type=number(1, 100_000, integer=True), default=200,
                   help="random states, 1..100000 (default 200)")
    p.add_argument("--seed", type=seed_int, default=0)
    p.add_argument("--urdf", type=name_text, default=None, help="URDF to check (default: the packaged one)")
    p.add_argument("--timing-repeats", type=number(1, 1_000_000, integer=True), default=2000)


def run(args) -> int:
    from scara_drake.robot.crosscheck import run_checks, time_jacobians

    results = run_checks(n=args.states, seed=args.seed, urdf=args.urdf)
    print(f"scara-drake check-model: analytic model (eq. 1-17) vs Drake MultibodyPlant "
          f"at {args.states} random states (seed {args.seed})")
    print(f"{'quantity':<16}{'max abs err':>14}{'max rel err':>14}{'tolerance':>14}  result")
    for r in results:
        status = "ok" if r.passed else "FAIL"
        print(f"{r.name:<16}{r.max_abs:>14.3e}{r.max_rel:>14.3e}{r.tolerance:>10.0e} {r.kind:<3}  {status}")
    times = time_jacobians(repeats=args.timing_repeats)
    print(f"one Jacobian (A, B): analytic {times['analytic'] * 1e6:.1f} us, "
          f"Drake autodiff {times['drake_autodiff'] * 1e6:.1f} us "
          f"({times['drake_autodiff'] / times['analytic']:.1f}x), "
          f"Drake FirstOrderTaylorApproximation {times['drake_taylor'] * 1e6:.1f} us "
          f"({times['drake_taylor'] / times['analytic']:.1f}x); medians")
    failed = [r.name for r in results if not r.passed]
    if failed:
        print("FAILED: " + ", ".join(failed))
        return 1
    print("all checks passed")
    return 0
