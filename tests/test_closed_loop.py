"""The closed loop: plant + sensor + H-inf KF + H-inf controller on the 8 setpoint tests,
simulate() outputs, reproducibility and the CLI (issue #3, items 6-9).

Bounds come from measured runs (noise 1e-5, seed 0, 10 s, the default hinf controller and its
parameter-estimating filter); the worst measured value over the 8 tests is quoted beside each bound.
"""

import json
import os

import numpy as np
import pytest

from scara_drake.robot.reference import setpoint_names
from scara_drake.sim.closed_loop import build_closed_loop
from scara_drake.sim.simulate import simulate

POS, VEL = [0, 2, 4, 6], [1, 3, 5, 7]


@pytest.fixture(scope="module")
def runs():
    return {name: simulate(name, noise_std=1e-5, seed=0) for name in setpoint_names()}


@pytest.mark.slow
@pytest.mark.parametrize("name", setpoint_names())
def test_tracking_converges_on_every_setpoint(runs, name):
    r = runs[name]
    m = r.metrics()
    assert m["finite"]
    e = np.abs(r.x - r.x_ref)
    assert e[0].max() > 0.05  # each test starts off its reference
    half = len(r.t) // 2
    # 2nd-half RMSE: measured max 4.3e-6 (positions), 1.4e-4 (velocities), in setpoint6
    assert np.sqrt(np.mean(e[half:, POS] ** 2, axis=0)).max() < 2e-5
    assert np.sqrt(np.mean(e[half:, VEL] ** 2, axis=0)).max() < 5e-4
    # the largest error of the last second: measured <= 3.5e-6 rad
    assert e[-1000:, POS].max() < 1e-4
    # convergence time (metrics.py definition): measured 0.56 - 0.65 s
    assert max(m["convergence_time_s"].values()) < 3.0
    counters = m["counters"]
    assert counters["controller_riccati_failures"] == 0
    # saturation: measured 0, except 8 of 10,000 updates on setpoint5 (its large initial
    # offset); the health check's limit is 1 %, this is 0.1 %
    assert counters["controller_saturated_updates"] <= 1e-3 * len(r.t)
    assert counters["controller_updates"] == len(r.t)


@pytest.mark.slow
@pytest.mark.parametrize("name", setpoint_names())
def test_filter_estimates_are_accurate(runs, name):
    m = runs[name].metrics()
    est = np.array(list(m["estimation_rmse"].values()))
    # measured 4.3e-6 (positions; the noise is 1e-5) and 4.7e-4 (velocities)
    assert est[POS].max() < 1e-5
    assert est[VEL].max() < 1e-3
    assert m["counters"]["kf_rejected_measurements"] == 0


@pytest.mark.slow
def test_lyapunov_function_decays():
    """V = 1/2 e^T P e (eq. 85) decays from the initial offset to the noise floor. Without the
    shaped start (start_wn 0): with it the controller's error starts at zero by design."""
    V = simulate("setpoint1", noise_std=1e-5, seed=0, start_wn=0.0).V
    # measured V(0) = 6.4e3, V(10 s) = 2.4e-6 at 30 rad/s (1/2 e^T P e at the sensor-noise
    # floor; at most 7.7e-6 over the last second)
    assert V[0] > 1e9 * V[-1] and V[-1] < 2e-5


@pytest.mark.slow
def test_energy_shares_sum_to_100_and_quill_dominates(runs):
    for r in runs.values():
        shares = r.metrics()["energy_share_percent"]
        assert sum(shares.values()) == pytest.approx(100.0)
        assert max(shares, key=shares.get) == "u3"  # holding the quill against gravity


def test_same_seed_same_result_and_seed_matters():
    a = simulate("setpoint2", duration_s=0.5, noise_std=1e-4, seed=7)
    b = simulate("setpoint2", duration_s=0.5, noise_std=1e-4, seed=7)
    c = simulate("setpoint2", duration_s=0.5, noise_std=1e-4, seed=8)
    for field in ("x", "x_hat", "u", "V"):
        assert np.array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.x_hat, c.x_hat)


