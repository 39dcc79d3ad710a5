"""Scenarios (typed Drake YAML) and the composable station (issue #12).

Every run is a Scenario: loaded and saved with Drake's yaml_load_typed/yaml_dump_typed,
validated with messages that name the field and the rule, and its robot and initial state
are the built diagram's defaults."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import scenario_error
from pydrake.systems.analysis import Simulator, SimulatorConfig
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from scara_drake.base.errors import ScaraError, ScenarioError
from scara_drake.control import registry
from scara_drake.robot.reference import setpoint_names
from scara_drake.sim.closed_loop import build_closed_loop, connect_loop, make_estimator
from scara_drake.sim.reference_source import ReferenceSource
from scara_drake.sim.scenario import (
    RobotConfig,
    Scenario,
    TaskReference,
    load_scenario,
    packaged_scenarios,
    resolve_scenario,
)
from scara_drake.sim.simulate import simulate
from scara_drake.sim.station import add_scara_station

PERTURBED = """
# a user's file: two named scenarios
heavy:
  description: arm 2 60 % heavier, 1.5 kg payload
  reference: setpoint2
  duration_s: 0.4
  robot: {payload_kg: 1.5, scale: {m2: 1.6}}
light:
  reference: setpoint5
  controller: computed-torque
  controller_options: {omega: 12.0}
"""


def test_round_trip_through_drake_yaml():
    scenario = Scenario(reference="setpoint4", duration_s=2.5, controller="flatness",
                        controller_options={"K1": 4.0, "K2": [20.0, 20.0, 25.0, 20.0]}, noise_std=2e-5, seed=9,
                        faults=["spike:joint=3:t=1.2:value=0.05"], robot=RobotConfig(payload_kg=0.5, scale={"b2": 1.3}),
                        initial_q=[0.1, 0.2, 0.05, 0.0],
                        simulator_config=SimulatorConfig(integration_scheme="runge_kutta3", max_step_size=1e-3,
                                                         use_error_control=False))
    again = load_scenario(data=scenario.to_yaml())
    assert again == scenario
    assert again.to_yaml() == scenario.to_yaml()


def test_defaults_are_the_cli_defaults():
    """One default per setting: the API's Scenario() is what the CLI runs (noise 1e-5...)."""
    s = Scenario()
    assert (s.controller, s.noise_std, s.seed, s.Ts) == ("hinf", 1e-5, 0, 1e-3)
    c = s.simulator_config
    assert (c.integration_scheme, c.max_step_size, c.accuracy, c.use_error_control) == (
        "runge_kutta3", 1.5e-3, 1e-6, True)


def test_packaged_scenarios_cover_the_paper_tests():
    packaged = packaged_scenarios()
    for name in setpoint_names():
        assert packaged[name].reference == name and packaged[name].description
    assert packaged["setpoint3_m2_plus60"].robot.scale == {"m2": 1.6}
    assert resolve_scenario("setpoint3") == packaged["setpoint3"]


