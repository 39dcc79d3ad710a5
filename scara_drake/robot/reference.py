"""Reference trajectories: the eight setpoint tests and user trajectories from CSV.

The paper's tests 1-8 (section 7) show their setpoints only in figures, so the project
defines eight of its own in ``scara_drake/data/setpoints.json``. As in section 6.1 the
velocity setpoints are the derivatives of the position setpoints; accelerations are
provided too (for the feedforward and flatness controllers). All positions are in the
paper's joint order (theta1, theta2 [rad], theta3 [m], theta4 [rad]).
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.trajectories import PiecewisePolynomial

from scara_drake.base.errors import TrajectoryError
from scara_drake.base.state import join

_DATA = Path(__file__).resolve().parents[1] / "data" / "setpoints.json"



def _quintic_blend(s):
    """Rest-to-rest quintic 10 s^3 - 15 s^4 + 6 s^5 and its first two derivatives in s."""
    s = np.clip(s, 0.0, 1.0)
    return (10 * s**3 - 15 * s**4 + 6 * s**5,
            30 * s**2 - 60 * s**3 + 30 * s**4,
            60 * s - 180 * s**2 + 120 * s**3)


class JointProfile:
    """One joint's position as a function of time, with exact first and second derivatives."""

    def evaluate(self, t):  # pragma: no cover - interface
        raise NotImplementedError

    def evaluate_scalar(self, t: float):
        """(q, qd, qdd) at one instant as floats."""
        q, qd, qdd = self.evaluate(np.array(t))
        return float(q), float(qd), float(qdd)


@dataclass
class Constant(JointProfile):
    value: float

    def evaluate(self, t):
        z = np.zeros_like(t, dtype=float)
        return z + self.value, z, z

    def evaluate_scalar(self, t: float):
        return float(self.value), 0.0, 0.0


@dataclass
class Steps(JointProfile):
    """Starts at ``initial``; at each time in ``times`` moves to the next value of ``values``
    along a rest-to-rest quintic lasting ``transition`` seconds."""

    initial: float
    times: list
    values: list
    transition: float = 0.5

    def __post_init__(self):
        if len(self.times) != len(self.values):
            raise TrajectoryError("steps: 'times' and 'values' must have the same length")
        if self.transition <= 0:
            raise TrajectoryError(f"steps: transition = {self.transition} must be > 0")
        if np.any(np.diff(self.times) < self.transition):
            raise TrajectoryError("steps: step times must be increasing and at least one transition apart")

    def evaluate_scalar(self, t: float):
        q, qd, qdd = float(self.initial), 0.0, 0.0
        previous = self.initial
        for t0, value in zip(self.times, self.values):
            s = min(max((t - t0) / self.transition, 0.0), 1.0)
            delta = value - previous
            previous = value
            if s == 0.0:
                break  # later steps have not started either
            q += delta * (10 * s**3 - 15 * s**4 + 6 * s**5)
            qd += delta * (30 * s**2 - 60 * s**3 + 30 * s**4) / self.transition
            qdd += delta * (60 * s - 180 * s**2 + 120 * s**3) / self.transition**2
        return q, qd, qdd

    def evaluate(self, t):
        t = np.asarray(t, dtype=float)
        q = np.full_like(t, self.initial, dtype=float)
        qd = np.zeros_like(q)
        qdd = np.zeros_like(q)
        previous = self.initial
        for t0, value in zip(self.times, self.values):
            s, ds, dds = _quintic_blend((t - t0) / self.transition)
            delta = value - previous
            q = q + delta * s
            qd = qd + delta * ds / self.transition
            qdd = qdd + delta * dds / self.transition**2
            previous = value
        return q, qd, qdd


@dataclass
class Sines(JointProfile):
    """offset + sum_k amplitude_k sin(2 pi frequency_k t + phase_k)."""

    offset: float
    amplitudes: list
    frequencies: list
    phases: list = field(default_factory=list)

    def evaluate_scalar(self, t: float):
        phases = self.phases or [0.0] * len(self.amplitudes)
        q, qd, qdd = float(self.offset), 0.0, 0.0
        for a, f, p in zip(self.amplitudes, self.frequencies, phases):
            w = 2 * math.pi * f
            s, c = math.sin(w * t + p), math.cos(w * t + p)
            q += a * s
            qd += a * w * c
            qdd -= a * w * w * s
        return q, qd, qdd

    def evaluate(self, t):
        t = np.asarray(t, dtype=float)
        phases = self.phases or [0.0] * len(self.amplitudes)
        q = np.full_like(t, self.offset, dtype=float)
        qd = np.zeros_like(q)
        qdd = np.zeros_like(q)
        for a, f, p in zip(self.amplitudes, self.frequencies, phases):
            w = 2 * np.pi * f
            q = q + a * np.sin(w * t + p)
            qd = qd + a * w * np.cos(w * t + p)
            qdd = qdd - a * w * w * np.sin(w * t + p)
        return q, qd, qdd


