"""ScaraParameters from the URDF, the plant builders and the state-order mapping (issue #2)."""

import numpy as np
import pytest
from pydrake.systems.framework import DiagramBuilder

from scara_drake import (
    ModelStructureError,
    ScaraModel,
    ScaraParameters,
    add_scara_plant,
    apply_parameters,
    default_urdf_path,
    make_plant,
)
from scara_drake.base.state import (
    DRAKE_INDEX_OF_PAPER,
    drake_from_paper,
    join,
    paper_from_drake,
    paper_matrix_from_drake,
    split,
)
from scara_drake.robot.crosscheck import DrakeReference, random_states


def test_defaults_are_the_documented_assumption():
    p = ScaraParameters.from_urdf()
    assert p.m == (8.0, 5.0, 1.5, 1.0)
    assert p.l == (0.325, 0.275)
    assert p.d == (0.325 / 2, 0.275 / 2)
    assert p.b == (1.0, 0.5, 2.0, 0.01)
    assert p.g == pytest.approx(9.81)
    np.testing.assert_allclose(p.I, [8 * 0.325**2 / 12, 5 * 0.275**2 / 12, 0.5 * 1.5 * 0.02**2,
                                     0.5 * 1.0 * 0.05**2], rtol=1e-12)
    np.testing.assert_allclose(p.q_upper, [np.radians(105), np.radians(150), 0.21, 2 * np.pi])
    np.testing.assert_allclose(p.q_lower, [-np.radians(105), -np.radians(150), 0.0, -2 * np.pi])


def test_p_constants():
    p = ScaraParameters.from_urdf()
    m1, m2, m3, m4 = p.m
    l1, l2 = p.l
    d1, d2 = p.d
    i1, i2, i3, i4 = p.I
    np.testing.assert_allclose(p.p, [
        i1 + i2 + i3 + i4 + m1 * d1**2 + m2 * (l1**2 + d2**2) + (m3 + m4) * (l1**2 + l2**2),
        2 * (l1 * d2 * m2 + l1 * l2 * (m3 + m4)),
        i2 + i3 + i4 + m2 * d2**2 + (m3 + m4) * l2**2,
        m3 + m4,
        i4,
    ], rtol=1e-15)


def test_default_urdf_path_is_packaged():
    assert default_urdf_path().is_file()
    assert default_urdf_path().name == "scara.urdf"


def test_perturbations():
    p = ScaraParameters.from_urdf()
    assert p.with_m2_change(0.6).m[1] == pytest.approx(8.0)
    assert p.scaled(m2=1.6).m == (8.0, 8.0, 1.5, 1.0)
    assert p.scaled(b=0.5).b == (0.5, 0.25, 1.0, 0.005)
    q = p.with_payload(2.0, radius=0.05)
    assert q.m[3] == 3.0 and q.I[3] == pytest.approx(p.I[3] + 0.5 * 2.0 * 0.05**2)
    assert p.m == (8.0, 5.0, 1.5, 1.0)  # frozen: the original is unchanged
    with pytest.raises(ValueError, match="unknown parameter 'x2'"):
        p.scaled(x2=2)


@pytest.mark.parametrize("field,value,rule", [
    ("m", (8.0, 0.0, 1.5, 1.0), r"m\[1\] = 0.0: masses must be finite and > 0"),
    ("I", (1.0, -1.0, 1.0, 1.0), r"I\[1\] = -1.0: inertias must be"),
    ("b", (1.0, 0.5, -2.0, 0.0), r"b\[2\] = -2.0: friction"),
    ("l", (0.3,), "l must have 2 entries"),
])
def test_non_physical_parameters_are_rejected(field, value, rule):
    with pytest.raises(ValueError, match=rule):
        ScaraParameters.from_urdf().replace(**{field: value})