def test_a_file_of_named_scenarios(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("\ufeff" + PERTURBED, encoding="utf-8")  # a spreadsheet's BOM is accepted
    heavy = load_scenario(path, scenario_name="heavy")
    assert heavy.robot == RobotConfig(payload_kg=1.5, scale={"m2": 1.6})
    assert resolve_scenario(f"{path}:light").controller_options == {"omega": 12.0}
    with pytest.raises(ScenarioError, match=r"holds 2 scenarios \(heavy, light\): choose one with FILE.yaml:NAME"):
        load_scenario(path)
    with pytest.raises(ScenarioError, match="has no scenario 'medium'; it holds heavy, light"):
        load_scenario(path, scenario_name="medium")


def test_scenarios_are_frozen():
    s = Scenario()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.seed = 3
    assert s.replace(seed=3).seed == 3 and s.seed == 0
    with pytest.raises(ScenarioError, match="has no field.*sede"):
        s.replace(sede=3)


@pytest.mark.parametrize("text,message", [
    ("{duration_s: 1e308}", "scenario field duration_s = 1e+308: must be > 0 and <= 86400 s"),
    ("{duration_s: -1}", "scenario field duration_s = -1.0: must be > 0"),
    ("{Ts: abc}", "scenario field Ts = 'abc': must be a number"),
    ("{Ts: 0}", "scenario field Ts = 0.0: the sampling period must be within"),
    ("{noise_std: .nan}", "scenario field noise_std = nan: must be finite"),
    ("{seed: -1}", "scenario field seed = -1: must be an integer in [0, "),
    ("{seed: 1.5}", "scenario field seed = 1.5: must be an integer"),
    ("{controller: nope}", "unknown controller 'nope'; choose one of hinf"),
    ("{robot: {payload_kg: 1e30}}", "scenario field robot.payload_kg = 1e+30: must be within [0, 50] kg"),
    ("{robot: {scale: {m2: 0}}}", "scenario field robot.scale.m2 = 0.0: the factor must be > 0"),
    ("{robot: {scale: {l1: 1.1}}}", "scenario field robot.scale.l1 = 1.1: unknown parameter"),
    ("{estimator: {gate: 0}}", "scenario field estimator.gate = 0.0: the innovation gate"),
    ("{log_every: 0}", "scenario field log_every = 0: must be an integer in [1, 1000000]"),
    ("{reference: {cycles: 0}}", "scenario field reference.cycles = 0: must be an integer in [1, 1000]"),
    ("{estimator: {payload_prior_kg: -1}}",
     "scenario field estimator.payload_prior_kg = -1.0: must be within [0, 50] kg"),
    ("{initial_q: [1, 2]}", "scenario field initial_q = [1.0, 2.0]: four finite joint positions"),
    ("{faults: [sensor-nan]}", "fault 'sensor-nan': 'sensor-nan' needs joint=1..4"),
    ("{bogus: 1}", "unknown scenario field(s) bogus"),
    ("[1, 2]", "a scenario is a YAML mapping, got list"),
    ("{reference: [1}", "not valid YAML"),
    ("{simulator_config: {max_step_size: 0}}", "scenario field simulator_config.max_step_size = 0.0: must be > 0"),
])
def test_bad_scenarios_name_the_field_and_the_rule(text, message):
    assert message in scenario_error(text)


def test_simulator_on_the_bare_diagram_simulates_the_scenario_robot():
    """Simulator(loop.diagram) with Drake's own default context sees the perturbed robot and
    the initial state (the plant's defaults), not the nominal robot at q = 0."""
    scenario = load_scenario(data=PERTURBED, scenario_name="heavy")
    loop = build_closed_loop(scenario)
    simulator = Simulator(loop.diagram)
    plant, context = loop.plant, loop.plant.GetMyContextFromRoot(simulator.get_context())
    assert plant.GetBodyByName("arm2").get_mass(context) == pytest.approx(8.0)
    assert plant.GetBodyByName("tool").get_mass(context) == pytest.approx(2.5)
    np.testing.assert_array_equal(plant.GetPositions(context), loop.x0[0::2])
    x_hat0, _ = loop.estimator.posterior(loop.estimator.GetMyContextFromRoot(simulator.get_context()))
    np.testing.assert_array_equal(x_hat0[:8], loop.x0)
    # the bare Simulator and the project's one integrate the same robot: they agree to the
    # difference of their integrators (Drake's default RK3 with error control vs fixed steps)
    simulator.AdvanceTo(0.2)
    mine = loop.create_simulator()
    mine.AdvanceTo(0.2)
    q_bare = plant.GetPositions(plant.GetMyContextFromRoot(simulator.get_context()))
    q_mine = plant.GetPositions(plant.GetMyContextFromRoot(mine.get_context()))
    assert np.abs(q_bare - q_mine).max() < 1e-6  # measured 1e-8


def test_scenario_yaml_beside_a_result_reruns_it_exactly(tmp_path):
    scenario = load_scenario(data=PERTURBED, scenario_name="heavy").replace(noise_std=1e-4, seed=4)
    first = simulate(scenario, out=tmp_path / "a", figures=False)
    again = simulate(load_scenario(tmp_path / "a" / "scenario.yaml"), figures=False)
    for name in ("x", "x_hat", "u", "V"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))


