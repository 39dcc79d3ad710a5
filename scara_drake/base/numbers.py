"""One reader for every number that comes from outside: flags, CSV cells, URDF attributes,
fault descriptions, scenario options.

A huge *finite* number (1e308) is as harmful as an infinite one: it overflows the first
square it meets, or sends Drake's spline code into undefined behaviour. So every number read
from the user goes through :func:`parse_number` (text) or :func:`check_number` (a value
already parsed, e.g. by YAML), which refuse NaN, infinities and anything outside the range
the quantity can physically take, with a message that names the quantity, the value *as
written* and the rule. The ranges are generous (they only keep the arithmetic far from
overflow and the run far from hours of waiting); the physics checks come after.

This module imports only :mod:`scara_drake.base.errors` and the standard library.
"""

from __future__ import annotations

import math

from scara_drake.base.errors import ConfigError

#: the largest magnitude of any number a run reads: squares and products of two stay finite
MAX_MAGNITUDE = 1e12

#: the bounds of scenario fields, in one place for the scenario's validation and the flags
#: that map onto the fields (the CLI reads them here without importing pydrake)
MAX_DURATION_S = 24 * 3600.0
MAX_SEED = 2**63 - 1
MAX_PAYLOAD_KG = 50.0
MAX_SCALE = 100.0
#: the parameters robot.scale may change (ScaraParameters.scaled keys; not geometry or gravity)
SCALE_KEYS = ("m", "m1", "m2", "m3", "m4", "I", "I1", "I2", "I3", "I4", "b", "b1", "b2", "b3", "b4")
TS_RANGE = (1e-5, 0.1)
MAX_LOG_EVERY = 10**6
MAX_CYCLES = 1000


def is_integer_in(value, lo: int, hi: int | None = None) -> bool:
    """``value`` is an int (a bool is not) within [lo, hi] (no upper bound when hi is None):
    the test of the integer fields whose own error names them."""
    return isinstance(value, int) and not isinstance(value, bool) and lo <= value and (hi is None or value <= hi)


def _format(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _rule(lo, hi, integer: bool, open_lo: bool = False, unit: str = "") -> str:
    kind = "an integer" if integer else "a finite number"
    if lo is not None and hi is not None:
        text = f"must be {kind} within {'(' if open_lo else '['}{_format(lo)}, {_format(hi)}]"
    elif lo is not None:
        text = f"must be {kind} {'>' if open_lo else '>='} {_format(lo)}"
    elif hi is not None:
        text = f"must be {kind} <= {_format(hi)}"
    else:
        text = f"must be {kind}"
    return text + (f" {unit}" if unit else "")


def check_number(value, what: str | None, lo=None, hi=None, *, integer: bool = False, error=ConfigError,
                 written=None, open_lo: bool = False, unit: str = "", why: str = ""):
    """``value`` (a number) if it is finite and within [lo, hi] (``open_lo``: (lo, hi]);
    ``error`` naming ``what``, the value (``written``: as the user wrote it) and the rule
    otherwise. Booleans are not numbers. Returns a float (an int when ``integer``)."""
    shown = written if written is not None else repr(value)
    name = f"{what} = {shown}" if what else shown
    if lo is None and hi is None and not integer:
        lo, hi = -MAX_MAGNITUDE, MAX_MAGNITUDE
    rule = _rule(lo, hi, integer, open_lo, unit) + (f" ({why})" if why else "")
    if isinstance(value, bool):
        raise error(f"{name}: {rule}")
    if integer:
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int):
            raise error(f"{name}: {rule}")
    else:
        try:
            value = float(value)
        except (TypeError, ValueError, OverflowError):
            raise error(f"{name}: {rule}") from None
        if not math.isfinite(value):
            raise error(f"{name}: {rule}")
    below = lo is not None and (value <= lo if open_lo else value < lo)
    if below or (hi is not None and value > hi):
        raise error(f"{name}: {rule}")
    return value


def parse_number(text, what: str | None, lo=None, hi=None, *, integer: bool = False, error=ConfigError,
                 open_lo: bool = False, unit: str = "", why: str = ""):
    """The number written in ``text`` (a str; surrounding spaces allowed), checked as by
    :func:`check_number`. Refuses what Python accepts but a person does not mean: ``1_000``,
    ``nan``, ``inf`` and hexadecimal are not numbers here."""
    raw = str(text)
    stripped = raw.strip()
    shown = repr(raw)
    name = f"{what} = {shown}" if what else shown
    rule = _rule(lo, hi, integer, open_lo, unit) + (f" ({why})" if why else "")
    if not stripped or "_" in stripped:
        raise error(f"{name}: {'is empty' if not stripped else 'is not a number'}; {rule}")
    if integer:
        try:
            value = int(stripped)
        except ValueError:
            try:  # 1e3 is an integer written as a float
                number = float(stripped)
            except ValueError:
                number = None
            if number is None or not math.isfinite(number) or not number.is_integer():
                raise error(f"{name}: is not an integer; {rule}") from None
            value = int(number)
    else:
        try:
            value = float(stripped)
        except ValueError:
            raise error(f"{name}: is not a number; {rule}") from None
    return check_number(value, what, lo, hi, integer=integer, error=error, written=shown, open_lo=open_lo, unit=unit,
                        why=why)
