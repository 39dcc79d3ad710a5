"""A run says when it degraded (health.py), and checks the H-infinity bound of eq. (100) on
itself (attenuation.py); a frozen sensor is injected, detected and counted."""

import numpy as np
import pytest

from scara_drake.base.state import join
from scara_drake.robot.model import ScaraModel
from scara_drake.sim.attenuation import attenuation, mismatch
from scara_drake.sim.faults import parse_fault
from scara_drake.sim.health import MAX_MEASUREMENT_SHARE, assess
from scara_drake.sim.simulate import simulate


# ---------------------------------------------------------------- health
def test_a_clean_run_is_not_degraded():
    counters = {"controller_updates": 5000, "controller_saturated_updates": 10, "kf_gated_measurements": 5}
    health = assess(counters, 5000)
    assert health == {"degraded": False, "reasons": [], "measurements": health["measurements"]}
    assert health["measurements"]["rejected_or_gated_share"] == pytest.approx(1e-3)  # exactly the limit


@pytest.mark.parametrize("counters,reason", [
    ({"controller_riccati_failures": 1}, "1 periods without a Riccati solution"),
    ({"kf_gated_measurements": 6}, "6 of 5000 samples had a measurement rejected or gated (0.12% > 0.1%)"),
    ({"kf_frozen_measurements": 3, "kf_rejected_measurements": 3}, "a frozen sensor: 3 samples"),
    ({"controller_saturated_updates": 51}, "clamped in 1.0% of the periods"),
    ({"controller_rho_backoffs": 600}, "rho was relaxed in 12.0% of the periods"),
    ({"joint3_at_limit_updates": 4000}, "joint 3 rested on a stop 80.0% of the time"),
    ({"actuator1_limited_updates": 487}, "actuator 1 delivered less than commanded in 9.7%"),
    ({"controller_nonfinite_outputs": 2}, "2 non-finite controller outputs"),
    ({"kf_resets": 1}, "the filter restarted 1 times"),
])
def test_each_degradation_is_named(counters, reason):
    health = assess({"controller_updates": 5000, **counters}, 5000)
    assert health["degraded"] and any(reason in r for r in health["reasons"]), health["reasons"]


def test_the_measurement_limit_is_the_issues():
    assert MAX_MEASUREMENT_SHARE == 1e-3  # issue #11: <= 0.1 % of the measurements on any run


def test_a_frozen_sensor_is_injected_detected_and_reported(cli, tmp_path):
    """freeze:joint=2:t=1..1.5 repeats joint 2's reading of t = 1 s for 501 samples; the filter
    detects it after 20 identical samples and rejects the rest (481), the run is degraded."""
    f = parse_fault("freeze:joint=2:t=1..1.5")
    assert (f.kind, f.joint, f.t0, f.t1) == ("freeze", 1, 1.0, 1.5) and parse_fault(f.describe()) == f
    r = simulate("setpoint2", duration_s=2.0, faults=["freeze:joint=2:t=1..1.5"])
    m = r.metrics()
    assert m["counters"]["kf_frozen_measurements"] == 481
    assert m["degraded"] and any("frozen sensor" in reason for reason in m["degraded_reasons"])
    assert np.all(np.isfinite(r.u))
    code = cli("simulate", "--reference", "setpoint2", "--duration", "1.6", "--fault", "freeze:joint=2:t=1..1.5",
               "--out", tmp_path / "run")
    assert code.code == 0 and "warning: this run degraded:" in code.err and "frozen sensor" in code.err


# ---------------------------------------------------------------- eq. (100)
def test_the_mismatch_of_a_payload_at_rest_is_its_weight(model, params):
    """At rest, holding the true robot with u = G_true, the true acceleration is 0 and the
    nominal model's is M^-1 (G_true - G_nominal): the mismatch torque is the payload's weight
    on the quill, -2 kg x g, and nothing on the other joints."""
    true = ScaraModel(params.with_payload(2.0))
    q = np.array([0.3, 0.8, 0.1, 0.2])
    x = join(q, np.zeros(4))[None, :]
    d, tau = mismatch(x, true.gravity(q)[None, :], model, true)
    np.testing.assert_allclose(tau[0], [0.0, 0.0, -2.0 * params.g, 0.0], atol=1e-12)
    np.testing.assert_allclose(d[0], -model.mass_matrix_inverse(q) @ (true.gravity(q) - model.gravity(q)),
                               rtol=1e-12, atol=1e-15)


