"""The new claim rows and the agreement summary judge what they are given: each verdict can
say no (issue #23). Fabricated metrics, no simulation: the criteria themselves, in
scara_drake/studies/claims.py and scara_drake/studies/reproduce.py, are under test."""

from __future__ import annotations

import pytest

from scara_drake.studies.claims import JUDGED, PERIOD_SHARE, paper_claims
from scara_drake.studies.reproduce import AGREE_FACTOR, _cells, _moves

TESTS = ["setpoint1", "setpoint2"]
POS = ("x1", "x3", "x5", "x7")


def _metrics(rmse=1e-6, u4=1.0, failures=0, backoffs=0, finite=True, x7=1e-6):
    second = {f"x{i}": rmse for i in range(1, 9)}
    second["x7"] = x7
    return {"metrics": {
        "rmse_second_half": second, "rmse": second, "finite": finite,
        "max_abs_u": {"u1": 1.0, "u2": 1.0, "u3": 1.0, "u4": u4},
        "convergence_time_s": dict.fromkeys(POS, 0.5),
        "counters": {"controller_updates": 1000, "controller_saturated_updates": 0,
                     "controller_riccati_failures": failures, "controller_rho_backoffs": backoffs},
        "estimation_rmse": {f"x{i}": 1e-6 for i in range(1, 9)},
    }}


def _bench(p99_us):
    return {"per_sample": {"filter + controller (kernels; sum)": {"median_us": p99_us / 2, "p99_us": p99_us}},
            "ratios": {"speedup_vs_naive": 40.0}, "machine": {"cpu": "test CPU"}}


def _claim(rows, name):
    return next(r for r in rows if r["claim"].startswith(name))


def _judge(underactuated=None, bench=None, runs=None):
    runs = runs or {}

    def lookup(v, t, m2=0.0):
        return runs.get((v, t), _metrics())

    return paper_claims(lookup, TESTS, [0.0], "setpoint1", underactuated=underactuated, bench=bench)


def _under(**kw):
    return [((v, t), _metrics(u4=0.0, x7=0.3, **kw)) for v in JUDGED for t in TESTS]


def test_fewer_inputs_holds_when_the_arm_tracks_without_the_wrist_motor():
    row = _claim(_judge(underactuated=_under()), "applicable with fewer control inputs")
    assert set(row["verdicts"].values()) == {"yes"}
    assert "x7, not tracked: 0.3" in row["measured"]["hinf"]


@pytest.mark.parametrize("spoil", [dict(rmse=2e-3), dict(failures=1), dict(finite=False)])
def test_fewer_inputs_says_no(spoil):
    row = _claim(_judge(underactuated=_under(**spoil)), "applicable with fewer control inputs")
    assert set(row["verdicts"].values()) == {"no"}


def test_fewer_inputs_says_no_when_the_wrist_motor_acts():
    runs = [((v, t), _metrics(u4=0.5)) for v in JUDGED for t in TESTS]
    row = _claim(_judge(underactuated=runs), "applicable with fewer control inputs")
    assert set(row["verdicts"].values()) == {"no"}


def test_fewer_inputs_without_its_runs_is_not_measured():
    row = _claim(_judge(underactuated=_under()[:1]), "applicable with fewer control inputs")
    assert set(row["verdicts"].values()) == {"not measured"}


def test_computational_simplicity_against_the_period():
    budget = PERIOD_SHARE * 1e-3 * 1e6  # us of a 1 ms period
    row = _claim(_judge(bench=_bench(0.9 * budget)), "computational simplicity")
    assert set(row["verdicts"].values()) == {"yes"} and "test CPU" in row["measured"]["hinf"]
    assert set(_claim(_judge(bench=_bench(1.1 * budget)), "computational simplicity")["verdicts"].values()) == {"no"}
    backoff = {(v, t): _metrics(backoffs=1) for v in JUDGED for t in TESTS}
    assert set(_claim(_judge(bench=_bench(10.0), runs=backoff), "computational simplicity")["verdicts"].values()) \
        == {"no"}
    assert set(_claim(_judge(bench=None), "computational simplicity")["verdicts"].values()) == {"not measured"}


def test_agreement_cells_and_moves():
    paper = {"1": {"x1": 1.0, "x2": 2.0, "x3": 0.0}, "2": {"x1": 4.0}}
    ours = {"1": {"x1": 2.0, "x2": 2.0 * AGREE_FACTOR * 2, "x3": 5.0}, "2": {"x1": None}}
    assert _cells(ours, paper) == [2.0, 2.0 * AGREE_FACTOR]  # a printed 0 and a missing value left out
    assert _moves({"0": {"x1": 1.0, "x2": 2.0}, "60": {"x1": 1.047, "x2": 3.0}, "30": {"x1": 9.0, "x2": 9.0}}) \
        == pytest.approx((0.047, 0.5))
    assert _moves({"0": {"x1": 1.0}}) is None


def test_the_claims_table_keeps_its_columns_when_a_cell_has_a_bar():
    """A norm (||T||_inf) or an absolute value (|u4|) in a cell is escaped: every row of the
    Markdown table has its 6 (paper) or 4 (project) cells."""
    import re

    from scara_drake.studies.claims import claims_markdown

    rows = _judge(underactuated=_under(), bench=_bench(10.0))
    project = [{"claim": "a |b|", "criterion": "||T||", "measured": "|x|", "verdict": "yes"}]
    text = claims_markdown(rows, project)
    for line in text.splitlines():
        if line.startswith("| ") and not line.startswith("|---"):
            cells = re.split(r"(?<!\\)\|", line)[1:-1]
            assert len(cells) in (4, 6), line
