"""The ``scara-drake`` command line.

Each subcommand is a module of :mod:`scara_drake.commands`. Expected input errors (every
:class:`~scara_drake.errors.ScaraError`) and OS errors (a missing file, a folder that cannot
be written) print one line naming the value and the rule and exit with code 2, without a
traceback; anything else is a bug and shows its traceback. A failed check exits with code 1.
This module imports only the standard library and :mod:`scara_drake.errors` at start-up, so
``--help`` answers at once; each command imports what it needs when it runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from scara_drake import __version__
from scara_drake.errors import ScaraError

#: subcommand modules under scara_drake.commands, in the order ``--help`` lists them
COMMANDS = ("check_model", "scenarios", "simulate", "cycle", "bench", "reproduce", "montecarlo", "diagrams", "meshcat")


class CliError(ScaraError):
    """A user error found by the CLI itself: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scara-drake",
        description="Nonlinear H-infinity control of a 4-DOF SCARA robot (Rigatos et al. 2023) in Drake")
    parser.add_argument("--version", action="version", version=f"scara-drake {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"scara_drake.commands.{name}").add_parser(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # argparse itself exits with code 2 on bad syntax
    try:
        return args.func(args)
    except (ScaraError, OSError) as err:
        print(f"scara-drake {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
