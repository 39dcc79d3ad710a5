"""The estimator beyond its model class (issue #22): the adaptive force channel, the noise
variance estimated online, the adaptive gate, and the shaped start, each alone."""

from __future__ import annotations

import numpy as np
import pytest

from scara_drake.kernels.hinf_filter import winsorized_moment
from scara_drake.sim.closed_loop import build_closed_loop
from scara_drake.sim.start_shaping import StartShaping

SINE_J1 = [{"kind": "sine", "joint": 1, "amplitude": 2.0, "frequency_hz": 3.0}]


def _run(duration=2.0, **overrides):
    loop = build_closed_loop("robust_nominal", **overrides)
    sim = loop.create_simulator()
    sim.AdvanceTo(duration)
    return loop, loop.estimator.GetMyContextFromRoot(sim.get_context())


def test_winsorized_moment():
    """E[min(x^2, c^2)], x ~ N(0, 1): 1 without a cap, the known 0.9707 at 3 sigma."""
    assert winsorized_moment(50.0) == pytest.approx(1.0, abs=1e-12)
    x = np.random.default_rng(0).standard_normal(2_000_000)
    assert winsorized_moment(3.0) == pytest.approx(np.mean(np.minimum(x * x, 9.0)), rel=2e-3)


@pytest.mark.parametrize("noise_std", [1e-4, 1e-6])
def test_the_noise_variance_is_estimated_whatever_the_filter_is_told(noise_std):
    """Told 1e-10 (the noise is 1e-4 or 1e-6, variance 100x too small or 100x too large), the
    filter's variance after 2 s is the true one per channel: measured within 9 % (1.04, 0.997,
    1.08, 1.07 x the truth) for both; bound 20 %."""
    loop, context = _run(noise_std=noise_std, estimator={"R": 1e-10})
    estimated = loop.estimator.noise_variance(context)
    np.testing.assert_allclose(estimated, noise_std**2, rtol=0.2)


def test_the_force_channel_is_quiet_on_the_nominal_robot_and_opens_under_a_force():
    """lambda (the force noise's factor) stays 1 on the nominal robot (measured: 1 on every
    joint after 2 s, nothing gated), and a 2 N m sine on joint 1 drives joint 1's past 1e6
    (measured 3.9e11, the cap being 1e12) without gating a measurement."""
    loop, context = _run()
    assert np.all(loop.estimator.force_intensity_factor(context) == 1.0)
    loop, context = _run(disturbance=SINE_J1)
    assert loop.estimator.force_intensity_factor(context)[0] > 1e6
    assert loop.estimator.counters(context)["gated_measurements"] == 0


@pytest.mark.parametrize("seed", range(8))
def test_no_false_alarm_at_the_start_of_a_nominal_run(seed):
    """The force channel stays quiet through the start of the nominal run, whatever the noise
    sample: lambda = 1 on every joint every 20 ms of the first 0.6 s. Before the intensity
    waited for the noise estimate's first 200 samples, seed 7 sent joint 2's to its cap (1e12)
    in the first 0.25 s, and the run's second-half RMSE was 5.1e-6 against 1.9e-6."""
    loop = build_closed_loop("robust_nominal", reference="setpoint5", seed=seed)
    sim = loop.create_simulator()
    context = loop.estimator.GetMyContextFromRoot(sim.get_context())
    worst = 1.0
    for k in range(1, 31):
        sim.AdvanceTo(0.02 * k)
        worst = max(worst, float(loop.estimator.force_intensity_factor(context).max()))
    assert worst == 1.0


def test_the_force_estimate_follows_the_sine():
    """d_hat on joint 1 against the 2 N m, 3 Hz sine over the last second of 3 s: measured RMS
    of the difference 0.07 N m (3.5 % of the amplitude); bound 0.2 N m."""
    loop = build_closed_loop("robust_sine_joint1", duration_s=3.0)
    sim = loop.create_simulator()
    t, d = [], []
    port = loop.estimator.GetOutputPort("d_hat")
    for k in range(2000, 3000):
        sim.AdvanceTo(k * 1e-3)
        t.append(k * 1e-3)
        d.append(port.Eval(loop.estimator.GetMyContextFromRoot(sim.get_context()))[0])
    truth = 2.0 * np.sin(2 * np.pi * 3.0 * np.asarray(t))
    assert np.sqrt(np.mean((np.asarray(d) - truth) ** 2)) < 0.2


