"""JointLimitForces: the URDF joint stops as a spring-damper of C++ primitives (issue #13)."""

import numpy as np
import pytest

from scara_drake.sim.joint_limits import DAMPING_ONSET, JointLimitForces, limit_counts


@pytest.fixture(scope="module")
def limits(model):
    return JointLimitForces(model)


def evaluate(system, x_drake):
    context = system.CreateDefaultContext()
    system.GetInputPort("plant_state").FixValue(context, x_drake)
    return system.GetOutputPort("generalized_force").Eval(context)


def one_sided(limits, q, v):
    """The law as first written (Python, per-joint branches): the reference."""
    below, above = q < limits.lower, q > limits.upper
    pen = np.where(below, q - limits.lower, 0.0) + np.where(above, q - limits.upper, 0.0)
    damping = np.where(below & (v < 0), v, 0.0) + np.where(above & (v > 0), v, 0.0)
    return -limits.k * pen - limits.c * damping


def test_no_force_inside_the_limits(limits, params):
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(params.q_lower, params.q_upper)
        v = rng.normal(size=4)
        np.testing.assert_array_equal(evaluate(limits, np.concatenate([q, v])), np.zeros(4))


def test_the_primitives_equal_the_one_sided_spring_damper(limits, params):
    """Beyond a stop, moving out or back, by more than the onset |v| / K: the C++ diagram, the
    numpy law and the original per-joint branches agree to round-off."""
    rng = np.random.default_rng(1)
    span = np.array(params.q_upper) - np.array(params.q_lower)
    worst = 0.0
    for _ in range(200):
        q = rng.uniform(np.array(params.q_lower) - 0.02 * span, np.array(params.q_upper) + 0.02 * span)
        v = rng.normal(scale=0.5, size=4)
        beyond = (q < params.q_lower) | (q > params.q_upper)
        penetration = np.maximum(np.array(params.q_lower) - q, q - np.array(params.q_upper))
        if np.any(beyond & (penetration < np.abs(v) / DAMPING_ONSET)):
            continue  # within the onset ramp (< 1 um at 1 m/s): tested below
        tau = evaluate(limits, np.concatenate([q, v]))
        expected = one_sided(limits, q, v)
        np.testing.assert_allclose(tau, limits.force(q, v), rtol=1e-12, atol=1e-9)
        worst = max(worst, float(np.abs(tau - expected).max()))
    assert worst < 1e-8  # N m or N; the forces are up to ~1e3


def test_the_damper_ramps_in_over_the_onset(limits, params):
    q = np.array(params.q_upper) + np.array([0.0, 0.0, 2e-7, 0.0])
    v = np.array([0.0, 0.0, 1.0, 0.0])  # 1 m/s into the upper stop, 0.2 um in: K pen = 0.2 m/s of damping
    tau = evaluate(limits, np.concatenate([q, v]))
    assert tau[2] == pytest.approx(-limits.k[2] * 2e-7 - limits.c[2] * DAMPING_ONSET * 2e-7, rel=1e-9)


def test_limit_counts_from_sampled_positions(params):
    q = np.tile(params.q_mid, (5, 1))
    q[1:3, 2] = params.q_lower[2] - 1e-3
    assert limit_counts(q, params.q_lower, params.q_upper) == {
        "joint1_at_limit_updates": 0, "joint2_at_limit_updates": 0, "joint3_at_limit_updates": 2,
        "joint4_at_limit_updates": 0}


def test_no_python_on_the_continuous_path(limits):
    """Every subsystem is a Drake C++ primitive (a Python system would run at every stage)."""
    kinds = {type(s).__module__ for s in limits.GetSystems()}
    assert kinds == {"pydrake.systems.primitives"}
