"""The robustness suite (issue #22): its cases are packaged scenarios, its figures are what the
issue names, Drake's InverseDynamicsController is a controller of the loop, the command runs."""

import json

import numpy as np
import pytest

from scara_drake.base.errors import ConfigError, ScenarioError
from scara_drake.sim.closed_loop import build_closed_loop
from scara_drake.sim.scenario import Scenario, packaged_scenarios
from scara_drake.sim.simulate import simulate
from scara_drake.studies import robustness


def test_every_case_is_a_packaged_scenario():
    packaged = packaged_scenarios()
    for case in robustness.CASES:
        assert case.scenario in packaged, case.scenario
        sc = robustness.case_scenario(case, Scenario(), "setpoint5", "hinf", {})
        assert sc.reference == "setpoint5" and sc.duration_s == packaged[case.scenario].duration_s
    sine = robustness.case_scenario(robustness.CASES[3], Scenario(), "setpoint3", "pd", {})
    assert sine.disturbance[0].amplitude == 2.0


def test_plan_runs_each_case_with_and_without_noise_and_the_anchor_once():
    keyed = robustness.plan(["hinf", "drake-idc ki 0"], Scenario(), robustness.CASES[:2], ("setpoint3",))
    keys = [k for k, _ in keyed]
    assert ("hinf", "nominal", "setpoint3", True) in keys and ("hinf", "nominal", "setpoint3", False) in keys
    assert ("drake-idc ki 0", "nominal", "setpoint3", False) not in keys  # the true state: noise does not matter
    quiet = dict(keyed)[("hinf", "m2 +5 %", "setpoint3", False)].scenario
    assert quiet.noise_std == 0.0 and quiet.robot.scale == {"m2": 1.05}


def _fake(t, e_quill, u, rejected=0.0):
    x = np.zeros((len(t), 8))
    x[:, 4] = e_quill
    return {"series": {"t": t, "x": x, "x_ref": np.zeros_like(x), "u": u},
            "metrics": {"finite": True, "measurements": {"rejected_or_gated_share": rejected}, "counters": {},
                        "config": {"Ts": 1e-3}}}


def test_case_figures_measure_the_window_and_the_torque_noise():
    t = np.arange(1000) * 5e-3  # 5 s, every 5th sample
    e = np.where(t >= 2.5, 1e-4, 1.0)  # large in the first half: the window is the second
    u = np.zeros((1000, 4))
    noisy_u = u.copy()
    noisy_u[:, 2] = 0.5 * np.sign(np.sin(np.arange(1000)))
    f = robustness.case_figures(robustness.CASES[0], _fake(t, e, noisy_u, 0.001), _fake(t, e, u))
    assert f["worst_rmse"] == pytest.approx(1e-4) and f["max_error"] == pytest.approx(1e-4)
    assert f["torque_noise_rms"] == pytest.approx(0.5, rel=0.01) and f["rejected_share"] == 0.001
    pickup = robustness.CASES[6]
    assert pickup.window == (7.0, 8.0)
    t8 = np.arange(1600) * 5e-3
    g = robustness.case_figures(pickup, _fake(t8, np.where(t8 >= 7.0, 2e-5, 3e-3), np.zeros((1600, 4))), None)
    assert g["worst_rmse"] == pytest.approx(2e-5) and g["peak_quill_error_m"] == pytest.approx(3e-3)


def test_drake_idc_runs_on_the_true_state_sampled_at_ts():
    """The anchor: Drake's InverseDynamicsController wired to the station's [q; v] state, no
    filter. On setpoint1 (a hold; the model is exact, gravity compensated by the inverse
    dynamics) it converges: measured 6.8e-9 after 2 s. With ki = 100 the loop s^3 + 20 s^2 +
    100 s + 100 has a slow pole (-1.33 rad/s): the integral of the start still unwinds at 2 s
    (measured 1.5e-3 on the quill)."""
    loop = build_closed_loop(Scenario(reference="setpoint1", duration_s=2.0, controller="drake-idc"))
    assert loop.estimator is None
    r = simulate(loop.scenario, figures=False)
    assert np.abs(r.x - r.x_ref)[-100:, ::2].max() < 1e-6
    assert not r.has_lyapunov and r.metrics()["finite"]
    with_integral = simulate(loop.scenario.replace(controller_options={"ki": 100.0}), figures=False)
    assert 1e-4 < np.abs(with_integral.x - with_integral.x_ref)[-100:, 4].max() < 1e-2
    assert np.roots([1, 20, 100, 100]).real.max() == pytest.approx(-1.33, abs=0.01)
    with pytest.raises(ConfigError, match="kp = -1"):
        build_closed_loop(loop.scenario.replace(controller_options={"kp": -1.0}))


def test_bad_controllers_and_cases_are_refused():
    with pytest.raises(ScenarioError, match="unknown controller 'nope'"):
        robustness.check_controllers("hinf,nope")
    with pytest.raises(ConfigError, match="'robust_nope'"):
        robustness.run_robustness("/nonexistent/never", ["hinf"], cases=["robust_nope"])


def test_the_ablations_remove_one_part_each():
    """Each ablation label is the default with one part removed: its scenario differs from the
    default's in that part only."""
    from scara_drake.sim.scenario import Scenario

    base = Scenario()
    case = robustness.CASES[0]
    def scenario(label):
        name, options, fields = robustness.controller_spec(label)
        return robustness.case_scenario(case, base, "setpoint3", name, options, fields=fields)

    default = scenario("hinf")
    assert robustness.check_controllers(",".join(robustness.ABLATIONS)) == list(robustness.ABLATIONS)
    for label in robustness.ABLATIONS:
        sc = scenario(label)
        a, b = sc.to_dict(), default.to_dict()
        changed = {k for k in set(a) | set(b) if a.get(k) != b.get(k)}
        assert len(changed) == 1, (label, changed)


def test_the_command_writes_the_table(tmp_path, cli_process):
    """Two cases, two controllers, --quick, no Monte Carlo: the files, the table, the verdicts."""
    out = tmp_path / "r"
    proc = cli_process("robustness", "--quick", "--out", out, "--controllers", "hinf,drake-idc ki 100",
                       "--cases", "robust_nominal,robust_sine_joint1", "--montecarlo-runs", "0")
    assert proc.code == 0, proc.err
    summary = json.loads((out / "robustness.json").read_text())
    assert set(summary["table"]) == {"nominal", "2 N m sine at 3 Hz on joint 1"}
    row = summary["table"]["2 N m sine at 3 Hz on joint 1"]
    assert row["hinf"]["worst_rmse"] > 0 and row["drake-idc ki 100"]["torque_noise_rms"] == 0.0
    assert summary["verdicts"]["nominal"]["target"] == 2e-6
    assert "| nominal |" in (out / "robustness.md").read_text() and (out / "robustness.png").is_file()
    assert "target  met" in proc.out