class Trajectory:
    """A reference for all four joints: ``evaluate(t) -> (q, qd, qdd)``, each (..., 4)."""

    def __init__(self, name: str, description: str = "", duration: float | None = None):
        self.name = name
        self.description = description
        self.duration = duration

    def evaluate(self, t):  # pragma: no cover - interface
        raise NotImplementedError

    def piecewise_polynomial(self):
        """The positions as a Drake PiecewisePolynomial (4 x 1), if the reference is one (then
        a C++ TrajectorySource plays it); None for an analytic reference."""
        return None

    def events(self) -> tuple:
        """Times at which the reference starts a step (a new motion after a hold), for the
        settling metrics; () for a reference that moves continuously."""
        return ()

    def state(self, t):
        """x_ref(t) in the paper's state order (eq. 11)."""
        q, qd, _ = self.evaluate(t)
        return join(q, qd)

    def check_limits(self, params, samples: int = 2001, margin: float = 0.0):
        """Raise :class:`TrajectoryError` if the positions leave the joint limits."""
        t_end = self.duration if self.duration else 10.0
        t = np.linspace(0.0, t_end, samples)
        q, _, _ = self.evaluate(t)
        lo = np.array(params.q_lower) + margin
        hi = np.array(params.q_upper) - margin
        for j in range(4):
            bad = ~((q[:, j] >= lo[j]) & (q[:, j] <= hi[j]))  # NaN is outside too
            if bad.any():
                k = int(np.argmax(bad))
                if not np.isfinite(q[k, j]):
                    raise TrajectoryError(f"reference '{self.name}': joint {j + 1} is not finite at t = {t[k]:.3f} s")
                raise TrajectoryError(
                    f"reference '{self.name}': joint {j + 1} = {q[k, j]:.4g} at t = {t[k]:.3f} s is "
                    f"outside the joint limits [{lo[j]:.4g}, {hi[j]:.4g}]")


def _segment_coefficients(profile, start: float, middle: float) -> np.ndarray:
    """One joint's position on the segment that begins at ``start`` (a segment no step starts
    or ends inside; ``middle`` is inside it) as coefficients in the local time t - start."""
    if isinstance(profile, Constant):
        return np.array([float(profile.value)])
    total = np.polynomial.Polynomial([float(profile.initial)])
    previous = profile.initial
    blend = np.polynomial.Polynomial([0.0, 0.0, 0.0, 10.0, -15.0, 6.0])  # _quintic_blend
    for t0, value in zip(profile.times, profile.values):
        delta, previous = value - previous, value
        if middle <= t0:
            break  # later steps have not started either
        if middle >= t0 + profile.transition:
            total = total + delta
        else:  # s = (t - t0) / T = (start - t0) / T + (t - start) / T
            total = total + delta * blend(np.polynomial.Polynomial([(start - t0) / profile.transition,
                                                                    1.0 / profile.transition]))
    return total.coef


def _quintic_pieces(profiles, duration) -> PiecewisePolynomial:
    """The PiecewisePolynomial (4 x 1) of constant and step profiles, from 0 (or the first
    step) to the duration, or 1 s past the end of the last step if that is later; held beyond."""
    from pydrake.polynomial import Polynomial

    edges = {0.0}
    for p in profiles:
        if isinstance(p, Steps):
            edges.update(float(t) for t in p.times)
            edges.update(float(t) + p.transition for t in p.times)
    last = max(edges)
    end = float(duration) if duration and duration > last else last + 1.0  # a last, constant segment
    breaks = sorted(edges | {end})
    segments = []
    for a, b in zip(breaks[:-1], breaks[1:]):
        column = [Polynomial(_segment_coefficients(p, a, 0.5 * (a + b))) for p in profiles]
        segments.append(np.array(column, dtype=object).reshape(4, 1))
    return PiecewisePolynomial(segments, breaks)


