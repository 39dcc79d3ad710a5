"""The ``scara-drake`` command line.

Each subcommand is a module of :mod:`scara_drake.app.commands`. Expected input errors (every
:class:`~scara_drake.base.errors.ScaraError`) and OS errors (a missing file, a folder that cannot
be written, a full disk) print one line naming the value and the rule and exit with code 2,
without a traceback; anything else is a bug and shows its traceback. A failed check exits with
code 1. Ctrl-C and SIGTERM stop the command (and its worker processes) and exit with code 130.
A command that fails removes the output folders it created and left empty. A closed standard
output (``scara-drake scenarios | head -1``) ends the command quietly.

This module imports only the standard library, :mod:`scara_drake.base.errors`, :mod:`scara_drake.base.threads` and
:mod:`scara_drake.base.io` at start-up, so ``--help`` answers at once; each command imports what it
needs when it runs.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

from scara_drake import __version__
from scara_drake.base import interrupts
from scara_drake.base.errors import ScaraError
from scara_drake.base.io import describe_os_error, forget_created_dirs, remove_created_dirs
from scara_drake.base.threads import pin_blas_threads

#: subcommand modules under scara_drake.app.commands, in the order ``--help`` lists them
COMMANDS = ("check_model", "scenarios", "simulate", "cycle", "bench", "reproduce", "montecarlo", "robustness",
            "attenuation", "tune", "diagrams", "meshcat", "driver", "control", "build_kernels")

#: exit code after Ctrl-C or SIGTERM (128 + SIGINT, the shell's convention for an interrupt)
INTERRUPTED = 130


class CliError(ScaraError):
    """A user error found by the CLI itself: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scara-drake",
        description="Nonlinear H-infinity control of a 4-DOF SCARA robot (Rigatos et al. 2023) in Drake")
    parser.add_argument("--version", action="version", version=f"scara-drake {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:  # each module declares HELP, DESCRIPTION (optional), add_arguments(p) and run(args)
        command = importlib.import_module(f"scara_drake.app.commands.{name}")
        p = sub.add_parser(name.replace("_", "-"), help=command.HELP, description=getattr(command, "DESCRIPTION", None))
        command.add_arguments(p)
        p.set_defaults(func=command.run)
    return parser


def _raise_interrupt(signum, frame):
    interrupts.request(signum)  # kept too: a KeyboardInterrupt raised inside a C++ callback is lost there
    raise KeyboardInterrupt(f"signal {signum}")


def _silence_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so the interpreter's final flush is quiet."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


def main(argv=None) -> int:
    pin_blas_threads()  # before any command imports numpy (scara_drake/base/threads.py says why)
    parser = build_parser()
    args = parser.parse_args(argv)  # argparse itself exits with code 2 on bad syntax
    # SIGTERM stops a command as Ctrl-C does (workers ended, finished runs kept); only the
    # main thread may install a handler (the tests call main() from threads too)
    previous = previous_int = None
    interrupts.clear()
    try:
        previous = signal.signal(signal.SIGTERM, _raise_interrupt)
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not SIG_IGN (a background job)
            previous_int = signal.signal(signal.SIGINT, _raise_interrupt)
    except ValueError:
        previous = None
    try:
        code = args.func(args)
        interrupts.check()  # a stop that died in a C++ callback is still a stop
        sys.stdout.flush()  # here, where a closed pipe is caught, not at the interpreter's exit
        forget_created_dirs()
        return code
    except BrokenPipeError:  # the reader went away (| head): nothing more to say to it
        forget_created_dirs()
        _silence_stdout()
        return 141  # 128 + SIGPIPE, what a shell reports for a writer killed by a closed pipe
    except ScaraError as err:
        remove_created_dirs()
        print(f"scara-drake {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        remove_created_dirs()
        print(f"scara-drake {args.command}: error: {describe_os_error(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        interrupts.clear()
        remove_created_dirs()
        print(f"scara-drake {args.command}: interrupted", file=sys.stderr)
        return INTERRUPTED
    except ImportError as err:
        remove_created_dirs()
        from scara_drake.base import textlocale

        if textlocale.PROBLEM is None and "pydrake" not in str(err) and "initialization failed" not in str(err):
            raise  # a bug: keep its traceback
        print(f"scara-drake {args.command}: error: cannot import pydrake: "
              f"{textlocale.PROBLEM or err}", file=sys.stderr)
        return 2
    except BaseException:  # a bug keeps its traceback, but leaves no empty folder either
        remove_created_dirs()
        raise
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if previous_int is not None:
            signal.signal(signal.SIGINT, previous_int)


if __name__ == "__main__":
    sys.exit(main())