@pytest.mark.slow
def test_m2_change_robustness():
    """The real m2 is 60 % heavier than the model (Table II's largest change). The default
    controller estimates the parameters (the filter's regressor) and keeps tracking: measured
    2nd-half position RMSE on setpoint3 4.8e-5 rad (1.2e-6 nominal); the same H-inf law on the
    paper's 8-state filter (``hinf-nominal``) degrades to 4.5e-3, 94x more."""
    r = simulate("setpoint3_m2_plus60", duration_s=10.0, noise_std=1e-5)
    plain = simulate("setpoint3_m2_plus60", duration_s=10.0, noise_std=1e-5, controller="hinf-nominal")
    half = len(r.t) // 2
    rmse = np.sqrt(np.mean((r.x - r.x_ref)[half:, POS] ** 2, axis=0)).max()
    rmse_plain = np.sqrt(np.mean((plain.x - plain.x_ref)[half:, POS] ** 2, axis=0)).max()
    assert rmse < 2e-4
    assert rmse_plain > 30 * rmse  # what the estimation buys
    assert r.metrics()["counters"]["controller_riccati_failures"] == 0


def test_diagram_has_named_subsystems_and_no_algebraic_loop():
    loop = build_closed_loop("setpoint1")
    names = {s.get_name() for s in loop.diagram.GetSystems()}
    assert {"scara_station", "hinf_kalman_filter", "hinf_controller", "reference"} <= names
    inside = {s.get_name() for s in loop.station.diagram.GetSystems()}
    assert {"scara_plant", "sensor", "joint_limits"} <= inside
    loop.create_simulator().AdvanceTo(0.01)  # an algebraic loop would throw here


def test_simulate_writes_results(tmp_path):
    r = simulate("setpoint4", duration_s=0.2, out=tmp_path)
    with np.load(tmp_path / "result.npz") as data:
        assert set(data.files) == {"t", "x", "x_hat", "x_ref", "u", "V"}
        assert data["t"].shape == (200,)
        assert data["x"].shape == data["x_hat"].shape == data["x_ref"].shape == (200, 8)
        assert data["u"].shape == (200, 4) and data["V"].shape == (200,)
        np.testing.assert_array_equal(data["x"], r.x)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("rmse", "estimation_rmse", "convergence_time_s"):
        assert list(metrics[key]) == [f"x{i}" for i in range(1, 9)]
    for key in ("energy_share_percent", "max_abs_u"):
        assert list(metrics[key]) == [f"u{i}" for i in range(1, 5)]
    assert "controller_riccati_failures" in metrics["counters"]
    for figure in ("states_x1_x3_x5_x7.png", "states_x2_x4_x6_x8.png", "inputs.png", "errors.png", "lyapunov.png"):
        assert (tmp_path / figure).stat().st_size > 10_000
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]  # atomic writes left nothing


def test_meshcat_replay_is_self_contained(tmp_path):
    from scara_drake.app.meshcat_utils import start_meshcat

    meshcat = start_meshcat()
    assert meshcat.web_url().startswith("http://localhost:")
    simulate("setpoint1", duration_s=0.3, meshcat=meshcat, out=tmp_path, figures=False)
    html = (tmp_path / "replay.html").read_text()
    assert len(html) > 1_000_000  # measured 2.4 MB: meshcat's JavaScript is inlined
    assert "<script" in html and "http://localhost" not in html.split("<body")[0][:2000]
    from scara_drake.sim.replay import GHOST_PATH, TRAIL_PATH

    assert meshcat.HasPath(f"{GHOST_PATH}/tool") and meshcat.HasPath(f"{TRAIL_PATH}/0000")  # tests/test_replay.py


def test_cli_simulate(tmp_path, cli_process):
    """In a fresh process, as a user types it."""
    out = tmp_path / "run"
    proc = cli_process("simulate", "--controller", "hinf", "--reference", "setpoint3", "--duration", "0.3",
                       "--out", str(out), "--seed", "3", "--noise", "1e-5", "--m2-change", "0.2")
    assert proc.code == 0, proc.err
    assert "tracking RMSE" in proc.out
    assert (out / "result.npz").is_file() and (out / "metrics.json").is_file()
    assert "m2: 1.2" in (out / "scenario.yaml").read_text()


