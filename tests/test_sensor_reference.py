"""PositionSensor, ReferenceSource and the reference trajectories (issue #3, items 4-5)."""

import numpy as np
import pytest

from scara_drake import ScaraParameters
from scara_drake.base.errors import TrajectoryError
from scara_drake.base.state import drake_from_paper
from scara_drake.robot.reference import load_csv, resolve, setpoint, setpoint_names
from scara_drake.sim.reference_source import ReferenceSource
from scara_drake.sim.sensor import PositionSensor


def _y(sensor, t, q=(0.0, 0.0, 0.0, 0.0)):
    context = sensor.CreateDefaultContext()
    context.SetTime(t)
    sensor.GetInputPort("plant_state").FixValue(context, np.concatenate([q, np.zeros(4)]))
    return sensor.GetOutputPort("y").Eval(context).copy()


def test_noise_free_sensor_measures_positions():
    q = np.array([0.1, -0.2, 0.05, 1.0])
    assert np.array_equal(_y(PositionSensor(), 0.37, q), q)


def test_noise_is_seeded_held_and_has_the_configured_std():
    s1, s2, s3 = PositionSensor(1e-3, seed=1), PositionSensor(1e-3, seed=1), PositionSensor(1e-3, seed=2)
    assert np.array_equal(_y(s1, 0.0105), _y(s2, 0.0105))
    assert not np.array_equal(_y(s1, 0.0105), _y(s3, 0.0105))
    assert np.array_equal(_y(s1, 0.0101), _y(s1, 0.0109))  # held over the sample [10, 11) ms
    assert not np.array_equal(_y(s1, 0.0101), _y(s1, 0.0111))
    # order of evaluation does not matter (noise(k) is a pure function of (seed, k))
    late_first = s1.noise(20000).copy()
    assert np.array_equal(PositionSensor(1e-3, seed=1).noise(20000), late_first)
    samples = np.array([s1.noise(k) for k in range(20000)])
    assert np.std(samples, axis=0) == pytest.approx(np.full(4, 1e-3), rel=0.03)  # 20000 draws: ~0.5 %
    assert np.abs(np.mean(samples, axis=0)).max() < 3e-5


def test_sensor_rejects_bad_noise():
    with pytest.raises(ValueError, match="noise_std"):
        PositionSensor(-1.0)


@pytest.mark.parametrize("name", setpoint_names())
def test_setpoints_are_inside_limits_start_off_reference_and_are_consistent(name):
    params = ScaraParameters.from_urdf()
    traj = setpoint(name)
    traj.check_limits(params, margin=0.005)  # 5 mm / 5 mrad inside every limit
    assert traj.description
    assert np.abs(traj.x0 - traj.state(0.0)).max() > 0.05  # convergence shows
    t = np.linspace(0.0, traj.duration, 20001)  # h = 0.5 ms: FD error < 1 % of max |qdd| at the 0.15 s steps
    q, qd, qdd = traj.evaluate(t)
    # velocities and accelerations are the derivatives of the positions (central differences)
    h = t[1] - t[0]
    np.testing.assert_allclose((q[2:] - q[:-2]) / (2 * h), qd[1:-1], atol=2e-3 * max(1, np.abs(qd).max()))
    np.testing.assert_allclose((qd[2:] - qd[:-2]) / (2 * h), qdd[1:-1], atol=2e-2 * max(1, np.abs(qdd).max()))


