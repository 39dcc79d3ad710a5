"""The perturbations of the true robot (issue #22), each system alone: the station's
``disturbance`` port, the scenario's disturbances, Coulomb friction, payload events, the
actuation delay, the sensor's bias and resolution."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from scara_drake.base.errors import ScenarioError
from scara_drake.sim.perturbations import BandLimitedNoise
from scara_drake.sim.scenario import Scenario, load_scenario
from scara_drake.sim.station import add_scara_station


def _station(yaml_text: str = "{}", q0=(0.0, 0.5, 0.1, 0.0)):
    scenario = load_scenario(data=yaml_text)
    builder = DiagramBuilder()
    station = add_scara_station(builder, scenario, q0=q0)
    builder.ExportInput(station.GetInputPort("u"), "u")
    builder.ExportInput(station.GetInputPort("disturbance"), "disturbance")
    diagram = builder.Build()
    return scenario, station, diagram, diagram.CreateDefaultContext()


def _accelerations(station, context):
    plant = station.plant
    return plant.get_generalized_acceleration_output_port().Eval(plant.GetMyContextFromRoot(context))


def _set_velocity(station, context, v):
    plant = station.plant
    plant.SetVelocities(plant.GetMyMutableContextFromRoot(context), np.asarray(v, float))


def test_the_disturbance_port_adds_its_force_and_is_zero_unconnected():
    _, station, diagram, context = _station("{noise_std: 0.0}")
    u = np.array([1.0, -2.0, 30.0, 0.01])
    diagram.get_input_port(0).FixValue(context, u)
    a_free = _accelerations(station, context).copy()  # `disturbance` unconnected: zero
    diagram.get_input_port(1).FixValue(context, np.zeros(4))
    assert np.array_equal(_accelerations(station, context), a_free)
    force = np.array([0.5, 0.0, 12.0, 0.0])
    diagram.get_input_port(1).FixValue(context, force)
    a_pushed = _accelerations(station, context)
    diagram.get_input_port(0).FixValue(context, u + force)  # the same as the command plus the force
    diagram.get_input_port(1).FixValue(context, np.zeros(4))
    np.testing.assert_allclose(a_pushed, _accelerations(station, context), rtol=0, atol=1e-12)
    assert abs(a_pushed[2] - a_free[2] - 12.0 / 2.5) < 1e-9  # the quill's 2.5 kg


def test_the_disturbance_is_not_clamped_with_the_command():
    """The plant's clamp is off; the station clamps the command alone (300 N on the quill)."""
    _, station, diagram, context = _station("{noise_std: 0.0}")
    diagram.get_input_port(0).FixValue(context, np.array([0.0, 0.0, 1000.0, 0.0]))
    diagram.get_input_port(1).FixValue(context, np.array([0.0, 0.0, 100.0, 0.0]))
    applied = station.GetOutputPort("u_applied").Eval(station.GetMyContextFromRoot(context))
    assert applied[2] == 300.0
    a = _accelerations(station, context)[2]
    assert abs(a - (300.0 + 100.0 - 2.5 * 9.81) / 2.5) < 1e-9


def test_coulomb_friction_opposes_the_velocity_and_ramps_through_zero():
    c = np.array([2.0, 1.0, 5.0, 0.05])
    _, station, diagram, context = _station("{noise_std: 0.0, robot: {coulomb: [2.0, 1.0, 5.0, 0.05]}}")
    _, station0, diagram0, context0 = _station("{noise_std: 0.0}")
    M = station.plant.CalcMassMatrix(station.plant.GetMyContextFromRoot(context))
    for ctx, dia in ((context, diagram), (context0, diagram0)):
        dia.get_input_port(0).FixValue(ctx, np.zeros(4))
    for v, expected in ((np.ones(4), -c), (-np.ones(4), c), (np.full(4, 0.01), -0.2 * c)):
        _set_velocity(station, context, v)
        _set_velocity(station0, context0, v)
        force = M @ (_accelerations(station, context) - _accelerations(station0, context0))
        np.testing.assert_allclose(force, expected, rtol=1e-9, atol=1e-9)


def test_a_scenario_sine_and_step_enter_the_robot():
    text = ("{noise_std: 0.0, disturbance: [{kind: sine, joint: 1, amplitude: 2.0, frequency_hz: 3.0, "
            "phase_rad: 0.5}, {kind: step, joint: 3, amplitude: 5.0, t_s: 1.0}]}")
    _, station, diagram, context = _station(text)
    _, station0, diagram0, context0 = _station("{noise_std: 0.0}")
    M = station.plant.CalcMassMatrix(station.plant.GetMyContextFromRoot(context))
    for t in (0.3, 1.2):
        for ctx, dia in ((context, diagram), (context0, diagram0)):
            dia.get_input_port(0).FixValue(ctx, np.zeros(4))
            ctx.SetTime(t)
        force = M @ (_accelerations(station, context) - _accelerations(station0, context0))
        expected = np.array([2.0 * np.sin(2 * np.pi * 3.0 * t + 0.5), 0.0, 5.0 if t >= 1.0 else 0.0, 0.0])
        np.testing.assert_allclose(force, expected, rtol=1e-9, atol=1e-9)