@pytest.mark.parametrize("args,message", [
    (["--reference", "setpoint9"], "unknown reference 'setpoint9'"),
    (["--duration", "-1"], "'-1': must be a finite number within (0, 86400] s"),
    (["--noise", "-0.1"], "'-0.1': must be a finite number within [0, 1] rad or m"),
    (["--m2-change", "-1.5"], "'-1.5': must be a finite number within (-1, 99] (the real m2 must stay > 0"),
    (["--reference", "missing.csv"], "reference file not found"),
    (["--ts", "0.5"], "'0.5': must be a finite number within [1e-05, 0.1] s"),
    (["--ts", "0.05", "--duration", "0.01"], "scenario field Ts = 0.05: must not exceed duration_s = 0.01 s"),
    # the controller's, the filter's and the robot's configuration
    (["--fault", "sensor-nan:joint=9:t=1"], "joint=9 must be 1..4"),
    (["--rho", "-1"], "'-1': must be a finite number within (0, 100000]"),
    (["--rho", "1"], "the smallest feasible rho at the initial state is"),
    (["--r", "0"], "'0': must be a finite number within [1e-06, 1e+06]"),
    (["--r", "0.01"], "fastest closed-loop pole"),
    (["--kf-theta", "1e6"], "theta = 1e+06 is too large"),
    (["--kf-theta", "-1"], "'-1': must be a finite number within [0, 1e+06]"),
    (["--controller", "pd", "--rho", "3"], "controller 'pd': unknown option(s) rho"),
    (["--urdf", "/nonexistent.urdf"], "URDF file not found"),
    (["--controller", "nope"], "invalid choice: 'nope'"),
    (["--ts", "0"], "'0': must be a finite number within [1e-05, 0.1] s"),
])
def test_cli_bad_input_exits_2_without_traceback(tmp_path, args, message, cli):
    proc = cli("simulate", "--out", tmp_path / "o", "--duration", "1", *args)
    assert proc.code == 2, proc.out + proc.err
    assert message in proc.err
    assert "Traceback" not in proc.err


def test_cli_unwritable_output_dir(tmp_path, cli):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    proc = cli("simulate", "--out", blocker / "sub", "--duration", "0.1")
    assert proc.code == 2 and "cannot be created" in proc.err


def test_log_every_keeps_every_nth_sample_and_counts_every_period():
    """log_every = 10: the kept series are every 10th sample of the full run, bit for bit
    (Drake's logs are drained as the run goes); counters and health count every period."""
    full = simulate("setpoint3", duration_s=0.5, figures=False)
    kept = simulate("setpoint3", duration_s=0.5, figures=False, log_every=10)
    assert len(kept.t) == 50 and kept.periods == full.periods == 500
    for name in ("t", "x", "x_hat", "x_ref", "u", "V"):
        np.testing.assert_array_equal(getattr(kept, name), getattr(full, name)[::10])
    assert kept.counters == full.counters
    assert kept.attenuation is None and full.attenuation is not None  # eq. (100) needs every sample
    assert kept.metrics()["measurements"] == full.metrics()["measurements"]


def test_default_integrator_stays_within_3e_8_of_the_half_step_rk3():
    """Issue #13: the default integrator (RK3, error control 1e-6, steps up to 1.5 ms: the
    samples end them at 1 ms) against the previous default, fixed-step RK3 at Ts/2, on the
    closed loop. setpoint5 is the worst of the eight tests in benchmarks/integrators.py:
    measured 8.5e-9 rad at 10 rad/s (the issue's bound was 1e-8), 2.2e-8 rad with the 30 rad/s
    default (issue #22; its noise floor is 1.9e-6, 85 x more), with about half the steps."""
    from pydrake.systems.analysis import SimulatorConfig

    previous = SimulatorConfig(integration_scheme="runge_kutta3", max_step_size=5e-4, use_error_control=False,
                               publish_every_time_step=False)
    runs, steps = {}, {}
    for name, config in (("default", None), ("previous", previous)):
        overrides = {} if config is None else {"simulator_config": config}
        loop = build_closed_loop("setpoint5", **overrides)
        sim = loop.create_simulator()
        sim.AdvanceTo(10.0)
        runs[name] = loop.loggers["x"].FindLog(sim.get_context()).data().T
        steps[name] = sim.get_integrator().get_num_steps_taken()
    n = min(len(runs["default"]), len(runs["previous"]))
    assert n == 10001
    assert np.abs(runs["default"][:n, :4] - runs["previous"][:n, :4]).max() <= 3e-8  # the logs are [q; v]
    assert steps["previous"] == 20000 and steps["default"] < 0.6 * steps["previous"]