@pytest.mark.parametrize("name", setpoint_names())
def test_scalar_and_vector_evaluation_agree(name):
    traj = setpoint(name)
    t = np.linspace(0.0, traj.duration, 301)
    q, qd, qdd = traj.evaluate(t)
    for k in range(0, 301, 7):
        qs, qds, qdds = traj.evaluate(float(t[k]))
        np.testing.assert_allclose(qs, q[k], rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(qds, qd[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(qdds, qdd[k], rtol=1e-12, atol=1e-10)


def test_eight_distinct_setpoints():
    names = setpoint_names()
    assert names == [f"setpoint{k}" for k in range(1, 9)]
    assert resolve("3").name == "setpoint3"
    with pytest.raises(TrajectoryError, match="unknown reference 'setpoint9'"):
        resolve("setpoint9")


@pytest.mark.parametrize("t", [0.0, 1.234, 1.2345, 9.0])  # on the 1 ms grid (the table) and off it
def test_reference_source_outputs(t):
    traj = setpoint("setpoint4")
    source = ReferenceSource(traj)
    assert [type(s).__name__ for s in source.GetSystems()][0] == "ReferenceTable"  # analytic: one Python table
    context = source.CreateDefaultContext()
    context.SetTime(t)
    q, qd, qdd = traj.evaluate(t)
    x_ref = source.GetOutputPort("x_ref").Eval(context)  # [q; v]
    # the table is the vectorized evaluation of the same formulas: equal to round-off
    np.testing.assert_allclose(x_ref[:4], q, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(x_ref[4:], qd, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(source.GetOutputPort("a_ref").Eval(context), qdd, rtol=1e-13, atol=1e-14)


def test_a_polynomial_reference_plays_in_cpp(tmp_path):
    """A CSV (a Drake PiecewisePolynomial) plays through a TrajectorySource: no Python at all,
    the same values, and at rest outside its span."""
    traj = load_csv(_csv(tmp_path, "t,q1,q2,q3,q4\n0.5,0,0.5,0.1,0\n1,0.5,0.8,0.12,0.5\n2,0.2,0.6,0.08,1.0\n"))
    source = ReferenceSource(traj)
    assert {type(s).__module__ for s in source.GetSystems()} == {"pydrake.systems.primitives"}
    context = source.CreateDefaultContext()
    for t in (0.0, 0.7, 1.5, 2.0, 3.0):
        context.SetTime(t)
        q, qd, qdd = traj.evaluate(t)
        np.testing.assert_allclose(source.GetOutputPort("reference").Eval(context), np.concatenate([q, qd, qdd]),
                                   rtol=1e-12, atol=1e-12)


#: the setpoint tests made of constant and step profiles (piecewise quintics), and the others (sines)
POLYNOMIAL_SETPOINTS = ("setpoint1", "setpoint2", "setpoint3", "setpoint6", "setpoint7")


@pytest.mark.parametrize("name", setpoint_names())
def test_step_setpoints_play_in_cpp_with_the_analytic_values(name):
    """Constant and step profiles are piecewise quintics: the reference plays them through a
    C++ TrajectorySource (no Python callback per sample) with the analytic values on the
    sampling grid and between it, to 12 s (beyond the last step: held, at rest). Measured:
    positions 8.2e-15, velocities 7.5e-14, accelerations 1.1e-12 (of 96 rad/s^2) apart;
    bounds ~10x. Sines stay on the table."""
    traj = setpoint(name)
    source = ReferenceSource(traj)
    if name not in POLYNOMIAL_SETPOINTS:
        assert traj.piecewise_polynomial() is None
        return
    assert {type(s).__module__ for s in source.GetSystems()} == {"pydrake.systems.primitives"}
    context = source.CreateDefaultContext()
    times = np.r_[np.arange(0, 12001, 7) * 1e-3, np.linspace(0.0, 12.0, 997)]
    worst = np.zeros(3)
    for t in times:
        context.SetTime(t)
        value = source.GetOutputPort("reference").Eval(context)
        for i, analytic in enumerate(traj.evaluate(float(t))):
            worst[i] = max(worst[i], np.abs(value[4 * i:4 * i + 4] - analytic).max())
    assert worst[0] <= 1e-13 and worst[1] <= 1e-12 and worst[2] <= 1e-11, worst


def _csv(tmp_path, text):
    path = tmp_path / "traj.csv"
    path.write_text(text)
    return path


def test_csv_trajectory(tmp_path):
    path = _csv(tmp_path, "t,q1,q2,q3,q4\n0,0,0.5,0.1,0\n1,0.5,0.8,0.12,0.5\n2,0.2,0.6,0.08,1.0\n3,0,0.5,0.1,0\n")
    traj = load_csv(path)
    q, qd, qdd = traj.evaluate(np.array([0.0, 1.0, 3.0, 5.0]))
    np.testing.assert_allclose(q[1], [0.5, 0.8, 0.12, 0.5], atol=1e-12)
    np.testing.assert_allclose(qd[0], 0, atol=1e-12)  # at rest at the ends
    np.testing.assert_allclose(q[3], q[2])  # held after the last row
    assert np.all(qd[3] == 0) and np.all(qdd[3] == 0)
    t = np.linspace(0.2, 2.8, 1001)
    qq, qqd, _ = traj.evaluate(t)
    np.testing.assert_allclose(np.gradient(qq, t, axis=0)[5:-5], qqd[5:-5], atol=1e-3)
    assert resolve(str(path)).name == "traj"


@pytest.mark.parametrize("text,message", [
    ("time,q1,q2,q3,q4\n0,0,0,0,0\n1,0,0,0,0\n2,0,0,0,0\n", "header must be t,q1,q2,q3,q4"),
    ("t,q1,q2,q3,q4\n0,0,0,0,0\n1,0,0,0,0\n", "at least 3 rows"),
    ("t,q1,q2,q3,q4\n0,0,0,0,0\n1,0,0,nan,0\n2,0,0,0,0\n",
     r"line 3, column q3 = 'nan': must be a finite number within \[-1000, 1000\]"),
    ("t,q1,q2,q3,q4\n0,0,0,0,0\n2,0,0,0,0\n1,0,0,0,0\n", "strictly increasing"),
    ("t,q1,q2,q3,q4\n0,0,0,0,0\n1,0,0,x,0\n2,0,0,0,0\n", r"line 3, column q3 = 'x': is not a number"),
    ("t,q1,q2,q3,q4\n0,0,0,0\n1,0,0,0,0\n2,0,0,0,0\n", "line 2 has 4 values"),
])
def test_malformed_csv(tmp_path, text, message):
    with pytest.raises(TrajectoryError, match=message):
        load_csv(_csv(tmp_path, text))


def test_csv_outside_limits(tmp_path):
    path = _csv(tmp_path, "t,q1,q2,q3,q4\n0,0,0,0.1,0\n1,0,0,0.5,0\n2,0,0,0.1,0\n")
    message = r"joint 3 = 0.2105 at t = 0.346 s is outside the joint limits \[0, 0.21\]"
    with pytest.raises(TrajectoryError, match=message):
        load_csv(path).check_limits(ScaraParameters.from_urdf())


def test_drake_order_round_trip_for_sensor():
    x = np.arange(8.0)
    sensor = PositionSensor()
    context = sensor.CreateDefaultContext()
    sensor.GetInputPort("plant_state").FixValue(context, drake_from_paper(x))
    assert np.array_equal(sensor.GetOutputPort("y").Eval(context), [0.0, 2.0, 4.0, 6.0])


@pytest.mark.parametrize("name", setpoint_names())
def test_setpoints_are_feasible_for_the_actuators(name):
    """The inverse-dynamics torque along each reference stays below 60 % of the URDF effort
    limits and the speeds below 80 % of the speed limits (measured maxima: 46 % of the
    shoulder limit and 67 % of its speed limit, in setpoint6), so a tracking controller
    has headroom."""
    from scara_drake import ScaraModel

    model = ScaraModel()
    t = np.linspace(0.0, 10.0, 20001)
    q, qd, qdd = setpoint(name).evaluate(t)
    tau = model.inverse_dynamics(q, qd, qdd)
    assert np.all(np.abs(tau).max(axis=0) < 0.6 * np.array(model.params.effort_limit))
    assert np.all(np.abs(qd).max(axis=0) < 0.8 * np.array(model.params.v_limit))