def test_state_mapping_round_trip_and_meaning():
    plant = make_plant()
    context = plant.CreateDefaultContext()
    q = np.array([0.1, 0.2, 0.05, 0.4])
    v = np.array([1.0, 2.0, 0.3, 4.0])
    x_paper = np.array([0.1, 1.0, 0.2, 2.0, 0.05, 0.3, 0.4, 4.0])
    assert np.array_equal(join(q, v), x_paper)
    plant.SetPositionsAndVelocities(context, drake_from_paper(x_paper))
    # Drake's own accessors, by joint name, see the paper's meaning of each entry
    for i, name in enumerate(["shoulder", "elbow", "quill", "wrist"]):
        joint = plant.GetJointByName(name)
        assert joint.GetOnePosition(context) == q[i]
        assert joint.GetOneVelocity(context) == v[i]
    assert np.array_equal(paper_from_drake(drake_from_paper(x_paper)), x_paper)
    qq, vv = split(x_paper)
    assert np.array_equal(qq, q) and np.array_equal(vv, v)
    perm = np.eye(8)[DRAKE_INDEX_OF_PAPER]
    a = np.arange(64.0).reshape(8, 8)
    assert np.array_equal(paper_matrix_from_drake(a), perm @ a @ perm.T)


def test_make_plant_is_standalone_and_discrete_option():
    plant = make_plant()
    assert plant.is_finalized() and plant.num_positions() == 4 and plant.num_actuators() == 4
    assert not plant.geometry_source_is_registered()
    assert plant.time_step() == 0.0
    assert make_plant(time_step=1e-3).time_step() == 1e-3
    with pytest.raises(ValueError, match="time_step"):
        make_plant(time_step=-1.0)


def test_diagram_helper_adds_scene_graph():
    builder = DiagramBuilder()
    plant, scene_graph = add_scara_plant(builder)
    assert plant.geometry_source_is_registered()
    diagram = builder.Build()
    assert diagram.GetSubsystemByName("scara_plant") is plant


def test_perturbed_plant_in_context_matches_perturbed_model():
    """apply_parameters() makes the plant simulate a different robot than the nominal model."""
    nominal = ScaraParameters.from_urdf()
    real = nominal.with_m2_change(0.6).with_payload(1.5, 0.04).scaled(b2=1.5)
    ref = DrakeReference(params=real)
    xs, us = random_states(nominal, 20, seed=7)
    real_model, nominal_model = ScaraModel(real), ScaraModel(nominal)
    worst_real = worst_nominal = 0.0
    for x, u in zip(xs, us):
        xd = ref.xdot(x, u)
        worst_real = max(worst_real, np.abs(xd - real_model.xdot(x, u)).max() / np.abs(xd).max())
        worst_nominal = max(worst_nominal, np.abs(xd - nominal_model.xdot(x, u)).max() / np.abs(xd).max())
        a, _ = ref.autodiff(x, u)
        assert np.abs(a - real_model.jacobians(x, u)[0]).max() <= 1e-8 * np.abs(a).max()
    assert worst_real < 1e-12
    assert worst_nominal > 1e-2  # the nominal model really is wrong for this robot


def test_diagram_plant_can_be_perturbed():
    builder = DiagramBuilder()
    plant, _ = add_scara_plant(builder)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    apply_parameters(plant, plant_context, ScaraParameters.from_urdf().with_m2_change(0.6))
    assert plant.GetBodyByName("arm2").get_mass(plant_context) == pytest.approx(8.0)


