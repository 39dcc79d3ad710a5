"""The ``scara-drake`` command line.

Configuration errors print one line naming the value and the rule and exit with code 2
(no traceback); a failed check exits with code 1.
"""

from __future__ import annotations

import argparse
import sys


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{value} must be > 0")
    return value


def cmd_check_model(args) -> int:
    from scara_drake.crosscheck import run_checks, time_jacobians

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


def _nonnegative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{value} must be finite and >= 0")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{value} must be finite and > 0")
    return value


def _print_metrics(metrics: dict) -> None:
    names = list(metrics["rmse"])
    print(f"{'':<24}" + "".join(f"{n:>11}" for n in names))
    for key, label in (("rmse", "tracking RMSE"), ("rmse_second_half", "RMSE, 2nd half"),
                       ("estimation_rmse", "estimation RMSE"), ("convergence_time_s", "convergence [s]")):
        print(f"{label:<24}" + "".join(f"{metrics[key][n]:>11.3e}" for n in names))
    inputs = list(metrics["energy_share_percent"])
    print(f"{'':<24}" + "".join(f"{n:>11}" for n in inputs))
    print(f"{'energy share [%]':<24}" + "".join(f"{metrics['energy_share_percent'][n]:>11.2f}" for n in inputs))
    print(f"{'max |u|':<24}" + "".join(f"{metrics['max_abs_u'][n]:>11.3f}" for n in inputs))
    events = {k: v for k, v in metrics["counters"].items() if not k.endswith("updates") or "saturated" in k}
    print("events: " + ", ".join(f"{k} = {v}" for k, v in events.items()))


def cmd_simulate(args) -> int:
    from scara_drake.io import ensure_writable_dir
    from scara_drake.simulate import simulate

    out = ensure_writable_dir(args.out)
    meshcat = None
    if args.meshcat:
        from scara_drake.meshcat_utils import start_meshcat

        meshcat = start_meshcat(host=args.meshcat_host)
        print(f"Meshcat: {meshcat.web_url()}")

    def progress(t, total):
        print(f"\r  simulated {t:6.2f} / {total:.2f} s", end="", file=sys.stderr, flush=True)

    result = simulate(controller=args.controller, reference=args.reference, duration=args.duration,
                      seed=args.seed, noise_std=args.noise, m2_change=args.m2_change, Ts=args.ts,
                      controller_options={"law": args.law} if args.controller == "hinf" else None,
                      meshcat=meshcat, out=out, progress=progress if sys.stderr.isatty() else None)
    if sys.stderr.isatty():
        print(file=sys.stderr)
    metrics = result.metrics()
    duration = result.config["duration"]
    print(f"scara-drake simulate: {args.controller} on {result.config['reference']}, {duration:g} s "
          f"simulated in {result.wall_time_s:.2f} s wall ({metrics['realtime_factor']:.2f}x real time)")
    _print_metrics(metrics)
    print(f"wrote {out / 'result.npz'}, {out / 'metrics.json'} and figures in {out}")
    if meshcat is not None:
        print(f"wrote {out / 'replay.html'} (opens offline in any browser)")
        if sys.stdin.isatty():
            input(f"Meshcat is live at {meshcat.web_url()}; press Enter to quit ")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scara-drake",
        description="Nonlinear H-infinity control of a 4-DOF SCARA robot (Rigatos et al. 2023) in Drake")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("check-model", help="cross-check the analytic model and Jacobians against Drake")
    p.add_argument("--states", type=_positive_int, default=200, help="random states (default 200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--urdf", default=None, help="URDF to check (default: the packaged one)")
    p.add_argument("--timing-repeats", type=_positive_int, default=2000)
    p.set_defaults(func=cmd_check_model)

    from scara_drake.closed_loop import CONTROLLERS

    p = sub.add_parser("simulate", help="run one closed-loop simulation and write its results")
    p.add_argument("--controller", default="hinf", choices=CONTROLLERS)
    p.add_argument("--reference", default="setpoint1",
                   help="setpoint1..setpoint8, or a CSV file with header t,q1,q2,q3,q4")
    p.add_argument("--duration", type=_positive_float, default=None,
                   help="seconds (default: the reference's duration, 10 s for the setpoints)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="measurement noise seed")
    p.add_argument("--noise", type=_nonnegative_float, default=1e-5,
                   help="position measurement noise std [rad, m] (default 1e-5)")
    p.add_argument("--m2-change", type=float, default=0.0,
                   help="real m2 = (1 + FRACTION) x nominal, the model stays nominal (0.6 = +60 %%)")
    p.add_argument("--ts", type=_positive_float, default=1e-3, help="sampling period [s] (default 1e-3)")
    p.add_argument("--law", default="feedforward", choices=("feedforward", "paper"),
                   help="H-inf control law: u = u_ref - K e (default) or the printed u = -K e")
    p.add_argument("--meshcat", action="store_true",
                   help="visualize in Meshcat and write a self-contained replay.html")
    p.add_argument("--meshcat-host", default="localhost",
                   help="interface Meshcat listens on (default localhost; others warn)")
    p.set_defaults(func=cmd_simulate)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # argparse itself exits with code 2 on bad syntax
    from scara_drake.parameters import ModelStructureError

    try:
        return args.func(args)
    except (CliError, ValueError, FileNotFoundError, ModelStructureError, PermissionError) as err:
        print(f"scara-drake {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
