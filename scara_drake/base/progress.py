"""Progress with an estimated time of arrival, for every long command.

On a terminal (standard error is a TTY) :class:`Progress` draws a `tqdm` bar on standard
error and prints its lines above it; otherwise (a pipe, a log file, the tests, CI) it draws
nothing and only passes its lines on, each with the count, the elapsed time and the ETA, so a
log still says how far a sweep got.
"""

from __future__ import annotations

import sys
import time


def _clock(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def is_terminal(stream=None) -> bool:
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class Progress:
    """``total`` steps of ``unit``; ``initial`` of them already done (e.g. cached runs).

    ``lines`` receives each text line (default: print to stdout); ``bar``: None draws a bar
    only on a terminal, True/False forces it."""

    def __init__(self, total: float, desc: str = "", unit: str = "run", initial: float = 0, lines=print,
                 bar: bool | None = None):
        self.total = total
        self.done = initial
        self.initial = initial
        self.unit = unit
        self.lines = lines
        self.start = time.perf_counter()
        self._bar = None
        if bar if bar is not None else is_terminal():
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, file=sys.stderr,
                             dynamic_ncols=True, leave=False)

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def eta(self) -> str:
        """The estimated time left, from the rate of the steps done in this process."""
        progressed = self.done - self.initial
        left = self.total - self.done
        if left <= 0:
            return "0:00"
        if progressed <= 0:
            return "?"
        return _clock(self.elapsed / progressed * left)

    def status(self) -> str:
        return f"elapsed {_clock(self.elapsed)}, ETA {self.eta()}"

    def line(self, text: str) -> None:
        if self.lines is None:
            return
        if self._bar is not None:
            with self._bar.external_write_mode():
                self.lines(text)
        else:
            self.lines(text)

    def advance(self, n: float = 1, text: str | None = None) -> None:
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
        if text:
            self.line(text)

    def set(self, value: float) -> None:
        """Move to ``value`` steps done (e.g. simulated seconds)."""
        self.advance(value - self.done)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