def test_a_perturbed_scenario_file_runs_through_every_command(tmp_path, cli):
    """Issue #12's "done when": simulate --scenario, reproduce and montecarlo take the same file."""
    path = tmp_path / "mine.yaml"
    path.write_text(PERTURBED)
    done = cli("simulate", "--scenario", f"{path}:heavy", "--out", tmp_path / "sim", "--duration", "0.2")
    assert done.code == 0, done.err
    saved = load_scenario(tmp_path / "sim" / "scenario.yaml")
    assert saved.robot == RobotConfig(payload_kg=1.5, scale={"m2": 1.6}) and saved.duration_s == 0.2
    done = cli("montecarlo", "--scenario", f"{path}:heavy", "--runs", "2", "--duration", "0.2",
               "--out", tmp_path / "mc")
    assert done.code == 0, done.err
    summary = (tmp_path / "mc" / "montecarlo.json").read_text()
    assert '"m2": 1.6' not in summary  # the draws multiply the scenario's m2: never exactly 1.6
    done = cli("reproduce", "--scenario", f"{path}:heavy", "--quick", "--variants", "pd", "--no-figures",
               "--out", tmp_path / "rep")
    assert done.code == 0, done.err
    cached = list((tmp_path / "rep" / "cache").glob("*.json"))
    assert cached and all('"payload_kg": 1.5' in p.read_text() for p in cached)


def test_the_station_composes_the_drake_way(model):
    """A script wires its own loop around the station, as with manipulation's station."""
    scenario = Scenario(reference="setpoint1", controller="computed-torque")
    builder = DiagramBuilder()
    station = add_scara_station(builder, scenario, q0=[0.2, 0.5, 0.06, 0.3])
    for name, size in (("y", 4), ("x", 8), ("plant_state", 8)):
        assert station.GetOutputPort(name).size() == size
    assert station.GetInputPort("u").size() == 4
    x0 = np.array([0.2, 0, 0.5, 0, 0.06, 0, 0.3, 0])
    estimator = builder.AddSystem(make_estimator(scenario, model, x0))
    controller = builder.AddSystem(registry.create("computed-torque", model, scenario.Ts))
    from scara_drake.robot.reference import setpoint

    source = builder.AddSystem(ReferenceSource(setpoint(1)))
    connect_loop(builder, station, estimator, controller, source)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(3.0)
    x = station.GetOutputPort("x").Eval(station.diagram.GetMyContextFromRoot(simulator.get_context()))
    np.testing.assert_allclose(x[:4], [0.5, 0.8, 0.10, 0.6], atol=5e-3)  # settles at setpoint1 ([q; v])


def test_a_piecewise_polynomial_is_a_reference():
    from pydrake.trajectories import PiecewisePolynomial

    times = [0.0, 1.0, 2.0]
    knots = np.array([[0.0, 0.5, 0.05, 0.0], [0.3, 0.8, 0.10, 0.4], [0.2, 0.7, 0.08, 0.2]]).T
    pp = PiecewisePolynomial.CubicShapePreserving(times, knots, zero_end_point_derivatives=True)
    loop = build_closed_loop(reference=pp, log=False)
    assert loop.trajectory.duration == 2.0
    np.testing.assert_allclose(loop.x0[0::2], knots[:, 0])
    q, qd, _ = loop.trajectory.evaluate(1.0)
    np.testing.assert_allclose(q, knots[:, 1])


class BareController(LeafSystem):
    """A user's controller: x_hat, x_ref, a_ref -> u, optionally reading the filter's extras."""

    def __init__(self, extra=()):
        super().__init__()
        for name, size in (("x_hat", 8), ("x_ref", 8), ("a_ref", 4)) + tuple(extra):
            self.DeclareVectorInputPort(name, size)
        self.DeclareVectorOutputPort("u", 4, lambda context, out: out.SetFromVector(np.zeros(4)),
                                     prerequisites_of_calc={self.nothing_ticket()})  # no feedthrough
        self.set_name("bare")


