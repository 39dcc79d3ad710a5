"""How to unit-test your own LeafSystem against the project's plant (pytest).

``ToolPoseSensor`` (examples/custom_diagram.py) computes the tool pose from a state with
the closed-form kinematics; these tests check it against Drake's MultibodyPlant parsed
from the project's URDF: wired in a diagram to the plant's state port, at random states,
its output must equal the pose of the plant's tool body. The same pattern fits any
LeafSystem: fix or connect its inputs, evaluate its output ports, compare with the plant.

Run: ``python -m pytest examples/test_my_leaf_system.py`` (tests/test_examples.py runs it).
"""

import numpy as np
import pytest
from custom_diagram import ToolPoseSensor  # pytest puts this folder on sys.path
from pydrake.systems.framework import DiagramBuilder

from scara_drake.robot.kinematics import ScaraKinematics
from scara_drake.robot.plant import add_scara_plant, make_plant, scara_joints


@pytest.fixture(scope="module")
def kinematics():
    return ScaraKinematics.from_urdf()


def random_states(kinematics, n, seed=0):
    """Drake-ordered states [q; v] with q inside the joint limits."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(kinematics.q_lower, kinematics.q_upper, size=(n, 4))
    return np.hstack([q, rng.normal(size=(n, 4))])


def test_ports_and_structure(kinematics):
    system = ToolPoseSensor(kinematics)
    assert system.num_input_ports() == 1 and system.get_input_port(0).get_name() == "state"
    assert system.get_input_port(0).size() == 8
    assert system.num_output_ports() == 1 and system.get_output_port(0).get_name() == "tool_pose"
    context = system.CreateDefaultContext()
    assert context.num_total_states() == 0  # stateless
    assert system.HasDirectFeedthrough(0, 0)  # the pose is a function of the state input


def test_in_a_diagram_it_equals_the_plants_tool_pose(kinematics):
    builder = DiagramBuilder()
    plant, _ = add_scara_plant(builder)
    sensor = builder.AddSystem(ToolPoseSensor(kinematics))
    builder.Connect(plant.get_state_output_port(), sensor.GetInputPort("state"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    sensor_context = sensor.GetMyContextFromRoot(context)
    tool = scara_joints(plant)[3].child_body()
    for x in random_states(kinematics, 200):
        plant.SetPositionsAndVelocities(plant_context, x)
        pose = sensor.GetOutputPort("tool_pose").Eval(sensor_context)
        X = plant.EvalBodyPoseInWorld(plant_context, tool)
        R = X.rotation().matrix()
        np.testing.assert_allclose(pose[:3], X.translation(), rtol=0, atol=1e-12)
        assert abs(np.angle(np.exp(1j * (pose[3] - np.arctan2(R[1, 0], R[0, 0]))))) < 1e-12


def test_the_pose_depends_on_the_positions_only(kinematics):
    """Every port of the loop carries [q; v]: the velocities (the last four) do not move the tool."""
    sensor = ToolPoseSensor(kinematics)
    context = sensor.CreateDefaultContext()
    for x in random_states(kinematics, 20, seed=1):
        sensor.get_input_port(0).FixValue(context, x)
        pose = sensor.get_output_port(0).Eval(context).copy()
        sensor.get_input_port(0).FixValue(context, np.concatenate([x[:4], 10.0 * x[4:] + 1.0]))
        np.testing.assert_array_equal(sensor.get_output_port(0).Eval(context), pose)


def test_a_different_urdf_gives_a_different_tool_pose(kinematics, tmp_path):
    """The kinematics are read from the plant, not typed in: a longer arm 2 moves the tool."""
    from scara_drake.robot.parameters import default_urdf_path

    text = default_urdf_path().read_text().replace('<origin xyz="0.275 0 -0.11" rpy="0 0 0"/>',
                                                   '<origin xyz="0.300 0 -0.11" rpy="0 0 0"/>')
    urdf = tmp_path / "longer.urdf"
    urdf.write_text(text)
    longer = ScaraKinematics.from_plant(make_plant(urdf))
    assert longer.l2 == pytest.approx(0.300)
    system = ToolPoseSensor(longer)
    context = system.CreateDefaultContext()
    system.get_input_port(0).FixValue(context, np.zeros(8))
    np.testing.assert_allclose(system.get_output_port(0).Eval(context)[:2], [0.625, 0.0], atol=1e-12)