def test_band_limited_noise_has_its_std_and_is_seeded():
    def samples(seed, n=20000):
        noise = BandLimitedNoise([0.5], [20.0], seed, 1e-3)
        simulator = Simulator(noise)
        out, context = [], simulator.get_mutable_context()
        for k in range(n):
            simulator.AdvanceTo(k * 1e-3)
            out.append(noise.get_output_port().Eval(context)[0])
        return np.array(out)

    a, b, c = samples(1), samples(1), samples(2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert 0.45 < a.std() < 0.55  # 20 s of a 20 Hz process: ~800 independent samples, +-5 %
    # band-limited: the lag-1 correlation is a = exp(-2 pi 20 Ts) = 0.882
    assert abs(np.corrcoef(a[:-1], a[1:])[0, 1] - np.exp(-2 * np.pi * 20e-3)) < 0.02


def test_a_payload_event_changes_the_total_mass_at_its_time():
    from scara_drake.sim.closed_loop import build_closed_loop

    loop = build_closed_loop(Scenario(reference="setpoint1", duration_s=0.2, noise_std=0.0).replace(
        robot={"payload_events": [{"t_s": 0.05, "payload_kg": 2.0}]}), log=False)
    simulator = loop.create_simulator()
    plant = loop.plant
    mass = lambda: plant.CalcTotalMass(plant.GetMyContextFromRoot(simulator.get_context()))  # noqa: E731
    before = mass()
    loop.advance_to(simulator, 0.049)
    assert mass() == before
    loop.advance_to(simulator, 0.051)
    assert mass() == pytest.approx(before + 2.0, abs=1e-12)
    assert simulator.get_context().get_time() == pytest.approx(0.051)


def test_the_actuation_delay_applies_the_command_one_period_late():
    from scara_drake.sim.closed_loop import build_closed_loop

    def applied(delay):
        loop = build_closed_loop(Scenario(reference="setpoint3", duration_s=0.05, noise_std=0.0).replace(
            robot={"actuation_delay_s": delay}), log=False)
        simulator = loop.create_simulator()
        station, controller = loop.station, loop.controller
        out = []
        for k in range(1, 30):
            simulator.AdvanceTo(k * 1e-3 + 5e-4)
            ctx = simulator.get_context()
            out.append((controller.GetOutputPort("u").Eval(controller.GetMyContextFromRoot(ctx)).copy(),
                        station.GetOutputPort("u_applied").Eval(station.GetMyContextFromRoot(ctx)).copy()))
        return out

    for u, u_applied in applied(0.0):
        assert np.array_equal(u, u_applied)
    delayed = applied(0.002)
    for k in range(2, len(delayed)):
        assert np.array_equal(delayed[k][1], delayed[k - 2][0])


def test_sensor_bias_and_resolution():
    text = "{noise_std: 0.0, sensor: {bias: [0.0, 0.0, 1.0e-4, 0.0], resolution: [1.0e-3, 0.0, 0.0, 0.0]}}"
    _, station, diagram, context = _station(text, q0=(0.12345, 0.5, 0.1, 0.0))
    diagram.get_input_port(0).FixValue(context, np.zeros(4))
    y = station.GetOutputPort("y").Eval(station.GetMyContextFromRoot(context))
    np.testing.assert_allclose(y, [0.123, 0.5, 0.1001, 0.0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("text, field", [
    ("disturbance: [{kind: wobble}]", "disturbance[0].kind"),
    ("disturbance: [{kind: sine, joint: 5}]", "disturbance[0].joint"),
    ("disturbance: [{kind: noise, bandwidth_hz: 900}]", "disturbance[0].bandwidth_hz"),
    ("disturbance: [{kind: sine, frequency_hz: 0}]", "disturbance[0].frequency_hz"),
    ("robot: {coulomb: [1, 2]}", "robot.coulomb"),
    ("robot: {coulomb: [1, 2, -3, 4]}", "robot.coulomb"),
    ("robot: {actuation_delay_s: 0.00033}", "robot.actuation_delay_s"),
    ("robot: {payload_events: [{t_s: 2, payload_kg: 1}, {t_s: 1, payload_kg: 0}]}", "robot.payload_events[1].t_s"),
    ("robot: {payload_events: [{t_s: 2, payload_kg: 99}]}", "robot.payload_events[0].payload_kg"),
    ("sensor: {bias: [0, 0, 2, 0]}", "sensor.bias"),
    ("sensor: {resolution: [0, -1, 0, 0]}", "sensor.resolution"),
])
def test_bad_perturbations_are_refused_naming_the_field(text, field):
    with pytest.raises(ScenarioError, match=rf"scenario field {__import__('re').escape(field)} "):
        load_scenario(data=text)