def test_a_registry_instance_is_recorded_by_its_name_and_reruns_exactly(tmp_path, model):
    """issue #25: a controller instance made by registry.create is its name and options in
    scenario.yaml, and the file reruns it bit for bit (measured: max |dx| = 0)."""
    mine = registry.create("pd", model, 1e-3, {"omega": 8.0})
    first = simulate("setpoint3", controller=mine, duration_s=0.3, out=tmp_path / "a", figures=False)
    saved = load_scenario(tmp_path / "a" / "scenario.yaml")
    assert (saved.controller, saved.controller_options) == ("pd", {"omega": 8.0})
    assert first.config["controller"] == "pd" and "not_rerunnable" not in first.config
    again = simulate(saved, figures=False)
    np.testing.assert_array_equal(first.x, again.x)
    np.testing.assert_array_equal(first.u, again.u)


def test_a_custom_instance_is_recorded_as_not_rerunnable(tmp_path, model):
    """A controller the registry did not make never records hinf: its scenario.yaml says it
    cannot be rerun and why, and loading it refuses instead of running another controller."""
    from scara_drake.control.baselines import PdGravityController

    mine = PdGravityController(model, omega=8.0, name="my_pd")
    result = simulate("setpoint3", controller=mine, duration_s=0.2, out=tmp_path / "a", figures=False)
    text = (tmp_path / "a" / "scenario.yaml").read_text()
    assert text.startswith("# This file records a run it cannot rerun: its controller was a")
    assert "PdGravityController" in text.split("\ndescription:")[0]  # in the comment lines
    assert "controller: unrecorded\n" in text and "controller: hinf" not in text
    assert yaml.safe_load(text)["description"].endswith("(a run with a PdGravityController controller instance: "
                                                         "not rerunnable from this file)")
    assert result.config["controller"] == "my_pd" and "registry did not create" in result.config["not_rerunnable"]
    with pytest.raises(ScenarioError, match="controller 'unrecorded'.*cannot be rerun from the file"):
        load_scenario(tmp_path / "a" / "scenario.yaml")
    with pytest.raises(ScaraError, match="reserved"):
        registry.register(registry.ControllerEntry("unrecorded", PdGravityController, "no"))
    # a registry instance built for another Ts is not what its name would rebuild
    other = registry.create("pd", model, 2e-3)
    loop = build_closed_loop("setpoint1", controller=other, log=False)
    assert loop.scenario.controller == "unrecorded" and "Ts = 0.002 s" in loop.unrecorded


@pytest.mark.parametrize("extra,disturbance", [
    ((), "none"), ((("theta_hat", 9),), "parameters"), ((("d_hat", 4),), "forces"),
    ((("theta_hat", 9), ("d_hat", 4)), "parameters+forces")])
def test_the_filter_of_a_custom_controller_follows_what_it_reads(extra, disturbance):
    """issue #25: a controller instance without theta_hat or d_hat gets the paper's 8-state
    filter, not hinf's default (forces, adaptive); one that reads them gets them estimated
    and connected. A scenario's own estimator fields still decide."""
    loop = build_closed_loop("setpoint1", controller=BareController(extra), log=False)
    e = loop.scenario.estimator
    assert (e.disturbance, e.force_model, e.noise, e.gate_mode) == (disturbance, "random-walk", "stated", "fixed")
    assert loop.estimator.parameters == ("parameters" in disturbance)
    assert loop.estimator.forces == ("forces" in disturbance)
    assert loop.scenario.start_wn == 0.0  # no shaped start for a controller the registry did not make
    stated = Scenario(reference="setpoint1").replace(estimator={"disturbance": "forces"})
    assert build_closed_loop(stated, controller=BareController(), log=False).scenario.estimator.disturbance == "forces"


