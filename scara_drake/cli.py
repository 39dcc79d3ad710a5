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