def _free_response(e0, de0, w, t):
    """The closed form: E = (e0 + (e0' + w e0) t) exp(-w t), with E' and E''."""
    t = np.asarray(t, float)[:, None]
    b = de0 + w * e0
    ex = np.exp(-w * t)
    return (e0 + b * t) * ex, (de0 - w * b * t) * ex, (-w * b - w * de0 + w * w * b * t) * ex


def test_the_shaping_is_the_free_response_of_the_damped_pair_at_every_period():
    """StartShaping's discrete pair (expm of the pair's matrix over Ts) against the closed form
    at the periods, with zero reference inputs: the offset handed over is E, E' and E''
    (measured: 4.2e-14 over 2,000 periods, the roundoff of
    expm and of 2,000 products; bound 1e-13)."""
    from pydrake.systems.analysis import Simulator

    e0, de0, w = np.array([0.1, -0.2, 0.01, 0.3]), np.array([0.0, 0.5, 0.0, -1.0]), 8.0
    shaping = StartShaping(e0, de0, w, 1e-3)
    context = shaping.CreateDefaultContext()
    shaping.GetInputPort("reference").FixValue(context, np.zeros(12))
    sim = Simulator(shaping, context)
    times = np.arange(0, 2001) * 1e-3
    E, dE, ddE = _free_response(e0, de0, w, times)
    worst = 0.0
    for k, t in enumerate(times):
        if t > 0:
            sim.AdvanceTo(t)
        x = shaping.GetOutputPort("x_ref").Eval(context)
        a = shaping.GetOutputPort("a_ref").Eval(context)
        worst = max(worst, np.abs(x[:4] - E[k]).max(), np.abs(x[4:] - dE[k]).max(), np.abs(a - ddE[k]).max())
    assert worst < 1e-13
    np.testing.assert_allclose(ddE + 2 * w * dE + w * w * E, 0.0, atol=1e-12)  # the oracle is the pair's


def test_the_shaped_reference_starts_where_the_robot_is():
    """The controller of the default loop is handed x_ref(0) + E(0) = x0 (it sees no initial
    error), the loggers the true reference; 3 s later the two agree to 1e-6 (E ~ exp(-24))."""
    loop = build_closed_loop("setpoint5", duration_s=3.0)
    shaping = [s for s in loop.diagram.GetSystems() if isinstance(s, StartShaping)]
    assert len(shaping) == 1
    sim = loop.create_simulator()
    root = sim.get_context()
    given = loop.controller.GetInputPort("x_ref").Eval(loop.controller.GetMyContextFromRoot(root))
    np.testing.assert_allclose(given[:4], loop.x0[0::2], atol=1e-12)
    true = loop.reference_source.GetOutputPort("x_ref").Eval(loop.reference_source.GetMyContextFromRoot(root))
    assert np.abs(true[:4] - loop.x0[0::2]).max() > 0.1
    sim.AdvanceTo(3.0)
    given = loop.controller.GetInputPort("x_ref").Eval(loop.controller.GetMyContextFromRoot(root))
    true = loop.reference_source.GetOutputPort("x_ref").Eval(loop.reference_source.GetMyContextFromRoot(root))
    assert np.abs(given - true).max() < 1e-6


def test_start_shaping_refuses_bad_input():
    with pytest.raises(Exception, match="start_wn"):
        StartShaping(np.zeros(4), np.zeros(4), 0.0)
    with pytest.raises(Exception, match="finite"):
        StartShaping(np.array([np.nan, 0, 0, 0]), np.zeros(4), 8.0)


@pytest.mark.parametrize("w,Ts", [(8.0, 1e-3), (40.0, 1e-3), (3.0, 2e-2), (200.0, 5e-3)])
def test_the_shaping_transition_is_the_pairs_matrix_exponential(w, Ts):
    """The closed form of expm(A Ts) StartShaping uses (no scipy in a run) against scipy's
    expm: measured at most 3.9e-16 here (w 200 rad/s, Ts 5 ms; relative to the largest
    entry); bound 2e-15."""
    import scipy.linalg

    shaping = StartShaping(np.zeros(4), np.zeros(4), w, Ts)
    Ad = shaping.GetSubsystemByName("shaped_reference").A()
    eye, zero = np.eye(4), np.zeros((4, 4))
    A = np.block([[zero, eye], [-w * w * eye, -2.0 * w * eye]])
    expected = scipy.linalg.expm(A * Ts)
    assert np.abs(Ad - expected).max() <= 2e-15 * np.abs(expected).max()