REF_CSV = "t,q1,q2,q3,q4\n0,0,0,0.1,0\n0.5,0.1,0.1,0.1,0\n1.0,0.2,0.1,0.1,0\n"


def test_relative_paths_in_a_scenario_file_are_relative_to_the_file(tmp_path, monkeypatch):
    """issue #25: the same file run from another folder reads the same CSV, URDF and waypoints."""
    from scara_drake.robot.plant import default_urdf_path

    folder = tmp_path.resolve() / "cell"
    folder.mkdir()
    (folder / "ref.csv").write_text(REF_CSV)
    (folder / "robot.urdf").write_text(default_urdf_path().read_text())
    (folder / "path.csv").write_text("x,y,z,yaw\n0.3,0.2,0.1,0\n0.3,-0.2,0.1,0\n")
    (folder / "s.yaml").write_text("csv: {reference: ref.csv, robot: {urdf: robot.urdf}}\n"
                                   "task: {reference: {waypoints_file: path.csv}}\n"
                                   "named: {reference: setpoint2}\n")
    elsewhere = folder.parent / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    csv = load_scenario(folder / "s.yaml", scenario_name="csv")
    assert csv.reference == str(folder / "ref.csv") and csv.robot.urdf == str(folder / "robot.urdf")
    assert resolve_scenario("../cell/s.yaml:task").reference.waypoints_file == str(folder / "path.csv")
    assert load_scenario(folder / "s.yaml", scenario_name="named").reference == "setpoint2"  # a name, not a file
    # given from Python (or a command line), a path stays relative to the working folder
    assert load_scenario(data="reference: ref.csv").reference == "ref.csv"
    assert Scenario(reference="ref.csv").with_absolute_paths().reference == str(elsewhere / "ref.csv")


def test_a_runs_scenario_yaml_names_its_files_by_absolute_paths(tmp_path, monkeypatch):
    """scenario.yaml reruns the run from any folder; the cache key of a file's scenario does
    not depend on the working folder either (it hashes the resolved file's contents)."""
    from scara_drake.studies.experiments import Run, input_files

    tmp_path = tmp_path.resolve()
    (tmp_path / "ref.csv").write_text(REF_CSV)
    monkeypatch.chdir(tmp_path)
    first = simulate(Scenario(reference="ref.csv", duration_s=0.3), out=tmp_path / "a", figures=False)
    saved = yaml.safe_load((tmp_path / "a" / "scenario.yaml").read_text())
    assert saved["reference"] == str(tmp_path / "ref.csv")
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path / "b")
    again = simulate(load_scenario(tmp_path / "a" / "scenario.yaml"), figures=False)
    np.testing.assert_array_equal(first.x, again.x)
    run = Run.of(load_scenario(tmp_path / "a" / "scenario.yaml"))
    key = run.key()
    assert input_files(run.scenario_yaml)["reference"] == tmp_path / "ref.csv"
    monkeypatch.chdir(tmp_path)
    assert Run.of(load_scenario("a/scenario.yaml")).key() == key


@pytest.mark.parametrize("scenario", [resolve_scenario("setpoint3"), Scenario(initial_q=[0.3, -0.1, 0.08, 0.5]),
                                      Scenario(reference=TaskReference())])
def test_the_station_starts_where_the_loop_starts(scenario):
    """issue #25, item 3: one rule for the initial state (closed_loop.initial_state): a station
    built from a scenario alone starts where build_closed_loop starts it (setpoint3: at its
    reference's start [0.1, -0.2, 0.12, 0.2], no longer the middle of the ranges [0, 0, 0.105, 0])."""
    from scara_drake.sim.closed_loop import initial_state

    builder = DiagramBuilder()
    station = add_scara_station(builder, scenario)
    context = builder.Build().CreateDefaultContext()
    plant = station.plant
    q = plant.GetPositions(plant.GetMyContextFromRoot(context))
    loop = build_closed_loop(scenario, log=False)
    np.testing.assert_array_equal(q, loop.x0[0::2])
    np.testing.assert_array_equal(initial_state(scenario), loop.x0)
    np.testing.assert_array_equal(station.q0, q)
    if scenario.reference == "setpoint3":
        np.testing.assert_allclose(q, [0.1, -0.2, 0.12, 0.2])
    assert not np.allclose(q, [0.0, 0.0, 0.105, 0.0])


EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
BOX = str(EXAMPLES / "models" / "box.sdf")


def test_directives_add_a_table_and_a_carried_box_to_the_station():
    """issue #25, item 5: the example's directives (relative to its file) put two welded models
    in the station's plant; the SCARA keeps its instance, its 8 states and its ports."""
    scenario = load_scenario(EXAMPLES / "table_and_box.yaml")
    assert scenario.directives[0].add_model.file == str(EXAMPLES / "models" / "table.sdf")
    builder = DiagramBuilder()
    station = add_scara_station(builder, scenario)
    context = builder.Build().CreateDefaultContext()
    plant = station.get_plant()
    assert plant is station.plant and station.get_scene_graph() is station.scene_graph
    assert station.models == ["table", "box"] and plant.num_positions() == 4  # welded: no extra states
    assert plant.GetModelInstanceName(station.get_scara_model_instance()) == "scara"
    box = plant.GetBodyByName("box", plant.GetModelInstanceByName("box"))
    plant_context = plant.GetMyContextFromRoot(context)
    assert box.get_mass(plant_context) == 1.0
    X_WT = plant.EvalBodyPoseInWorld(plant_context, plant.GetBodyByName("tool"))
    X_WB = plant.EvalBodyPoseInWorld(plant_context, box)
    np.testing.assert_allclose(X_WB.translation() - X_WT.translation(), [0.0, 0.0, -0.09], atol=1e-12)
    for name, size in (("x", 8), ("plant_state", 8), ("y", 4)):
        assert station.GetOutputPort(name).size() == size
    assert station.HasOutputPort("body_poses")


def test_a_free_body_has_its_own_port_and_the_scara_keeps_its_state():
    """A model left free adds states (7 + 6 for a free body): the station's x, the sensor, the
    joint stops and the forces stay on the SCARA's instance, and the box has its own port. Measured:
    after 0.5 s the box has fallen 1.226 m (g t^2 / 2) while the loop holds setpoint1."""
    scenario = load_scenario(data=f"reference: setpoint1\ndirectives:\n- add_model: {{name: box, file: {BOX}}}\n")
    loop = build_closed_loop(scenario, log=False)
    assert (loop.plant.num_positions(), loop.plant.num_velocities()) == (11, 10)
    assert loop.station.GetOutputPort("x").size() == 8 and loop.station.GetOutputPort("box_state").size() == 13
    simulator = loop.create_simulator()
    loop.advance_to(simulator, 0.5)
    context = loop.station.GetMyContextFromRoot(simulator.get_context())
    assert loop.station.GetOutputPort("box_state").Eval(context)[6] == pytest.approx(-9.81 * 0.5**2 / 2, rel=1e-6)
    x = loop.station.GetOutputPort("x").Eval(context)
    assert np.all(np.isfinite(x)) and np.abs(x[:4] - [0.5, 0.8, 0.10, 0.6]).max() < 0.5  # on its way to setpoint1


@pytest.mark.parametrize("directive,message", [
    ("- add_weld: {parent: world, chlid: x}", r"directives\[0\].add_weld.chlid = 'x': AddWeld has no field 'chlid'"),
    ("- {}", r"directives\[0\] = '\(nothing\)': each entry is one directive"),
    ("- {add_model: {name: b}}", r"directives\[0\].add_model.file = '': name the model's file"),
    ("- {add_model: {name: b, file: nope.sdf}}", r"scenario field directives: .*nope.sdf.* does not exist"),
    ("- {add_model: {name: scara, file: " + BOX + "}}", "scenario field directives: .*named 'scara'"),
    ("- {add_weld: {parent: world, child: no::such}}", "scenario field directives: .*no model instance named 'no'"),
    ("- {add_model: {name: b, file: /dev/null}}", r"directives\[0\].add_model.file: file:///dev/null is not a regular"),
])
def test_a_bad_directive_is_named(directive, message):
    with pytest.raises(ScaraError, match=message):
        build_closed_loop(load_scenario(data="directives:\n" + directive), log=False)