class ProfileTrajectory(Trajectory):
    """Four independent :class:`JointProfile` s."""

    def __init__(self, name, profiles, description="", duration=None, x0=None):
        super().__init__(name, description, duration)
        if len(profiles) != 4:
            raise TrajectoryError(f"reference '{name}' needs 4 joint profiles, got {len(profiles)}")
        self.profiles = list(profiles)
        self.x0 = None if x0 is None else np.asarray(x0, dtype=float)

    def events(self) -> tuple:
        return tuple(sorted({float(t) for p in self.profiles if isinstance(p, Steps) for t in p.times}))

    def piecewise_polynomial(self):
        """Constant and step profiles are piecewise quintics in time: the same positions as a
        Drake PiecewisePolynomial (breaks at every step's start and end; equal to
        :meth:`evaluate` to ~1e-15, tests/test_reference.py), so a C++ TrajectorySource plays
        them. None when a profile is not polynomial (sines)."""
        if not all(isinstance(p, (Constant, Steps)) for p in self.profiles):
            return None
        if getattr(self, "_pp", None) is None:
            self._pp = _quintic_pieces(self.profiles, self.duration)
        return self._pp

    def evaluate(self, t):
        if np.ndim(t) == 0:  # the simulation's case: one instant, plain floats
            cols = [p.evaluate_scalar(float(t)) for p in self.profiles]
            return tuple(np.array([c[k] for c in cols]) for k in range(3))
        t = np.asarray(t, dtype=float)
        cols = [p.evaluate(t) for p in self.profiles]
        return tuple(np.stack([c[k] for c in cols], axis=-1) for k in range(3))


class PolynomialTrajectory(Trajectory):
    """A Drake ``PiecewisePolynomial`` through user waypoints (cubic, continuous second
    derivative); held constant outside its time span."""

    def __init__(self, name, times=None, positions=None, description="", polynomial=None):
        if polynomial is None:
            polynomial = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
                np.asarray(times, float), np.asarray(positions, float).T,
                np.zeros(4), np.zeros(4))  # rest at both ends
        if polynomial.rows() != 4 or polynomial.cols() != 1:
            raise TrajectoryError(f"reference {name!r}: a PiecewisePolynomial of the 4 joint positions (4 x 1) "
                                  f"is needed, got {polynomial.rows()} x {polynomial.cols()}")
        self._t0, self._t1 = float(polynomial.start_time()), float(polynomial.end_time())
        super().__init__(name, description, self._t1)
        self._pp = polynomial
        self._d1 = self._pp.derivative(1)
        self._d2 = self._pp.derivative(2)
        self.x0 = None

    @classmethod
    def from_piecewise_polynomial(cls, polynomial, name: str = "piecewise_polynomial", description: str = ""):
        """A reference from a Drake ``PiecewisePolynomial`` of the joint positions (4 x 1, paper
        order); velocities and accelerations are its derivatives, held at rest outside its span."""
        return cls(name, description=description or "a PiecewisePolynomial", polynomial=polynomial)

    def piecewise_polynomial(self):
        return self._pp

    def evaluate(self, t):
        t = np.asarray(t, dtype=float)
        flat = np.atleast_1d(t).ravel()
        inside = (flat >= self._t0) & (flat <= self._t1)  # as Drake's TrajectorySource plays it
        tc = np.clip(flat, self._t0, self._t1)
        q = np.stack([self._pp.value(ti).ravel() for ti in tc])
        qd = np.stack([self._d1.value(ti).ravel() for ti in tc]) * inside[:, None]
        qdd = np.stack([self._d2.value(ti).ravel() for ti in tc]) * inside[:, None]
        shape = t.shape + (4,)
        return q.reshape(shape), qd.reshape(shape), qdd.reshape(shape)


def _profile(spec) -> JointProfile:
    kind = spec.get("type")
    args = {k: v for k, v in spec.items() if k != "type"}
    try:
        return {"constant": Constant, "steps": Steps, "sines": Sines}[kind](**args)
    except KeyError:
        raise TrajectoryError(f"unknown joint profile type {kind!r}") from None


def _load_tests() -> dict:
    with open(_DATA) as fh:
        return json.load(fh)["tests"]


def setpoint_names() -> list[str]:
    """Names of the packaged setpoint tests: setpoint1 .. setpoint8."""
    return list(_load_tests())


def setpoint(name: str) -> ProfileTrajectory:
    """One of the eight packaged setpoint tests (``"setpoint1"`` .. ``"setpoint8"``, or 1..8)."""
    tests = _load_tests()
    key = f"setpoint{name}" if isinstance(name, int) or str(name).isdigit() else str(name)
    if key not in tests:
        raise TrajectoryError(f"unknown reference {name!r}; choose one of {', '.join(tests)} or a CSV file")
    spec = tests[key]
    x0 = join(spec["initial_state"]["q"], spec["initial_state"]["v"])
    return ProfileTrajectory(key, [_profile(p) for p in spec["joints"]], spec["description"],
                             spec.get("duration"), x0=x0)


#: a reference CSV's limits: its size, its times [s] (the scenario's longest duration), the
#: magnitude of its positions [rad or m] and the shortest step between two rows [s] (closer
#: rows make the spline's derivatives overflow)
CSV_MAX_BYTES = 64 * 2**20
CSV_T_RANGE = (0.0, 24 * 3600.0)
CSV_MAX_POSITION = 1e3
CSV_MIN_STEP_S = 1e-6
_CSV_COLUMNS = ("t", "q1", "q2", "q3", "q4")


