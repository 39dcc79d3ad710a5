"""The paper's claims, each beside what this reproduction measured and whether it holds.

Every row is computed from the runs of ``reproduce`` (nothing typed in by hand): the claim as
the paper makes it (with where), the measured figure, the criterion applied and the verdict
(``yes``, ``partly``, ``no``, or ``not measured`` when the runs it needs were not part of the
reproduction).
"""

from __future__ import annotations

import numpy as np

POSITIONS = ("x1", "x3", "x5", "x7")
VELOCITIES = ("x2", "x4", "x6", "x8")


def _worst(metrics, key="rmse_second_half", names=POSITIONS):
    return max(metrics[key][k] for k in names)


def _row(claim, where, measured, criterion, holds):
    return {"claim": claim, "where": where, "measured": measured, "criterion": criterion, "holds": holds}


def _missing(claim, where):
    return _row(claim, where, "-", "-", "not measured")


def paper_claims(lookup, tests, m2_changes, m2_test, compare=None, rho_rows=None, noise_std=1e-5,
                 effort_limits=None) -> list[dict]:
    """The claims table. ``lookup(variant, test, m2_change=0.0)`` returns a run's result (or
    None); ``compare`` is :func:`scara_drake.robustness.comparison_table`, ``rho_rows`` the rows
    of :func:`scara_drake.robustness.rho_sweep`."""
    rows = []
    hinf = [lookup("hinf", t) for t in tests]
    flat = [lookup("flatness", t) for t in tests]
    have_hinf = all(hinf)

    # 1. tracking
    claim = "fast and accurate tracking of the setpoints"
    if have_hinf:
        worst = max(_worst(r["metrics"]) for r in hinf)
        rows.append(_row(claim, "section 7.1, Table I", f"hinf: worst 2nd-half position RMSE {worst:.2g} "
                         f"over the {len(tests)} tests", "<= 1e-5 rad or m on every test",
                         "yes" if worst <= 1e-5 else "no"))
    else:
        rows.append(_missing(claim, "section 7.1, Table I"))

    # 2. robustness to m2
    claim = "tracking almost unchanged when m2 grows up to +60 %"
    top = max(m2_changes) if m2_changes else 0.0
    nominal, changed = lookup("hinf", m2_test), lookup("hinf", m2_test, top) if top else None
    if nominal and changed:
        a, b = _worst(nominal["metrics"]), _worst(changed["metrics"])
        verdict = "yes" if b <= 1.1 * a else ("partly" if b <= 1e-3 else "no")
        rows.append(_row(claim, "Table II", f"hinf on {m2_test}: worst 2nd-half RMSE {a:.2g} nominal, {b:.2g} at "
                         f"m2 {top:+.0%} ({b / a:.3g}x)", "yes: <= 1.1x nominal (the paper's cells move < 4 %); "
                         "partly: <= 1e-3", verdict))
    else:
        rows.append(_missing(claim, "Table II"))

    # 3./4. H-infinity against flatness
    claim = "H-infinity tracks more accurately than flatness"
    if have_hinf and all(flat):
        h = [_worst(r["metrics"]) for r in hinf]
        f = [_worst(r["metrics"]) for r in flat]
        wins = sum(a < b for a, b in zip(h, f))
        rows.append(_row(claim, "Tables I and VI", f"hinf better on {wins} of {len(tests)} tests; mean worst "
                         f"2nd-half RMSE {np.mean(h):.2g} against {np.mean(f):.2g}",
                         "better on most tests", "yes" if wins > len(tests) / 2 else "no"))
    else:
        rows.append(_missing(claim, "Tables I and VI"))
    claim = "H-infinity is more robust to m2 than flatness"
    fn, fc = lookup("flatness", m2_test), lookup("flatness", m2_test, top) if top else None
    if nominal and changed and fn and fc:
        gh = _worst(changed["metrics"]) / _worst(nominal["metrics"])
        gf = _worst(fc["metrics"]) / _worst(fn["metrics"])
        rows.append(_row(claim, "Tables II and VII", f"growth of the worst 2nd-half RMSE at m2 {top:+.0%}: "
                         f"hinf {gh:.3g}x, flatness {gf:.3g}x", "hinf grows less",
                         "yes" if gh < gf else "no"))
    else:
        rows.append(_missing(claim, "Tables II and VII"))

    # 5. computed torque
    claim = "better than computed torque (optimality; works with fewer inputs than joints)"
    if compare:
        ratios = [(name, row.get("ratio hinf / CT, with observer"), row.get("ratio hinf / CT, without"))
                  for name, row in compare.items() if name != "nominal"]
        text = "; ".join(f"{name}: {w:.2g}x with observer, {wo:.2g}x without" for name, w, wo in ratios
                         if w is not None and wo is not None)
        better = sum((w is not None and w < 1.0) + (wo is not None and wo < 1.0) for _, w, wo in ratios)
        total = sum((w is not None) + (wo is not None) for _, w, wo in ratios)
        verdict = "yes" if better == total else ("partly" if better else "no")
        rows.append(_row(claim, "section 7.1 (v)", "worst 2nd-half RMSE hinf / computed torque at equal bandwidth, "
                         + text + " (fewer inputs: ERRATA E23's test)", "hinf / CT < 1 on every perturbation",
                         verdict))
    else:
        rows.append(_missing(claim, "section 7.1 (v)"))

    # 6. convergence
    claim = "convergence to the setpoints, independent of the initial conditions"
    if have_hinf:
        unsettled = sum(v is None for r in hinf for k, v in r["metrics"]["convergence_time_s"].items()
                        if k in POSITIONS)
        times = [v for r in hinf for k, v in r["metrics"]["convergence_time_s"].items()
                 if k in POSITIONS and v is not None]
        rows.append(_row(claim, "section 7.1, Table IV", f"hinf: {len(times)} of {len(times) + unsettled} positions "
                         f"settle from their initial offsets, in {min(times):.2g}-{max(times):.2g} s"
                         if times else "hinf: no position settles", "every position settles",
                         "yes" if times and not unsettled else "no"))
    else:
        rows.append(_missing(claim, "section 7.1, Table IV"))

    # 7. estimation
    claim = "the H-infinity Kalman filter estimates the state accurately"
    if have_hinf:
        pos = max(r["metrics"]["estimation_rmse"][k] for r in hinf for k in POSITIONS)
        vel = max(r["metrics"]["estimation_rmse"][k] for r in hinf for k in VELOCITIES)
        rows.append(_row(claim, "section 5.2, Table III", f"worst estimation RMSE {pos:.2g} (positions), {vel:.2g} "
                         f"(velocities) with noise std {noise_std:g}", "positions within the noise std",
                         "yes" if pos <= noise_std else "no"))
    else:
        rows.append(_missing(claim, "section 5.2, Table III"))

    # 8. energy, moderate inputs
    claim = "moderate variations of the control inputs"
    if have_hinf:
        saturated = sum(r["metrics"]["counters"].get("controller_saturated_updates", 0) for r in hinf)
        updates = sum(r["metrics"]["counters"].get("controller_updates", 0) for r in hinf) or 1
        peak = ""
        if effort_limits is not None:
            shares = [max(r["metrics"]["max_abs_u"][f"u{j + 1}"] / effort_limits[j] for r in hinf) for j in range(4)]
            peak = "; peak |u| / limit " + ", ".join(f"{s:.2f}" for s in shares)
        rows.append(_row(claim, "section 7.1, Table V", f"hinf: torque clamped in {saturated} of {updates} periods"
                         + peak, "clamped in < 1 % of the periods", "yes" if saturated < 0.01 * updates else "no"))
    else:
        rows.append(_missing(claim, "section 7.1, Table V"))

    # 9. the smallest feasible rho gives the most robustness
    claim = "the smallest feasible rho gives the most robustness"
    if rho_rows:
        best = min(rho_rows, key=lambda r: r["median_worst_rmse"])
        first, last = rho_rows[0], rho_rows[-1]
        rows.append(_row(claim, "section 7.1", f"Monte Carlo median worst RMSE {first['median_worst_rmse']:.2g} at "
                         f"rho = {first['rho']:.3g}, {last['median_worst_rmse']:.2g} at rho = {last['rho']:.3g} "
                         f"(~LQR); best at rho = {best['rho']:.3g}", "the best median at the smallest rho",
                         "yes" if best is first else ("partly" if first["median_worst_rmse"] < last["median_worst_rmse"]
                                                     else "no")))
    else:
        rows.append(_missing(claim, "section 7.1"))
    return rows


def claims_markdown(rows) -> str:
    lines = ["| the paper's claim | where | measured | criterion | holds? |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['claim']} | {r['where']} | {r['measured']} | {r['criterion']} | **{r['holds']}** |")
    return "\n".join(lines) + "\n"
