"""Fault injection for robustness tests: sensor faults, dropouts and actuator limits.

A fault is written ``KIND[:key=value]...``, e.g.::

    sensor-nan:joint=2:t=3.0          joint 2's measurement is NaN for one sample at t = 3.0 s
    sensor-nan:joint=2:t=3.0..3.2     ... for every sample in [3.0, 3.2] s
    sensor-inf:joint=1:t=1..1.01      +Inf instead of the measurement
    spike:joint=3:t=2.5:value=0.05    0.05 (rad or m) added to joint 3's measurement
    dropout:t=2..2.5                  no measurement at all (every joint NaN)
    freeze:joint=2:t=1..3             joint 2's sensor repeats its reading of t = 1 s until 3 s
    torque-limit:joint=1:value=5      the actuator of joint 1 delivers at most 5 (N m or N)
    torque-limit:joint=4:value=0:t=2..10   the wrist actuator fails (0) from 2 s to 10 s

Joints are 1-based (theta1..theta4). ``t`` defaults to the whole run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scara_drake.base.errors import FaultError
from scara_drake.base.numbers import MAX_MAGNITUDE

KINDS = ("sensor-nan", "sensor-inf", "spike", "dropout", "freeze", "torque-limit")
_NEEDS_JOINT = ("sensor-nan", "sensor-inf", "spike", "freeze", "torque-limit")
_NEEDS_VALUE = ("spike", "torque-limit")



@dataclass(frozen=True)
class Fault:
    kind: str
    joint: int | None = None      # 0-based
    t0: float = 0.0
    t1: float = np.inf
    value: float = 0.0

    def active(self, t: float) -> bool:
        return self.t0 - 1e-9 <= t <= self.t1 + 1e-9

    def describe(self) -> str:
        parts = [self.kind]
        if self.joint is not None:
            parts.append(f"joint={self.joint + 1}")
        if self.kind in _NEEDS_VALUE:
            parts.append(f"value={self.value:g}")
        if self.t0 > 0 or np.isfinite(self.t1):
            parts.append(f"t={self.t0:g}" + ("" if self.t1 == self.t0 else f"..{self.t1:g}"))
        return ":".join(parts)


def _field(text: str, kind: str, args: dict, key: str, convert, *, needs: str, what: str):
    """``convert(args[key])`` for a kind that needs the field: FaultError when it is missing
    (``'KIND' needs KEY=NEEDS``) or does not convert (``KEY='...' is not WHAT``)."""
    if key not in args:
        raise FaultError(f"fault {text!r}: '{kind}' needs {key}={needs}")
    try:
        return convert(args[key])
    except ValueError:
        raise FaultError(f"fault {text!r}: {key}={args[key]!r} is not {what}") from None


def parse_fault(text: str) -> Fault:
    """Parse one fault description (see the module docstring)."""
    if isinstance(text, Fault):
        return text
    kind, *fields = str(text).strip().split(":")
    if kind not in KINDS:
        raise FaultError(f"fault {text!r}: unknown kind {kind!r}; choose one of {', '.join(KINDS)}")
    args = {}
    for f in fields:
        key, sep, value = f.partition("=")
        if not sep or key not in ("joint", "t", "value"):
            raise FaultError(f"fault {text!r}: '{f}' is not one of joint=N, t=T or t=T0..T1, value=V")
        if key in args:  # the last one winning turned value=0.05:value=1 into a 20x spike
            raise FaultError(f"fault {text!r}: {key}= is given twice ({key}={args[key]} and {key}={value}); "
                             "give it once")
        args[key] = value
    joint = None
    if kind in _NEEDS_JOINT:
        joint = _field(text, kind, args, "joint", int, needs="1..4", what="an integer")
        if not 1 <= joint <= 4:
            raise FaultError(f"fault {text!r}: joint={joint} must be 1..4")
        joint -= 1
    elif "joint" in args:
        raise FaultError(f"fault {text!r}: '{kind}' affects every joint; remove joint=")
    t0, t1 = 0.0, np.inf
    if "t" in args:
        if "..." in args["t"] or args["t"].count("..") > 1:  # 0...1 read as 0..0.1
            raise FaultError(f"fault {text!r}: t={args['t']!r} must be T or T0..T1 (two dots) in seconds")
        lo, dots, hi = args["t"].partition("..")
        try:
            t0 = float(lo)
            t1 = float(hi) if dots else t0
        except ValueError:
            raise FaultError(f"fault {text!r}: t={args['t']!r} must be T or T0..T1 in seconds") from None
        if not (np.isfinite(t0) and t0 >= 0 and t1 >= t0):
            raise FaultError(f"fault {text!r}: t={args['t']!r} must satisfy 0 <= T0 <= T1")
        if t1 > MAX_MAGNITUDE:  # a huge finite time is a typo (or an overflow waiting to happen)
            raise FaultError(f"fault {text!r}: t={args['t']!r}: times must be <= {MAX_MAGNITUDE:g} s")
    elif kind in ("sensor-nan", "sensor-inf", "spike", "dropout", "freeze"):
        raise FaultError(f"fault {text!r}: '{kind}' needs t=T or t=T0..T1")
    value = 0.0
    if kind in _NEEDS_VALUE:
        value = _field(text, kind, args, "value", float, needs="V", what="a number")
        if not np.isfinite(value) or abs(value) > MAX_MAGNITUDE or (kind == "torque-limit" and value < 0):
            raise FaultError(f"fault {text!r}: value={value} must be finite" +
                             (" and >= 0" if kind == "torque-limit" else "") + f", within +-{MAX_MAGNITUDE:g}")
    elif "value" in args:
        raise FaultError(f"fault {text!r}: '{kind}' takes no value=")
    return Fault(kind, joint, t0, t1, value)


def parse_faults(items) -> list[Fault]:
    return [parse_fault(f) for f in (items or [])]


def check_within(items, duration: float) -> None:
    """FaultError for a fault that starts after the run's end (``duration`` s): it would
    never fire, and the run would look as if the fault had been survived."""
    for text, fault in zip(items or [], parse_faults(items)):
        if fault.t0 > duration + 1e-9:
            raise FaultError(f"fault {text!r}: starts at t = {fault.t0:g} s, after the run's end at {duration:g} s: "
                             "it would never fire (lengthen duration_s or move the fault)")


def corrupt_measurement(y: np.ndarray, t: float, faults, held: dict | None = None) -> np.ndarray:
    """The measurement as the faulty sensor reports it at time t. ``held`` (the sensor's own
    dict) keeps what a ``freeze`` fault repeats: the first reading inside its interval."""
    out = y
    for i, f in enumerate(faults):
        if not f.active(t) or f.kind == "torque-limit":
            if held and t < f.t0:
                held.pop(i, None)  # a rerun from before the fault freezes afresh
            continue
        if out is y:
            out = y.copy()
        if f.kind == "dropout":
            out[:] = np.nan
        elif f.kind == "sensor-nan":
            out[f.joint] = np.nan
        elif f.kind == "sensor-inf":
            out[f.joint] = np.inf
        elif f.kind == "spike":
            out[f.joint] += f.value
        elif f.kind == "freeze":
            if held is None:
                raise FaultError(f"fault {f.describe()!r}: a frozen reading needs the sensor's memory (held=)")
            out[f.joint] = held.setdefault(i, float(out[f.joint]))
    return out


def torque_limits(t: float, faults, nominal) -> np.ndarray:
    """Per-joint actuator limits at time t: the nominal (URDF) ones, lowered by faults."""
    limits = np.array(nominal, dtype=float)
    for f in faults:
        if f.kind == "torque-limit" and f.active(t):
            limits[f.joint] = min(limits[f.joint], f.value)
    return limits
