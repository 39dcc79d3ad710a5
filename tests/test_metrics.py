"""Metrics with a meaning (issue #11, item 7): the convergence time is the settling from the
initial offset up to the reference's first step, and each step has its own settling time;
an error that never settles reads None, not the run's length."""

import numpy as np
import pytest

from scara_drake.robot.reference import setpoint
from scara_drake.sim.metrics import compute_metrics, convergence_times, settling_times

T = np.arange(0.0, 10.0, 1e-3)


def test_settling_of_an_exponential_by_hand():
    e = (0.5 * np.exp(-T / 0.2))[:, None]  # band: 5 % of 0.5 = 0.025, reached at 0.2 ln 20
    (settled,) = settling_times(T, e)
    assert settled == pytest.approx(0.2 * np.log(20.0), abs=1e-3)


def test_a_later_excursion_does_not_move_the_convergence_time():
    """The old definition (the last exit from the band) reported the excursion at 6 s; the
    convergence from the initial offset is measured up to the first step at 5 s, and the
    excursion is the step's own settling."""
    e = 0.5 * np.exp(-T / 0.2)
    bump = (T >= 5.0) & (T < 5.3)
    e[bump] += 0.1 * np.exp(-(T[bump] - 5.0) / 0.05)
    (converged,) = convergence_times(T, e[:, None], events=[5.0])
    assert converged == pytest.approx(0.2 * np.log(20.0), abs=1e-3)
    (after_step,) = settling_times(T, e[:, None], 5.0, None)
    assert after_step == pytest.approx(0.05 * np.log(20.0), abs=2e-3)  # 5 % of the step's own peak


def test_never_settling_is_none():
    e = np.sin(2 * np.pi * T)[:, None]  # a steady oscillation never stays in a 5 % band
    assert settling_times(T, e) == [None]
    assert settling_times(T, np.zeros((len(T), 1))) == [0.0]  # always inside: settled at once


def test_the_metrics_dictionary_has_the_step_settling():
    x_ref = np.zeros((len(T), 8))
    x = x_ref.copy()
    x[:, 0] = 0.3 * np.exp(-T / 0.1)
    m = compute_metrics(T, x, x, x_ref, np.ones((len(T), 4)), events=setpoint("setpoint3").events())
    assert m["settling_after_steps_s"]["steps_s"] == [2.0, 4.0, 6.0, 8.0]
    assert m["convergence_time_s"]["x1"] == pytest.approx(0.1 * np.log(20.0), abs=1e-3)
    assert m["convergence_time_s"]["x3"] == 0.0
    assert m["settling_after_steps_s"]["x1"] == [0.0, 0.0, 0.0, 0.0]