def test_the_ratio_is_eq_100_by_hand(model):
    """No model mismatch: w is the noise alone; gamma^2 = (2 V(T) - 2 V(0) + int e'Qe) / int |n|^2."""
    rng = np.random.default_rng(3)
    n, Ts = 200, 1e-3
    t = np.arange(n) * Ts
    x = rng.normal(size=(n, 8)) * 1e-3
    x_ref = np.zeros((n, 8))
    u = np.tile(model.gravity(x[0, 0::2]), (n, 1))
    V = np.linspace(1.0, 1.5, n) * 1e-9  # V grows a little: gamma^2 > 0
    Q = np.diag(np.arange(1.0, 9.0))
    noise = rng.normal(size=(n, 4)) * 1e-5
    out = attenuation(t, x, x_ref, u, V, Q, 3.0, model, model, noise, windows={"all": (0.0, n * Ts)})["all"]
    eQe = sum(xi @ Q @ xi for xi in x) * Ts
    expected = (2 * V[-1] - 2 * V[0] + eQe) / ((noise**2).sum() * Ts)
    assert out["gamma2"] == pytest.approx(expected, rel=1e-12)
    assert out["integral_w2_model"] == 0.0 and out["rho2"] == 9.0
    assert "holds" not in out and out["margin"] == pytest.approx(9.0 / expected)  # terms, no verdict (#23)


def test_attenuation_in_blocks_equals_it_at_once():
    """The per-sample terms are computed in blocks (memory flat in the run's length); any
    block size gives the result of the whole run at once, on a perturbed robot (model
    mismatch) with noise: to round-off (measured <= 4e-16 relative per sample; numpy's
    einsum sums in another order on other shapes), asserted 1e-13 on every number."""
    rng = np.random.default_rng(4)
    n, Ts = 2500, 1e-3
    t = np.arange(n) * Ts
    x = join(rng.uniform(0.1, 0.5, (n, 4)), rng.normal(0, 0.3, (n, 4)))
    x_ref = x + rng.normal(0, 1e-4, (n, 8))
    u = rng.normal(0, 5, (n, 4))
    V = np.linspace(1.0, 1.5, n) * 1e-9
    nominal = ScaraModel()
    true = ScaraModel(nominal.params.with_payload(1.0))
    noise = rng.normal(size=(n, 4)) * 1e-5
    args = (t, x, x_ref, u, V, np.diag(np.arange(1.0, 9.0)), 3.0, nominal, true, noise)
    at_once = attenuation(*args, block=n)
    assert at_once["run"]["integral_w2_model"] > 0
    for block in (1, 7, 1000):
        blocks = attenuation(*args, block=block)
        for window, terms in at_once.items():
            for key, value in terms.items():
                assert blocks[window][key] == (value if isinstance(value, bool) else pytest.approx(value, rel=1e-13))


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["hinf-parameters", "hinf-nominal"])
def test_the_runs_eq_100_ratio_is_no_verdict(controller):
    """Why metrics.json carries eq. (100)'s terms without a verdict (issue #23): over a whole run
    from the reference's start, 2 V(t0) outweighs everything that follows, so the ratio is
    negative whatever the disturbance (measured -73.2 (m2 +60 %) and -2.16 (2 kg) for
    hinf-parameters, -81.7 and -1.87 for hinf-nominal): a 'holds' would be decided by the
    initial error. The claim is checked by tests/test_attenuation_check.py instead."""
    for robot in ({"scale": {"m2": 1.6}}, {"payload_kg": 2.0}):
        a = simulate("setpoint3", duration_s=5.0, controller=controller, figures=False, robot=robot).metrics()
        run = a["attenuation"]["run"]
        assert "holds" not in run
        assert run["two_V_start"] > run["integral_eQe"] + run["two_V_end"] and run["gamma2"] < 0, (robot, run)
