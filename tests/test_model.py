"""Cross-checks of the analytic ScaraModel against Drake's MultibodyPlant (issue #2, item 6).

Tolerances: measured errors at 200 random states are ~1e-15 relative for the model
quantities and ~1e-14 for the Jacobians; the bounds are 1e-12 (model) and 1e-8
(linearizations, the issue's requirement). Central differences (h = 1e-6) measured
~8e-8 relative; bounded at 1e-6.
"""

import numpy as np
import pytest

from scara_drake import ScaraModel, ScaraParameters
from scara_drake.base.state import split
from scara_drake.robot.crosscheck import (
    TOLERANCES,
    DrakeReference,
    finite_difference_jacobians,
    model_terms,
    random_states,
    run_checks,
)

N_STATES = 200


@pytest.fixture(scope="module")
def ref():
    return DrakeReference()


@pytest.fixture(scope="module")
def samples(model):
    return random_states(model.params, N_STATES, seed=42)


def _rel(ours, theirs):
    return np.abs(ours - theirs).max() / max(np.abs(theirs).max(), 1e-300)


def test_random_states_cover_the_ranges(model, samples):
    xs, us = samples
    q, v = split(xs)
    lo, hi = np.array(model.params.q_lower), np.array(model.params.q_upper)
    # at least 80 % of each joint range is visited, and speeds beyond the URDF limits
    assert np.all(q.max(0) - q.min(0) > 0.8 * (hi - lo))
    assert np.all(np.abs(v).max(0) > np.array(model.params.v_limit))
    assert np.all(np.abs(us).max(0) > 0.5 * np.array(model.params.effort_limit))


@pytest.mark.parametrize("quantity", ["mass_matrix", "coriolis", "gravity", "friction"])
def test_model_terms_equal_drake(model, ref, samples, quantity):
    xs, _ = samples
    ours = model_terms(model, xs)[quantity]  # the model's side; Drake's below is the oracle
    for x, o in zip(xs, ours):
        theirs = getattr(ref, quantity)(x)
        assert _rel(o, theirs) <= 1e-12, (quantity, x)


def test_mass_matrix_inverse_by_cofactors(model, samples):
    q, _ = split(samples[0])
    prod = model.mass_matrix_inverse(q) @ model.mass_matrix(q)
    assert np.abs(prod - np.eye(4)).max() < 1e-12


def test_coriolis_vector_is_matrix_times_velocity(model, samples):
    q, v = split(samples[0])
    c = np.einsum("nij,nj->ni", model.coriolis_matrix(q, v), v)
    assert np.abs(c - model.coriolis(q, v)).max() < 1e-12


def test_f_plus_g_u_equals_drake_time_derivatives(model, ref, samples):
    xs, us = samples
    ours = model.f(xs) + np.einsum("nij,nj->ni", model.g(xs), us)
    for x, u, o in zip(xs, us, ours):
        assert _rel(o, ref.xdot(x, u)) <= 1e-12


def test_single_state_xdot_equals_the_vectorized_path(model, samples):
    xs, us = samples
    batch = model.xdot(xs, us)
    for k in range(len(xs)):
        assert np.abs(model.xdot(xs[k], us[k]) - batch[k]).max() <= 1e-13 * np.abs(batch[k]).max()


def test_single_state_inverse_dynamics_equals_the_vectorized_path(model, samples):
    xs, us = samples
    q, v = split(xs)
    a = model.accelerations(q, v, us)
    batch = model.inverse_dynamics(q, v, a)
    for k in range(len(xs)):
        assert np.abs(model.inverse_dynamics(q[k], v[k], a[k]) - batch[k]).max() <= 1e-12 * np.abs(batch[k]).max()


def test_inverse_dynamics_inverts_forward_dynamics(model, samples):
    xs, us = samples
    q, v = split(xs)
    a = model.accelerations(q, v, us)
    assert np.abs(model.inverse_dynamics(q, v, a) - us).max() <= 1e-12 * np.abs(us).max()
    for k in range(20):  # the scalar path too
        assert np.abs(model.inverse_dynamics(q[k], v[k], a[k]) - us[k]).max() <= 1e-11 * np.abs(us).max()


@pytest.mark.parametrize("method", ["taylor", "autodiff"])
def test_jacobians_equal_drake_linearization(model, ref, samples, method):
    xs, us = samples
    a, b = model.jacobians(xs, us)
    worst_a = worst_b = 0.0
    for x, u, ai, bi in zip(xs, us, a, b):
        ad, bd = getattr(ref, method)(x, u)
        worst_a = max(worst_a, _rel(ai, ad))
        worst_b = max(worst_b, _rel(bi, bd))
    assert worst_a <= 1e-8
    assert worst_b <= 1e-8


def test_jacobians_equal_central_differences(model, samples):
    xs, us = samples
    a, b = model.jacobians(xs, us)
    for x, u, ai, bi in zip(xs[:60], us[:60], a, b):
        fa, fb = finite_difference_jacobians(model, x, u)
        assert _rel(ai, fa) <= 1e-6
        assert _rel(bi, fb) <= 1e-6


def test_single_state_fast_path_equals_the_vectorized_path(model, samples):
    """One state takes the scalar code path (the controller's); a batch the numpy one.
    Measured max relative difference over 200 states: 4e-15."""
    xs, us = samples
    a, b = model.jacobians(xs, us)
    for k in range(len(xs)):
        ak, bk = model.jacobians(xs[k], us[k])
        assert np.abs(ak - a[k]).max() <= 1e-13 * np.abs(a[k]).max()
        assert np.abs(bk - b[k]).max() <= 1e-13 * np.abs(b[k]).max()


def test_a_detects_a_wrong_model():
    """The cross-check can fail: a model with m2 off by 10 % disagrees with Drake."""
    wrong = ScaraModel(ScaraParameters.from_urdf().scaled(m2=1.1))
    ref = DrakeReference()
    xs, us = random_states(wrong.params, 5, seed=3)
    a, _ = wrong.jacobians(xs, us)
    errs = [_rel(ai, ref.taylor(x, u)[0]) for x, u, ai in zip(xs, us, a)]
    assert max(errs) > 1e-3


def test_run_checks_reports_all_quantities_passing():
    results = run_checks(n=20, seed=5)
    assert {r.name for r in results} == set(TOLERANCES)
    assert all(r.passed for r in results), [r for r in results if not r.passed]


def test_bad_shapes_are_rejected(model):
    with pytest.raises(ValueError, match="last dimension of 8"):
        model.jacobians(np.zeros(7), np.zeros(4))
    with pytest.raises(ValueError, match="u must have a last dimension of 4"):
        model.jacobians(np.zeros(8), np.zeros(3))


def test_check_model_cli_reports_every_quantity(cli):
    proc = cli("check-model", "--states", "20", "--timing-repeats", "50")
    assert proc.code == 0, proc.err
    for name in TOLERANCES:
        assert name in proc.out
    assert "all checks passed" in proc.out and "Drake autodiff" in proc.out


def test_check_model_cli_bad_input(tmp_path, cli):
    proc = cli("check-model", "--urdf", tmp_path / "none.urdf")
    assert proc.code == 2 and "URDF file not found" in proc.err and "Traceback" not in proc.err
    proc = cli("check-model", "--states", "0")
    assert proc.code == 2 and "'0': must be an integer within [1, 100000]" in proc.err
