"""A stop request (Ctrl-C, SIGTERM) that cannot be lost.

The CLI's signal handler raises KeyboardInterrupt where the main thread happens to be. When
that is a Python callback called from C++ (pydrake's log sink, which Drake calls while it
reports, e.g., a mesh it cannot open), the exception dies in C++ and the run went on to exit
0. So the handler also records the request here, and the long loops (a simulation's chunks,
a sweep's polls, a live session's steps) call :func:`check`, which raises it again; the CLI
looks once more before it reports success. Imports nothing beyond the standard library.
"""

from __future__ import annotations

_PENDING: list[int] = []


def request(signum: int) -> None:
    """Record a stop request (called by the signal handler)."""
    _PENDING.append(int(signum))


def pending() -> int | None:
    """The signal of a stop request not yet acted on, or None."""
    return _PENDING[-1] if _PENDING else None


def clear() -> None:
    _PENDING.clear()


def check() -> None:
    """Raise KeyboardInterrupt if a stop was requested and not acted on (then forget it)."""
    if _PENDING:
        signum = _PENDING[-1]
        _PENDING.clear()
        raise KeyboardInterrupt(f"signal {signum}")
