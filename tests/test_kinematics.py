"""Tool-point kinematics against Drake's own frames (the plant parsed from the URDF).

Measured at 1000 random configurations inside the joint limits (seed 0): forward
position error 1.1e-16 m, yaw error 1.1e-15 rad; inverse(forward(q)) recovers q within
2.8e-12 (worst near the straight arm, theta2 ~ 0, where acos is ill-conditioned). The
tolerances below are 1e-12 m / rad for the forward map and 1e-9 for the round trip.
"""

import numpy as np
import pytest

from scara_drake.robot.kinematics import ScaraKinematics, UnreachableError
from scara_drake.robot.plant import make_plant, scara_joints

TOOL_OFFSET = (0.03, -0.01, -0.07)  # a fingertip: off the wrist axis, below the flange


@pytest.fixture(scope="module")
def drake():
    plant = make_plant()
    return plant, plant.CreateDefaultContext(), scara_joints(plant)[3].child_body()


def random_q(kin, n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(np.array(kin.q_lower), np.array(kin.q_upper), size=(n, 4))


def drake_yaw(R):
    return np.arctan2(R[1, 0], R[0, 0])


def wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


def test_geometry_is_read_from_the_urdf():
    kin = ScaraKinematics.from_urdf()
    # scara.urdf: shoulder at z = 0.38, elbow 0.325 along arm1, quill 0.275 along arm2 and
    # 0.11 below it, flange 0.16 below the quill joint.
    assert kin.shoulder_xy == (0.0, 0.0)
    assert kin.l1 == pytest.approx(0.325, abs=1e-15) and kin.l2 == pytest.approx(0.275, abs=1e-15)
    assert kin.z0 == pytest.approx(0.38 - 0.11 - 0.16, abs=1e-15)
    assert kin.z_range == pytest.approx((0.11, 0.32), abs=1e-15)
    # |theta2| <= 150 deg keeps the wrist at least sqrt(l1^2 + l2^2 - 2 l1 l2 cos 30deg) away
    assert kin.reach == pytest.approx((np.sqrt(0.325**2 + 0.275**2 - 2 * 0.325 * 0.275 * np.cos(np.pi / 6)), 0.6))


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), TOOL_OFFSET])
def test_forward_matches_drake_at_random_configurations(drake, offset):
    plant, context, tool = drake
    kin = ScaraKinematics.from_plant(plant, tool_offset=offset)
    qs = random_q(kin, 300, seed=1)
    p, yaw = kin.forward(qs)  # vectorized
    for q, p_k, yaw_k in zip(qs, p, yaw):
        plant.SetPositions(context, q)
        X = plant.EvalBodyPoseInWorld(context, tool)
        p_drake = plant.CalcPointsPositions(context, tool.body_frame(), np.reshape(offset, (3, 1)),
                                            plant.world_frame()).ravel()
        np.testing.assert_allclose(p_k, p_drake, rtol=0, atol=1e-12)
        assert abs(wrap(yaw_k - drake_yaw(X.rotation().matrix()))) < 1e-12
        # the tool's z axis stays vertical: yaw is the whole orientation
        np.testing.assert_allclose(X.rotation().matrix()[:, 2], [0, 0, 1], atol=1e-12)


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), TOOL_OFFSET])
def test_inverse_recovers_the_configuration(offset):
    kin = ScaraKinematics.from_urdf(tool_offset=offset)
    qs = random_q(kin, 1000, seed=2)
    worst = 0.0
    for q in qs:
        p, yaw = kin.forward(q)
        q_ik = kin.inverse(p, yaw, elbow=kin.elbow_of(q), q4_near=q[3])
        worst = max(worst, np.max(np.abs(q_ik - q)))
    assert worst < 1e-9


def test_the_two_elbows_reach_the_same_pose_mirrored(drake):
    plant, context, tool = drake
    kin = ScaraKinematics.from_plant(plant)
    p, yaw = np.array([0.35, 0.2, 0.2]), 0.4
    up = kin.inverse(p, yaw, elbow="up")
    down = kin.inverse(p, yaw, elbow="down")
    assert up[1] > 0 > down[1]
    assert up[1] == pytest.approx(-down[1], abs=1e-12)
    for q in (up, down):
        plant.SetPositions(context, q)
        X = plant.EvalBodyPoseInWorld(context, tool)
        np.testing.assert_allclose(X.translation(), p, atol=1e-12)
        assert abs(wrap(drake_yaw(X.rotation().matrix()) - yaw)) < 1e-12


def test_wrist_angle_is_the_one_nearest_the_hint():
    kin = ScaraKinematics.from_urdf()
    p, yaw = np.array([0.4, 0.1, 0.15]), 0.3
    q0 = kin.inverse(p, yaw, q4_near=0.0)
    assert 0.0 < q0[3] < np.pi  # theta4 = theta1 + theta2 - yaw = 0.85 rad here
    q_minus = kin.inverse(p, yaw, q4_near=q0[3] - 2 * np.pi + 0.5)
    assert q_minus[3] == pytest.approx(q0[3] - 2 * np.pi, abs=1e-12)
    # a hint beyond the +-360 deg limit still gets an angle inside it
    q_far = kin.inverse(p, yaw, q4_near=100.0)
    assert kin.q_lower[3] <= q_far[3] <= kin.q_upper[3]


@pytest.mark.parametrize("p, yaw, elbow, words", [
    ((0.7, 0.0, 0.2), 0.0, "up", "reach"),                 # beyond l1 + l2 = 0.6 m
    ((0.01, 0.0, 0.2), 0.0, "up", "reach"),                # inside |l1 - l2| = 0.05 m
    ((0.1, 0.0, 0.2), 0.0, "up", "theta2 (elbow)"),         # would need |theta2| > 150 deg
    ((0.3, 0.1, 0.5), 0.0, "up", "theta3 (quill)"),         # above the quill stroke
    ((-0.3, -0.3, 0.2), 0.0, "up", "theta1 (shoulder)"),    # behind the robot: shoulder past 105 deg
])
def test_unreachable_poses_name_the_value_and_the_rule(p, yaw, elbow, words):
    kin = ScaraKinematics.from_urdf()
    with pytest.raises(UnreachableError, match=r"\(") as err:
        kin.inverse(p, yaw, elbow=elbow)
    assert words in str(err.value)


def test_bad_elbow_name():
    with pytest.raises(ValueError, match="elbow = 'left'"):
        ScaraKinematics.from_urdf().inverse((0.4, 0, 0.2), 0.0, elbow="left")
