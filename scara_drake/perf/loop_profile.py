"""Where a closed loop's sample goes: the time inside each Python callback of its systems,
inside the kernels they call, and the rest (Drake's C++), from one instrumented run.

:func:`profile_loop` builds the loop with its callbacks wrapped by a :class:`CallbackClock`
(the wrapping is undone once the systems are built: they keep the wrapped callbacks, nothing
else sees them), simulates it and reports, per sample, each callback's own time (less the
callbacks and kernels it calls: the filter's ``posterior`` evaluates the sensor's ``y``) and
the remainder: integration, the events, the C++ primitives and Drake's cache invalidation.
A timer adds ~0.2 us per call (two ``perf_counter_ns`` and a list append).

This answers what a speed target needs (issue #13): the Python side is a few callbacks per
sample whose cost is mostly the call and its port accessors, and Drake charges every leaf
system in the diagram per sample, idle or not (~1 us on a 2-core AMD EPYC; ``scara-drake
bench`` measures both on the machine it runs on).
"""

from __future__ import annotations

import time
from contextlib import contextmanager

#: the per-sample kernels (of :func:`scara_drake.kernels.compiled.kernels`) -> the row they are timed in
KERNEL_ROWS = {"kf_step": "filter kernel", "hinf_step": "controller kernel", "hinf_output": "controller kernel",
               "acceleration_law_step": "controller kernel"}
#: every row, in the order of a sample
ROWS = ("sensor y (Python)", "filter posterior (Python, less sensor and kernel)", "filter kernel",
        "filter update (Python)", "controller update (Python, less its kernel)", "controller kernel",
        "Drake and the rest (C++: integration, events, primitives, invalidation)")
REST = ROWS[-1]


def _callbacks():
    """(class, method, row) of the Python callbacks a loop runs per sample."""
    from scara_drake.control.held_torque import HeldTorqueController
    from scara_drake.estimation.hinf_kalman_filter import HinfKalmanFilter
    from scara_drake.sim.sensor import PositionSensor

    return [(PositionSensor, "_calc_y", ROWS[0]), (HinfKalmanFilter, "_calc_posterior", ROWS[1]),
            (HinfKalmanFilter, "_update", ROWS[3]), (HeldTorqueController, "_update", ROWS[4])]


class CallbackClock:
    """Own (exclusive) time and calls per row of the callables it wraps: a wrapped call that
    runs inside another charges its time to itself, not to the caller."""

    def __init__(self, clock=time.perf_counter_ns):
        self.clock = clock
        self.own_ns: dict[str, int] = {}
        self.calls: dict[str, int] = {}
        self._inner: list[int] = []  # per open call: the time its wrapped callees took

    def wrap(self, row: str, fn):
        self.own_ns.setdefault(row, 0)
        self.calls.setdefault(row, 0)
        clock, inner, own, calls = self.clock, self._inner, self.own_ns, self.calls

        def timed(*args):
            inner.append(0)
            start = clock()
            try:
                return fn(*args)
            finally:
                elapsed = clock() - start
                own[row] += elapsed - inner.pop()
                calls[row] += 1
                if inner:
                    inner[-1] += elapsed

        return timed


@contextmanager
def instrumented(clock: CallbackClock):
    """Systems built inside take their callbacks and kernels wrapped by ``clock`` (the systems
    take their kernels from :func:`scara_drake.kernels.compiled.kernels` when they are built)."""
    from scara_drake.kernels.compiled import kernels

    saved = [(cls, name, cls.__dict__[name]) for cls, name, _ in _callbacks()]
    namespace = kernels()
    plain = {name: getattr(namespace, name) for name in KERNEL_ROWS}
    try:
        for cls, name, row in _callbacks():
            setattr(cls, name, clock.wrap(row, cls.__dict__[name]))
        for name, fn in plain.items():
            setattr(namespace, name, clock.wrap(KERNEL_ROWS[name], fn))
        yield clock
    finally:
        for name, fn in plain.items():
            setattr(namespace, name, fn)
        for cls, name, fn in saved:
            setattr(cls, name, fn)


def leaf_systems(system) -> int:
    """The number of LeafSystems in ``system`` (a Diagram's, recursively)."""
    if hasattr(system, "GetSystems"):
        return sum(leaf_systems(child) for child in system.GetSystems())
    return 1


def profile_loop(scenario="setpoint3", controller: str = "hinf", duration: float = 3.0, **overrides) -> dict:
    """One instrumented run of ``duration`` s: ``{"us_per_sample": {row: us}, "calls_per_sample":
    {row: calls}, "total_us_per_sample", "leaf_systems"}``; the rows are :data:`ROWS` (those the
    loop does not run are absent), the rest is the total less the timed rows."""
    from scara_drake.sim.closed_loop import build_closed_loop

    clock = CallbackClock()
    with instrumented(clock):
        loop = build_closed_loop(scenario, controller=controller, duration_s=duration, **overrides)
    simulator = loop.create_simulator()
    start = time.perf_counter_ns()
    simulator.AdvanceTo(duration)
    total = time.perf_counter_ns() - start
    samples = round(duration / loop.Ts)
    us = {row: clock.own_ns[row] / samples / 1e3 for row in ROWS if clock.calls.get(row)}
    us[REST] = total / samples / 1e3 - sum(us.values())
    return {"us_per_sample": us, "calls_per_sample": {row: clock.calls[row] / samples for row in us if row != REST},
            "total_us_per_sample": total / samples / 1e3, "leaf_systems": leaf_systems(loop.diagram)}