def _read_csv_text(path: Path) -> str:
    size = path.stat().st_size
    if size > CSV_MAX_BYTES:
        raise TrajectoryError(f"{path}: {size} bytes; a reference CSV may have at most {CSV_MAX_BYTES // 2**20} MiB")
    data = path.read_bytes()
    try:
        return data.decode("utf-8-sig")  # a spreadsheet's byte-order mark is not an error
    except UnicodeDecodeError as err:
        line = data[:err.start].count(b"\n") + 1
        raise TrajectoryError(f"{path}: line {line} is not UTF-8 text (byte 0x{data[err.start]:02x}); "
                              "save the file as UTF-8 (or plain ASCII) CSV") from None


def load_csv(path) -> PolynomialTrajectory:
    """A user trajectory from a CSV file with header ``t,q1,q2,q3,q4`` (s; rad, rad, m, rad).

    Velocities and accelerations come from a cubic spline with continuous second
    derivative (Drake ``PiecewisePolynomial``), at rest at both ends. UTF-8 (with or without
    a byte-order mark); lines starting with ``#`` are comments. Every cell is a finite number
    within its range (:data:`CSV_T_RANGE`, :data:`CSV_MAX_POSITION`), times increase by at
    least :data:`CSV_MIN_STEP_S`, and the spline is checked finite before it is used.
    """
    from scara_drake.base.numbers import parse_number

    path = Path(path)
    if path.is_dir():
        raise TrajectoryError(f"reference file {path} is a directory, not a CSV file")
    if not path.is_file():
        raise TrajectoryError(f"reference file not found: {path}")
    text = _read_csv_text(path)
    reader = csv.reader(io.StringIO(text, newline=""))
    rows = []
    try:
        for r in reader:
            rows.append((reader.line_num, r))
    except csv.Error as err:  # e.g. a field longer than the csv module's limit (128 KiB)
        raise TrajectoryError(f"{path}: line {reader.line_num} is not readable CSV: {err}") from None
    rows = [(n, r) for n, r in rows if r and not r[0].lstrip().startswith("#")]
    expected = list(_CSV_COLUMNS)
    if not rows or [c.strip() for c in rows[0][1]] != expected:
        got = ",".join(rows[0][1]) if rows else "an empty file"
        raise TrajectoryError(f"{path}: the header must be {','.join(expected)}, got {got[:80]!r}")
    body = rows[1:]
    if len(body) < 3:
        raise TrajectoryError(f"{path}: at least 3 rows of data are needed, got {len(body)}")
    data = np.empty((len(body), 5))
    for i, (line, r) in enumerate(body):
        if len(r) != 5:
            raise TrajectoryError(f"{path}: line {line} has {len(r)} values; every row needs 5 (t,q1,q2,q3,q4)")
        for j, cell in enumerate(r):
            lo, hi = CSV_T_RANGE if j == 0 else (-CSV_MAX_POSITION, CSV_MAX_POSITION)
            where = f"{path}: line {line}, column {expected[j]}"
            try:
                data[i, j] = parse_number(cell, where, lo, hi, error=TrajectoryError)
            except TrajectoryError as err:
                if len(cell) <= 40:
                    raise
                raise TrajectoryError(f"{where}: a value of {len(cell)} characters ({cell[:16]!r}...) is not a "
                                      f"number within [{lo:g}, {hi:g}]") from err.__cause__
    steps = np.diff(data[:, 0])
    if np.any(steps < CSV_MIN_STEP_S):
        k = int(np.argmax(steps < CSV_MIN_STEP_S))
        raise TrajectoryError(f"{path}: line {body[k + 1][0]}: time {data[k + 1, 0]:g} s must be at least "
                              f"{CSV_MIN_STEP_S:g} s after the previous row's {data[k, 0]:g} s (strictly increasing)")
    trajectory = PolynomialTrajectory(path.stem, data[:, 0], data[:, 1:], description=f"from {path.name}")
    t = np.concatenate([data[:, 0], 0.5 * (data[1:, 0] + data[:-1, 0])])
    if not all(np.all(np.isfinite(a)) for a in trajectory.evaluate(t)):
        raise TrajectoryError(f"{path}: the spline through these rows is not finite (rows too close in time "
                              "for their change in position)")
    return trajectory


def resolve(reference) -> Trajectory:
    """A Trajectory from a name (``setpoint3`` or ``3``), a CSV path, or a Trajectory."""
    if isinstance(reference, Trajectory):
        return reference
    text = str(reference)
    if text.lower().endswith(".csv") or Path(text).is_file():
        return load_csv(text)
    return setpoint(text)
