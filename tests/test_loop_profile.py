"""The loop profiler (scara_drake/perf/loop_profile.py): exclusive times, undone patches, and runs
that are the uninstrumented loop's, bit for bit."""

import numpy as np
import pytest

from scara_drake.kernels import compiled
from scara_drake.perf.loop_profile import KERNEL_ROWS, REST, ROWS, CallbackClock, _callbacks, instrumented, profile_loop
from scara_drake.sim.closed_loop import build_closed_loop


class FakeClock:
    """perf_counter_ns that advances only when told: times are exact."""

    def __init__(self):
        self.now = 0

    def __call__(self):
        return self.now


def test_a_nested_call_is_charged_to_itself_not_to_its_caller():
    fake = FakeClock()
    clock = CallbackClock(clock=fake)

    def kernel():
        fake.now += 7

    timed_kernel = clock.wrap("kernel", kernel)

    def outer():
        fake.now += 3
        timed_kernel()
        fake.now += 5
        return "value"

    timed_outer = clock.wrap("outer", outer)
    assert timed_outer() == "value" and timed_outer() == "value"
    assert clock.own_ns == {"kernel": 14, "outer": 16}
    assert clock.calls == {"kernel": 2, "outer": 2}


def test_a_raising_call_is_still_timed_and_leaves_the_stack_balanced():
    fake = FakeClock()
    clock = CallbackClock(clock=fake)

    def fails():
        fake.now += 2
        raise ValueError("bad")

    with pytest.raises(ValueError, match="bad"):
        clock.wrap("fails", fails)()
    assert clock.own_ns["fails"] == 2 and clock._inner == []


def test_every_per_sample_kernel_has_a_row():
    """The kernels the systems call per sample (the others run at build time) are timed."""
    assert set(KERNEL_ROWS) == {"kf_step", "hinf_step", "hinf_output", "acceleration_law_step"}
    assert set(KERNEL_ROWS) <= set(compiled.ENTRY_POINTS) and set(KERNEL_ROWS.values()) <= set(ROWS)


def test_instrumentation_is_undone_and_does_not_change_the_run():
    before = [cls.__dict__[name] for cls, name, _ in _callbacks()]
    kernels = dict(vars(compiled.kernels()))
    plain = build_closed_loop("setpoint3", controller="hinf", noise_std=1e-5)
    clock = CallbackClock()
    with instrumented(clock):
        timed = build_closed_loop("setpoint3", controller="hinf", noise_std=1e-5)
    assert [cls.__dict__[name] for cls, name, _ in _callbacks()] == before and vars(compiled.kernels()) == kernels
    logs = []
    for loop in (plain, timed):
        simulator = loop.create_simulator()
        simulator.AdvanceTo(0.05)
        logs.append(loop.loggers["all"].FindLog(simulator.get_context()).data())
    assert np.array_equal(logs[0], logs[1])
    assert all(clock.calls[row] > 0 for row in ROWS[:-1])  # the timed loop ran through the wrappers


@pytest.mark.parametrize("controller", ["hinf", "computed-torque"])
def test_profile_rows_add_up_and_count_one_call_per_sample(controller):
    r = profile_loop("setpoint3", controller, duration=0.1, noise_std=1e-5)
    us = r["us_per_sample"]
    assert set(us) == set(ROWS)
    assert sum(us.values()) == pytest.approx(r["total_us_per_sample"], rel=1e-12)
    assert all(us[row] > 0 for row in ROWS)  # the rest included: Drake integrates the plant
    # one call per 1 ms sample (the sample at t = 0.1 s is the 101st); the filter's kernel once,
    # through the posterior port, although the filter's update and the controller both read it
    for row, calls in r["calls_per_sample"].items():
        assert calls == pytest.approx(1.0, abs=0.011), row
    assert REST not in r["calls_per_sample"]
    # plant, SceneGraph, sensor, command, 5 joint-stop primitives; filter,
    # controller, trajectory source, 2 gains, the estimate's Demultiplexer, the log's Multiplexer and sink
    # + the shaped start's 4 (offset source, its split, two adders) where the controller has one
    assert r["leaf_systems"] == (19 if controller == "hinf" else 17)  # + the shaped start's 2