def test_a_model_file_of_a_directive_is_in_the_cache_key(tmp_path):
    from scara_drake.studies.experiments import Run, input_files

    model = tmp_path / "box.sdf"
    model.write_text(Path(BOX).read_text())
    (tmp_path / "s.yaml").write_text("directives:\n- add_model: {name: b, file: box.sdf}\n")
    run = Run.of(load_scenario(tmp_path / "s.yaml"))
    assert input_files(run.scenario_yaml)["directives[0].add_model.file"] == model.resolve()
    before = run.key()
    model.write_text(model.read_text().replace("<mass>1.0</mass>", "<mass>1.25</mass>"))  # another size too
    assert run.key() != before


MIXED = """
good: {description: fine, reference: setpoint2}
noisy: {reference: setpoint3, noise_std: -1}
typo: {reference: setpoint1, robott: {payload_kg: 1}}
notamap: 3
cycle: {reference: {}}
"""


def test_scenarios_lists_the_valid_entries_and_marks_the_bad_ones(tmp_path, cli):
    """issue #25, item 6: one bad entry no longer hides the others; each bad one is one line
    with its error, and the listing exits 2 (0 when all are valid)."""
    path = tmp_path / "mixed.yaml"
    path.write_text(MIXED)
    done = cli("scenarios", path)
    lines = done.out.splitlines()
    assert done.code == 2 and len(lines) == 5
    assert lines[0].split() == ["good", "fine"] and lines[4].split() == ["cycle", "standard_cycle"]
    assert lines[1].startswith("noisy") and "INVALID: scenario field noise_std = -1.0: must be finite" in lines[1]
    assert lines[2].startswith("typo") and "INVALID: " in lines[2] and "no field 'robott'" in lines[2]
    assert lines[3].startswith("notamap") and "must be a mapping of Scenario fields" in lines[3]
    assert "3 of 5 scenarios" in done.err and "Traceback" not in done.err
    assert cli("scenarios", path, "--show", "good").code == 0
    shown_bad = cli("scenarios", path, "--show", "noisy")
    assert shown_bad.code == 2 and "noise_std = -1.0" in shown_bad.err
    good = tmp_path / "good.yaml"
    good.write_text("a: {reference: setpoint1}\nb: {reference: setpoint2}\n")
    assert cli("scenarios", good).code == 0
    # a single scenario with a misspelt field is still that scenario's error, not two entries
    single = tmp_path / "single.yaml"
    single.write_text("reference: setpoint1\nrobott: {payload_kg: 1}\n")
    assert "unknown scenario field(s) robott" in cli("scenarios", single).err


def _round_trips(scenario):
    text = scenario.to_plain_yaml()
    assert "!!" not in text  # no YAML type tags (the issue's `reference: !!str 'setpoint3'`)
    again = load_scenario(data=text)
    assert again == scenario and again.to_plain_yaml() == text
    return text


@pytest.mark.parametrize("name", list(packaged_scenarios()))
def test_show_prints_plain_yaml_that_loads_back(name, cli):
    done = cli("scenarios", "--show", name)
    assert done.code == 0
    text = _round_trips(packaged_scenarios()[name])
    assert done.out == text and "!" not in text


