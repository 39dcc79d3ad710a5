"""Fair comparison (issue #11, item 3): every controller is tuned to the same closed loop at
mid-range, measured on the gain actually applied (scara_drake.control.tuning)."""

import numpy as np
import pytest

from scara_drake.control import registry
from scara_drake.control.held_torque import mid_range_state
from scara_drake.control.tuning import (
    WN,
    ZETA,
    hinf_tuning,
    joint_modes,
    load_stored,
    mid_range_point,
    rho_min_at,
    urdf_digest,
)

TUNED = [n for n in registry.names() if n != "hinf-printed"]


#: the bandwidth each registered controller states: WN, or its entry's ``bandwidth`` option
#: (the default hinf: 30 rad/s, issue #22)
def stated_bandwidth(name):
    return registry.get(name).options.get("bandwidth", WN)


@pytest.mark.parametrize("name", TUNED)
def test_every_controller_has_its_stated_bandwidth(model, name):
    """Per joint, the own row of the closed loop's Jacobian at mid-range, at rest (numerical,
    from the law itself): s^2 + 2 zeta wn s + wn^2 with the stated wn (10 rad/s; hinf 30),
    zeta = 1. Measured: all within 1e-4 (the fits), LQR and H-inf by their fitted Q, the PD with
    its friction counted."""
    c = registry.create(name, model, Ts=1e-3)
    modes = joint_modes(c.closed_loop_jacobian(mid_range_state(model)))
    for wn, zeta, _ in modes:
        assert wn == pytest.approx(stated_bandwidth(name), rel=1e-3) and zeta == pytest.approx(ZETA, rel=1e-3), \
            (name, modes)


def test_the_printed_design_is_softer(model):
    """hinf-printed (eq. 82 as printed, K = R^-1 B^T P, ERRATA E26): per joint wn ~7.07 rad/s,
    zeta 0.64-0.99: half the stiffness its weights were chosen for (10 rad/s)."""
    c = registry.create("hinf-printed", model, Ts=1e-3)
    modes = joint_modes(c.closed_loop_jacobian(mid_range_state(model)))
    for wn, zeta, _ in modes:
        assert wn == pytest.approx(WN / np.sqrt(2), rel=0.01)
        assert 0.6 < zeta < 1.0


def test_the_stored_hinf_tuning_is_this_urdfs(model):
    """data/hinf_tuning.json was fitted for the packaged URDF: rho = 1.2 x the envelope of
    rho_min along the references (26.9), 1.8 x rho_min at mid-range (17.9)."""
    stored = load_stored()
    assert stored.urdf_sha256 == urdf_digest() and hinf_tuning(model) == stored
    assert stored.rho == pytest.approx(stored.margin * stored.rho_envelope, rel=1e-12)
    assert 1.5 < stored.rho / stored.rho_min_mid < 2.0
    x, u = mid_range_point(model)
    assert rho_min_at(model, np.diag(stored.Q), x, u, rtol=1e-4) == pytest.approx(stored.rho_min_mid, rel=1e-3)


def test_the_tune_command_states_each_bandwidth(cli):
    """scara-drake tune prints the weights and every controller's modes at mid-range, measured
    from the gain it applies: its stated bandwidth and 1 for each, the printed design ~7.07
    (ERRATA E26)."""
    done = cli("tune")
    assert done.code == 0, done.err
    assert "rho = 32.339 = 1.2 x 26.949" in done.out
    rows = {line.split()[0]: line for line in done.out.splitlines()[6:]}
    for name in ("hinf", "hinf-parameters", "hinf-nominal", "flatness", "computed-torque", "drake-idc", "lqr", "pd"):
        assert rows[name].count(f"{stated_bandwidth(name):.3f}, 1.000") == 4, rows[name]
    assert rows["hinf-printed"].count(" 7.0") == 4
    refused = cli("tune", "--write")
    assert refused.code == 2 and "--write stores a new fit: give --fit as well" in refused.err