def test_perturbed_robot_is_the_plants_default(params):
    """make_plant(params=...) writes the perturbed robot into the URDF it parses, so every
    default context simulates it: its dynamics equal the perturbed model's and the
    context-parameter route's (apply_parameters) to round-off."""
    real = params.with_m2_change(0.6).with_payload(1.5, 0.04).scaled(b2=1.5, m3=0.7)
    plant = make_plant(params=real)
    read = ScaraParameters.from_plant(plant)
    for name in ("m", "I", "b", "l", "d"):
        np.testing.assert_allclose(getattr(read, name), getattr(real, name), rtol=1e-14, atol=1e-15)
    via_context = make_plant()
    context = via_context.CreateDefaultContext()
    apply_parameters(via_context, context, real)
    default = plant.CreateDefaultContext()
    xs, us = random_states(params, 10, seed=3)
    for x, u in zip(xs, us):
        for p, c in ((plant, default), (via_context, context)):
            p.SetPositionsAndVelocities(c, drake_from_paper(x))
            p.get_actuation_input_port().FixValue(c, u)
        a = plant.EvalTimeDerivatives(default).CopyToVector()
        b = via_context.EvalTimeDerivatives(context).CopyToVector()
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())
        np.testing.assert_allclose(paper_from_drake(a), ScaraModel(real).xdot(x, u), rtol=0,
                                   atol=1e-11 * np.abs(a).max())


def test_perturbed_urdf_refuses_geometry_changes(params):
    with pytest.raises(ValueError, match="geometry cannot be perturbed"):
        make_plant(params=params.scaled(d2=1.2))


def test_apply_parameters_refuses_geometry_changes():
    plant = make_plant()
    with pytest.raises(ValueError, match="geometry cannot be perturbed"):
        apply_parameters(plant, plant.CreateDefaultContext(), ScaraParameters.from_urdf().scaled(l1=1.1))


URDF_HEAD = '<?xml version="1.0"?><robot name="r"><link name="base"/>'


def _write(tmp_path, text):
    path = tmp_path / "robot.urdf"
    path.write_text(text)
    return path


def test_missing_urdf(tmp_path):
    with pytest.raises(FileNotFoundError, match="URDF file not found"):
        ScaraParameters.from_urdf(tmp_path / "nope.urdf")


def test_malformed_urdf(tmp_path):
    with pytest.raises(ModelStructureError, match="could not be parsed"):
        ScaraParameters.from_urdf(_write(tmp_path, "<robot><link"))


def test_urdf_without_four_joints(tmp_path):
    text = URDF_HEAD + """<link name="a"><inertial><mass value="1"/>
      <inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial></link>
      <joint name="j" type="revolute"><parent link="base"/><child link="a"/><axis xyz="0 0 1"/>
      <limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"""
    with pytest.raises(ModelStructureError, match="expected 4 moving joints"):
        ScaraParameters.from_urdf(_write(tmp_path, text))


@pytest.mark.parametrize("packaged,edited,match", [
    pytest.param('<origin xyz="0 0 -0.16" rpy="0 0 0"/>\n    <axis xyz="0 0 -1"/>',
                 '<origin xyz="0 0 -0.16" rpy="0 0 0"/>\n    <axis xyz="0 0 1"/>',
                 "joint 4 'wrist' axis must be", id="wrong_wrist_axis"),
    pytest.param('<origin xyz="0 0 0" rpy="0 0 0"/>\n      <mass value="1.0"/>',
                 '<origin xyz="0.01 0 0" rpy="0 0 0"/>\n      <mass value="1.0"/>',
                 "link 'tool' is 0.01 m off", id="off_axis_tool_mass"),
    pytest.param('izz="0.00125"', 'izz="-0.00125"', None, id="non_physical_inertia"),
])
def test_edited_packaged_urdf_is_refused(tmp_path, packaged, edited, match):
    """The packaged URDF with one edit: ``packaged`` (which it holds) becomes ``edited``."""
    text = default_urdf_path().read_text()
    assert packaged in text
    with pytest.raises(ModelStructureError, match=match):
        ScaraParameters.from_urdf(_write(tmp_path, text.replace(packaged, edited)))


def test_mid_range_positions():
    p = ScaraParameters.from_urdf()
    np.testing.assert_allclose(p.q_mid, [0.0, 0.0, 0.105, 0.0], atol=1e-15)
    free = p.replace(q_lower=(-np.inf,) * 4, q_upper=(np.inf,) * 4)
    assert np.array_equal(free.q_mid, np.zeros(4))  # no limits: the middle is taken as 0
