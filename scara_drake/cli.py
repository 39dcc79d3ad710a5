"""The ``scara-drake`` command line.

Each subcommand is a module of :mod:`scara_drake.commands`. Configuration errors print one
line naming the value and the rule and exit with code 2 (no traceback); a failed check exits
with code 1.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: subcommand modules under scara_drake.commands, in the order ``--help`` lists them
COMMANDS = ("check_model", "simulate", "bench", "reproduce", "montecarlo", "diagrams", "meshcat")


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scara-drake",
        description="Nonlinear H-infinity control of a 4-DOF SCARA robot (Rigatos et al. 2023) in Drake")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"scara_drake.commands.{name}").add_parser(sub)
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