def test_plain_yaml_round_trips_every_kind_of_field():
    scenario = load_scenario(data=PERTURBED, scenario_name="heavy").replace(
        description="a: colon, 'quotes' and # a hash", reference="ref.csv", controller="hinf-printed",
        controller_options={"law": "paper", "rho": 40.0, "Q": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0],
                            "omega": "1.0e3", "flag": True},
        faults=["spike:joint=3:t=1.2:value=0.05"], initial_q=[0.1, 0.2, 0.05, 0.0], start_wn=3.0,
        disturbance=[{"kind": "sine", "joint": 2, "amplitude": 1.5}],
        robot={"payload_events": [{"t_s": 0.2, "payload_kg": 1.0}], "coulomb": [0.1, 0.0, 0.0, 0.0]},
        directives=load_scenario(data=f"""directives:
- add_model: {{name: box, file: {BOX}}}
- add_frame: {{name: above, X_PF: {{base_frame: world, translation: [0.3, 0.2, 1.0],
                                    rotation: !Rpy {{deg: [0, 0, 30]}}}}}}
""").directives)
    text = _round_trips(scenario)
    assert "reference: ref.csv\n" in text and "rotation: !Rpy" in text  # Drake's one needed tag
    assert "law: paper" in text and "omega: '1.0e3'" in text  # a string YAML 1.2 would read as a number


@pytest.mark.parametrize("command", ["simulate", "cycle", "driver"])
def test_scale_flags_set_factors_on_every_command_with_a_payload(command):
    """issue #25, item 6: factors everywhere: --scale KEY=FACTOR (repeatable) beside --payload,
    --m2-change F the shorthand for --scale m2=1+F (it sets the factor, as every flag sets its field)."""
    from scara_drake.app.cli import build_parser
    from scara_drake.app.commands.args import scenario_overrides

    parse = build_parser().parse_args
    out = ["--out", "x"] if command != "driver" else []
    base = packaged_scenarios()["setpoint3_m2_plus60"]  # m2 x1.6
    args = parse([command, *out, "--scale", "m2=1.3", "--scale", "b3=1.5", "--payload", "1"])
    robot = scenario_overrides(args, base)["robot"]
    assert robot.scale == {"m2": 1.3, "b3": 1.5} and robot.payload_kg == 1.0
    args = parse([command, *out, "--m2-change", "0.6", "--scale", "m1=0.5"])
    assert scenario_overrides(args, base)["robot"].scale == {"m2": 1.6, "m1": 0.5}
    with pytest.raises(ScenarioError, match="--m2-change F is --scale m2=1\\+F: give one of them"):
        scenario_overrides(parse([command, *out, "--m2-change", "0.6", "--scale", "m2=2"]), base)


def test_a_scenarios_controller_options_are_its_controllers():
    """The cycle runs hinf at 50 rad/s: another --controller starts from its own defaults
    (computed torque has no option 'bandwidth'); the same controller keeps them, and
    --option still applies."""
    from scara_drake.app.cli import build_parser
    from scara_drake.app.commands.args import scenario_overrides

    parse = build_parser().parse_args
    base = packaged_scenarios()["cycle"]
    assert base.controller == "hinf" and base.controller_options == {"bandwidth": 50.0}
    assert scenario_overrides(parse(["cycle", "--out", "x", "--controller", "computed-torque"]), base)[
        "controller_options"] == {}
    assert "controller_options" not in scenario_overrides(parse(["cycle", "--out", "x", "--controller", "hinf"]), base)
    assert scenario_overrides(parse(["simulate", "--out", "x", "--controller", "pd", "--option", "omega=20"]), base)[
        "controller_options"] == {"omega": 20}


@pytest.mark.parametrize("value,message", [
    ("m9=2", "'m9=2': unknown parameter 'm9'; scale one of m, m1, m2"),
    ("m2=0", "m2: '0': must be a finite number within (0, 100]"),
    ("b1=1e300", "b1: '1e300': must be a finite number within (0, 100]"),
    ("m2", "'m2': write KEY=FACTOR"),
])
def test_a_bad_scale_is_one_line_naming_the_key_and_the_rule(value, message, cli, tmp_path):
    done = cli("simulate", "--out", tmp_path, "--scale", value)
    assert done.code == 2 and "Traceback" not in done.err
    last = done.err.strip().splitlines()[-1]
    assert last.startswith(f"scara-drake simulate: error: argument --scale: {message}")
