"""The H-infinity claim as a check that can fail (issue #23): scara_drake/studies/hinf_norms.py and
`scara-drake attenuation`."""

from __future__ import annotations

import numpy as np
import pytest

from scara_drake.sim.scenario import Scenario
from scara_drake.studies.hinf_norms import check, hinf_norm_continuous, hinf_norm_discrete


def _sweep(A, B, C, omegas):
    return max(np.linalg.svd(C @ np.linalg.solve(1j * w * np.eye(len(A)) - A, B), compute_uv=False)[0]
               for w in omegas)


def test_the_continuous_norm_against_closed_forms_and_a_sweep():
    """1/(s + a): 1/a at 0 rad/s; a lightly damped pair: its resonance peak 1/(2 zeta sqrt(1 -
    zeta^2)) / wn^2 at wn sqrt(1 - 2 zeta^2); a random stable 6-state system against a dense sweep
    (the bisection is an upper bound within 1e-6, the sweep a lower bound)."""
    norm, peak = hinf_norm_continuous(np.array([[-2.0]]), np.array([[1.0]]), np.array([[1.0]]))
    assert norm == pytest.approx(0.5, rel=1e-5) and peak == pytest.approx(0.0, abs=1e-9)
    wn, zeta = 3.0, 0.05
    A = np.array([[0.0, 1.0], [-wn**2, -2 * zeta * wn]])
    norm, peak = hinf_norm_continuous(A, np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]]))
    assert norm == pytest.approx(1 / (2 * zeta * np.sqrt(1 - zeta**2)) / wn**2, rel=1e-5)
    assert peak == pytest.approx(wn * np.sqrt(1 - 2 * zeta**2), rel=1e-3)
    rng = np.random.default_rng(3)
    M = rng.normal(size=(6, 6))
    A = M - (np.abs(np.linalg.eigvals(M).real).max() + 0.3) * np.eye(6)
    B, C = rng.normal(size=(6, 2)), rng.normal(size=(3, 6))
    norm, _ = hinf_norm_continuous(A, B, C)
    swept = _sweep(A, B, C, np.concatenate([[0.0], np.logspace(-3, 3, 20000)]))
    assert swept <= norm * (1 + 1e-6) and norm <= swept * (1 + 1e-3)


def test_the_sampled_norm_tends_to_the_continuous_one():
    """The pair above sampled at 1 ms (zero-order hold): within 0.3 % of the continuous norm."""
    from scara_drake.studies.hinf_norms import _discretize

    wn, zeta = 3.0, 0.05
    A = np.array([[0.0, 1.0], [-wn**2, -2 * zeta * wn]])
    Phi, Gam = _discretize(A, np.array([[0.0], [1.0]]), 1e-3)
    norm_d, _ = hinf_norm_discrete(Phi, Gam, np.array([[1.0, 0.0]]), 1e-3)  # Gam = int e^As ds B
    assert norm_d == pytest.approx(hinf_norm_continuous(A, np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]]))[0],
                                   rel=3e-3)


def test_the_check_on_hinf_holds_with_the_true_state_and_through_the_filter():
    """The default at 30 rad/s, 4 points per reference (32 points): the design channel's norm
    is at most 64.5 with the true state against rho = 81.18 (the design's guarantee), and 73.8
    through the filter (73.0 with 12 points): the filter's process noise was chosen for it
    (make_estimator; the previous (1e-10, 1e-6) gave 95.3, 17 % over rho). Bound 0.95 rho =
    77.1: 4 % above the measured value. The force channel enters the linearization at its quiet
    intensity (lambda = 1)."""
    r = check(Scenario(), "hinf", points=4, sine=False)
    assert r["holds_state_feedback"] and not r["failed_points"]
    assert r["hinf_norm_design_channel_state_feedback"] < 0.8 * r["rho"]
    assert r["holds"] and r["hinf_norm_design_channel"] < 0.95 * r["rho"]


def test_the_check_fails_on_a_slow_filter_and_below_rho_min():
    """It can fail: the paper's 8-state filter told R = 1e-3 (the noise variance is 1e-10) gives
    the loop a norm of 113.6 against rho = 32.3 (the state-feedback design alone: 24.7); a rho of
    10, below rho_min (17.9 at mid-range), has no stabilizing solution at any point."""
    slow = check(Scenario().replace(estimator={"R": 1e-3}), "hinf-nominal", points=4, sine=False)
    assert slow["holds_state_feedback"] and not slow["holds"]
    assert slow["hinf_norm_design_channel"] > 2 * slow["rho"]
    low = check(Scenario().replace(controller_options={"rho": 10.0}), "hinf-nominal", points=2, sine=False)
    assert not low["holds"] and len(low["failed_points"]) == 16 and not low["points"]


def test_the_command_exit_code_is_the_verdict(cli, tmp_path):
    import json

    done = cli("attenuation", "--out", str(tmp_path / "ok"), "--points", "2", "--no-sine",
               "--references", "setpoint3")
    assert done.code == 0, done.err
    data = json.loads((tmp_path / "ok" / "attenuation.json").read_text())
    assert {"gamma2", "rho2", "holds", "hinf_norm_design_channel", "hinf_norm_torque_channel"} - {"gamma2"} <= set(data)
    refused = cli("attenuation", "--out", str(tmp_path / "bad"), "--points", "1")
    assert refused.code == 2 and "--points 1" in refused.err and "Traceback" not in refused.err


def test_the_torque_channel_option_states_its_own_rho_min():
    """channel='torque': w a generalized force (L = the velocity rows, acceleration-normalized),
    rho = 1.2 x its smallest feasible value at mid-range. Measured rho_min = 1.0 (u can cancel
    such a w one for one, so no design gets below 1), rho = 1.2; the paper's channel (L = I):
    rho_min 17.9 (hinf-nominal) and 44.9 (hinf, 30 rad/s). Through the filter the torque design
    misses its rho (1.275 against 1.2 for hinf-nominal, 4 points per reference)."""
    r = check(Scenario().replace(controller_options={"channel": "torque"}), "hinf-nominal", points=4, sine=False)
    assert r["channel"] == "torque" and r["rho_min_mid_range"] == pytest.approx(1.0, rel=2e-3)
    assert r["rho"] == pytest.approx(1.2 * r["rho_min_mid_range"], rel=1e-9)
    assert r["hinf_norm_design_channel_state_feedback"] < r["rho"] < r["hinf_norm_design_channel"]
    states = check(Scenario(), "hinf-nominal", points=2, sine=False)
    assert states["channel"] == "states" and states["rho_min_mid_range"] == pytest.approx(17.9, rel=2e-3)
