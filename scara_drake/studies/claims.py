"""The paper's claims, each quoted with where it is made, judged twice; and this project's own.

Every verdict is computed from the runs of ``reproduce`` by a criterion fixed here, in code,
before any run; where the paper gives numbers the criterion is derived from them (the packaged
CSVs of its tables, never typed by hand). Each paper claim is judged on the paper's method as
the errata correct it (``hinf-nominal``: the 8-state filter, no parameter or force estimation,
10 rad/s) and on this package's default (``hinf``: 30 rad/s, the force-estimating filter, the
shaped start). Verdicts: ``yes``, ``no``, ``not measured`` (the runs it needs were not part of
the reproduction). Claims the paper does not make go to :func:`project_claims`.
"""

from __future__ import annotations

import numpy as np

POSITIONS = ("x1", "x3", "x5", "x7")
VELOCITIES = ("x2", "x4", "x6", "x8")
#: the two columns of verdicts
JUDGED = ("hinf-nominal", "hinf")
#: a run settles from a random start: worst 2nd-half position RMSE within this (rad or m)
SETTLED = 1e-4


def _worst(metrics, key="rmse_second_half", names=POSITIONS):
    return max(metrics[key][k] for k in names)


def _paper(number: int, columns=None):
    """The paper's Table ``number`` as {row: {column: value in SI}} (the packaged CSV)."""
    from scara_drake.studies.paper_tables import PAPER_TABLES, read_paper_table

    file, _, _, scale, _ = PAPER_TABLES[number]
    rows = read_paper_table(file)
    return {k: {c: v * scale for c, v in row.items() if columns is None or c in columns} for k, row in rows.items()}


def _row(claim, quote, where, criterion, verdicts: dict, measured: dict):
    return {"claim": claim, "quote": quote, "where": where, "criterion": criterion, "verdicts": verdicts,
            "measured": measured}


#: the wrist motor removed (ERRATA E23): the actuated joints, and the error the controller
#: tracks (x7, the wrist angle, is then uncontrollable and left out)
WRIST_MOTOR_REMOVED = (True, True, True, False)
TRACKED_WITHOUT_X7 = (True,) * 6 + (False, True)
#: the computational-simplicity claim: the filter's and the controller's work per sample
#: within this share of the period (p99, on the CPU of docs/bench.json)
PERIOD_SHARE = 0.1


def paper_claims(lookup, tests, m2_changes, m2_test, compare=None, rho_rows=None, noise_std=1e-5,
                 effort_limits=None, initial=None, attenuation=None, Ts=1e-3, underactuated=None,
                 bench=None) -> list[dict]:
    """The paper's claims. ``lookup(variant, test, m2_change=0.0)`` returns a run's result (or
    None); ``initial``: [((variant, test, i), result)] of the random starts; ``attenuation``:
    {variant: :func:`scara_drake.studies.hinf_norms.check`}; ``underactuated``: [((variant, test),
    result)] of the runs without the wrist motor; ``bench``: the results of ``scara-drake
    bench`` (its JSON), or None."""
    rows = []
    runs = {v: [lookup(v, t) for t in tests] for v in JUDGED}

    # 1. fast and accurate tracking: within the paper's own worst printed position RMSE (Table I)
    #    after convergence, settling within its slowest printed convergence time (Table IV)
    table1, table4 = _paper(1, POSITIONS), _paper(4, POSITIONS)
    rmse_bound = max(max(r.values()) for r in table1.values())
    time_bound = max(max(r.values()) for r in table4.values())
    verdicts, measured = {}, {}
    for v, rs in runs.items():
        if not all(rs):
            verdicts[v], measured[v] = "not measured", "-"
            continue
        worst = max(_worst(r["metrics"]) for r in rs)
        times = [r["metrics"]["convergence_time_s"][k] for r in rs for k in POSITIONS]
        slowest = None if any(t is None for t in times) else max(times)
        verdicts[v] = "yes" if worst <= rmse_bound and slowest is not None and slowest <= time_bound else "no"
        measured[v] = (f"worst 2nd-half position RMSE {worst:.2g}; slowest settling "
                       + ("(unsettled)" if slowest is None else f"{slowest:.2g} s"))
    rows.append(_row("fast and accurate tracking of reference setpoints",
                     "it achieves fast and accurate tracking of reference setpoints", "abstract (ii); section 7.1",
                     f"worst 2nd-half position RMSE <= {rmse_bound:.3g} (Table I's worst position cell) and every "
                     f"position settles within {time_bound:g} s (Table IV's slowest)", verdicts, measured))

    # 2. moderate variations of the control inputs
    verdicts, measured = {}, {}
    for v, rs in runs.items():
        if not all(rs):
            verdicts[v], measured[v] = "not measured", "-"
            continue
        saturated = sum(r["metrics"]["counters"].get("controller_saturated_updates", 0) for r in rs)
        updates = sum(r["metrics"]["counters"].get("controller_updates", 0) for r in rs) or 1
        verdicts[v] = "yes" if saturated < 0.01 * updates else "no"
        measured[v] = f"torque clamped in {saturated} of {updates} periods"
    rows.append(_row("moderate variations of the control inputs",
                     "fast and accurate tracking of reference trajectories (setpoints) under moderate variations "
                     "of the control inputs", "section 7.1",
                     "the torque clamped at its limit in < 1 % of the periods", verdicts, measured))

    # 3. robustness to m2: 'almost unchanged' as Table II's cells are
    table2 = _paper(2, POSITIONS)
    keys = sorted(table2, key=float)
    move = max(abs(table2[keys[-1]][c] / table2[keys[0]][c] - 1.0) for c in POSITIONS)
    factor = round(1.0 + move + 0.05, 1)  # Table II moves 4.7 %: 1.1x
    top = max(m2_changes) if m2_changes else 0.0
    verdicts, measured = {}, {}
    for v in JUDGED:
        nominal, changed = lookup(v, m2_test), lookup(v, m2_test, top) if top else None
        if not (nominal and changed):
            verdicts[v], measured[v] = "not measured", "-"
            continue
        a, b = _worst(nominal["metrics"]), _worst(changed["metrics"])
        verdicts[v] = "yes" if b <= factor * a else "no"
        measured[v] = f"{a:.2g} nominal, {b:.2g} at m2 {top:+.0%} ({b / a:.3g}x)"
    rows.append(_row("robustness to a change of the mass m2",
                     "the robustness of the control method to parametric changes in the model of the SCARA "
                     "robot's dynamics (change in the mass m2 of the second link)", "section 7.1, Table II",
                     f"worst 2nd-half position RMSE on {m2_test} at m2 {top:+.0%} <= {factor:g}x nominal (Table II's "
                     f"position cells move {move:.1%} from 0 to 60 %)", verdicts, measured))

    # 4./5. independence from the initial conditions; global stability along those runs
    verdicts4, measured4, verdicts5, measured5 = {}, {}, {}, {}
    for v in JUDGED:
        mine = [(key, r) for key, r in (initial or []) if key[0] == v]
        if not mine:
            for d, m in ((verdicts4, measured4), (verdicts5, measured5)):
                d[v], m[v] = "not measured", "-"
            continue
        worst = max(_worst(r["metrics"]) for _, r in mine)
        finite = all(r["metrics"]["finite"] for _, r in mine)
        stops = sum(any(r["metrics"]["counters"].get(f"joint{j}_at_limit_updates", 0) for j in range(1, 5))
                    for _, r in mine)
        from_reference = max(_worst(r["metrics"]) for r in runs[v] if r) if all(runs[v]) else None
        ok = finite and from_reference is not None and worst <= max(2.0 * from_reference, SETTLED)
        verdicts4[v] = "yes" if ok else "no"
        measured4[v] = (f"{len(mine)} random starts: worst 2nd-half position RMSE {worst:.2g} against "
                        + ("-" if from_reference is None else f"{from_reference:.2g}") + " from the tests' own")
        verdicts5[v] = "yes" if finite and not stops and worst <= SETTLED else "no"
        measured5[v] = f"{len(mine)} random starts: all finite {finite}, {stops} on a joint stop, worst {worst:.2g}"
    count = max((key[2] + 1 for key, _ in (initial or [])), default=0)
    rows.append(_row("convergence independent of the initial conditions",
                     "the convergence to these setpoints is independent from initial conditions", "section 7.1",
                     f"from {count} random starts at rest per test (the middle 80 % of the joint ranges): worst "
                     "2nd-half position RMSE <= 2x that from the test's own start (or <= 1e-4)", verdicts4, measured4))
    rows.append(_row("global stability", "the control method has global (and not local) stability properties",
                     "section 7.1; section 5",
                     f"along the same runs: every run finite, none on a joint stop, every one settled (worst "
                     f"2nd-half position RMSE <= {SETTLED:g}); V is not the criterion: the shaped start makes "
                     "the default's V(0) zero", verdicts5, measured5))

    # 6. the H-infinity tracking performance criterion (eq. 99-100), where it can fail
    verdicts, measured = {}, {}
    for v in JUDGED:
        a = (attenuation or {}).get(v)
        if not a:
            verdicts[v], measured[v] = "not measured", "-"
            continue
        verdicts[v] = "yes" if a["holds"] else "no"
        measured[v] = (f"||T||_inf {a['hinf_norm_design_channel_state_feedback']:.3g} with the true state, "
                       f"{a['hinf_norm_design_channel']:.3g} through the filter, rho = {a['rho']:.3g}")
    rows.append(_row("the H-infinity tracking performance criterion",
                     "it is proven that the control loop satisfies the H-infinity tracking performance criterion",
                     "section 1; section 5, eq. (99)-(100)",
                     "the linearized loop's H-infinity norm from w (through L = I) to [Q^1/2 e; R^1/2 u], through "
                     "the filter, below rho at every frozen point along the eight references (scara-drake "
                     "attenuation)", verdicts, measured))

    # 7. minimal energy, against computed torque and LQR at the same bandwidth (10 rad/s)
    verdicts, measured = {}, {}
    others = {name: [lookup(name, t) for t in tests] for name in ("computed-torque", "lqr")}
    for v in JUDGED:
        mine = runs[v]
        if not all(mine) or not all(all(rs) for rs in others.values()) \
                or any("energy_integral" not in r["metrics"] for r in mine):
            verdicts[v], measured[v] = "not measured", "-"
            continue

        def energy(r):
            return sum(r["metrics"]["energy_integral"].values())

        wins = {name: sum(energy(a) <= energy(b) for a, b in zip(mine, rs)) for name, rs in others.items()}
        verdicts[v] = "yes" if all(w > len(tests) / 2 for w in wins.values()) else "no"
        measured[v] = ", ".join(f"int u'u dt <= {name}'s on {w} of {len(tests)} tests" for name, w in wins.items())
    rows.append(_row("minimal energy consumption",
                     "it achieves fast and accurate tracking of reference setpoints under minimal energy "
                     "consumption by the robot's actuators", "abstract (ii)",
                     "int u'u dt at most computed torque's and LQR's (both 10 rad/s, the paper's bandwidth) on "
                     "most tests", verdicts, measured))

    # 8. the filter as an accurate state estimator, against what the raw measurement gives
    fd = np.sqrt(2.0) * noise_std / Ts
    verdicts, measured = {}, {}
    for v, rs in runs.items():
        if not all(rs):
            verdicts[v], measured[v] = "not measured", "-"
            continue
        pos = max(r["metrics"]["estimation_rmse"][k] for r in rs for k in POSITIONS)
        vel = max(r["metrics"]["estimation_rmse"][k] for r in rs for k in VELOCITIES)
        verdicts[v] = "yes" if pos <= 0.7 * noise_std and vel <= 0.1 * fd else "no"
        measured[v] = f"worst estimation RMSE {pos:.2g} (positions), {vel:.2g} (velocities)"
    rows.append(_row("the H-infinity Kalman filter as a robust state estimator",
                     "the H-infinity Kalman filter is used as a robust state estimator", "section 1; Table III",
                     f"positions <= 0.7x the noise std ({noise_std:g}: better than the measurement itself), "
                     f"velocities <= 0.1x a finite difference's sqrt(2) std / Ts ({fd:.3g})", verdicts, measured))

    # 9. fewer control inputs than degrees of freedom: the wrist motor removed (ERRATA E23)
    actuated = [k for k, on in zip(POSITIONS, WRIST_MOTOR_REMOVED) if on]
    verdicts, measured = {}, {}
    for v in JUDGED:
        mine = [r for key, r in (underactuated or []) if key[0] == v]
        if not mine or len(mine) < len(tests):
            verdicts[v], measured[v] = "not measured", "-"
            continue
        worst = max(_worst(r["metrics"], names=actuated) for r in mine)
        wrist = max(r["metrics"]["rmse_second_half"]["x7"] for r in mine)
        u4 = max(abs(r["metrics"]["max_abs_u"]["u4"]) for r in mine)
        failures = sum(r["metrics"]["counters"].get("controller_riccati_failures", 0) for r in mine)
        finite = all(r["metrics"]["finite"] for r in mine)
        ok = finite and u4 == 0.0 and failures == 0 and worst <= rmse_bound
        verdicts[v] = "yes" if ok else "no"
        measured[v] = (f"worst 2nd-half RMSE of {', '.join(actuated)} {worst:.2g} (of x7, not tracked: {wrist:.2g}); "
                       f"max |u4| {u4:g}; {failures} Riccati failures")
    rows.append(_row("applicable with fewer control inputs than degrees of freedom",
                     "unlike the popular computed torque method for robotic manipulators, it is characterized by "
                     "optimality and is also applicable when the number of control inputs is not equal to the "
                     "robot's number of DOFs", "abstract (i); section 7.1 (v)",
                     "the wrist motor removed (u4 = 0; x7 left out of the tracked error, ERRATA E23), on the "
                     f"{len(tests)} tests: every run finite, eq. (82) solved at every period, and the actuated joints' "
                     f"worst 2nd-half position RMSE <= {rmse_bound:.3g} (the bound of the first claim)",
                     verdicts, measured))

    # 10. computational simplicity: one Riccati equation per period, at one operating point
    verdicts, measured = {}, {}
    per_sample = (bench or {}).get("per_sample", {})
    both = next((row for name, row in per_sample.items() if name.startswith("filter + controller")), None)
    naive = (bench or {}).get("ratios", {}).get("speedup_vs_naive")
    cpu = (bench or {}).get("machine", {}).get("cpu", "?")
    for v, rs in runs.items():
        if not all(rs) or both is None:
            verdicts[v], measured[v] = "not measured", "-"
            continue
        failures = sum(r["metrics"]["counters"].get("controller_riccati_failures", 0)
                       + r["metrics"]["counters"].get("controller_rho_backoffs", 0) for r in rs)
        ok = failures == 0 and both["p99_us"] <= PERIOD_SHARE * Ts * 1e6
        verdicts[v] = "yes" if ok else "no"
        measured[v] = (f"{failures} Riccati failures or rho back-offs in {len(rs)} runs; filter + controller "
                       f"{both['median_us']:.3g} / {both['p99_us']:.3g} us per sample (median / p99, the default's "
                       f"kernels, {cpu})" + (f"; {naive:.3g}x faster than Drake's linearization + scipy's CARE"
                                             if naive else ""))
    rows.append(_row("computational simplicity: one Riccati equation per period",
                     "the nonlinear optimal control scheme requires linearization around one single operating point "
                     "and thus it avoids the computational burden for solving multiple Riccati equations or linear "
                     "matrix inequalities", "section 7.1 (iv)",
                     "one Riccati equation at one operating point per period (no failure, no rho back-off) in every "
                     f"test run, and the filter's and controller's work per sample at p99 <= {PERIOD_SHARE:.0%} of Ts "
                     f"({PERIOD_SHARE * Ts * 1e6:g} us; `scara-drake bench`, docs/bench.json, on its CPU)",
                     verdicts, measured))
    return rows


def project_claims(lookup, tests, m2_changes, m2_test, compare=None, rho_rows=None, tradeoff=None) -> list[dict]:
    """Claims this project made before and the paper does not: each with one verdict (on the
    runs it names)."""
    rows = []
    top = max(m2_changes) if m2_changes else 0.0

    def row(claim, criterion, measured, verdict):
        return {"claim": claim, "criterion": criterion, "measured": measured, "verdict": verdict}

    for v in JUDGED:
        h = [lookup(v, t) for t in tests]
        f = [lookup("flatness", t) for t in tests]
        if all(h) and all(f):
            wins = sum(_worst(a["metrics"]) < _worst(b["metrics"]) for a, b in zip(h, f))
            rows.append(row(f"{v} tracks more accurately than flatness", "better on most of the tests",
                            f"better on {wins} of {len(tests)} tests", "yes" if wins > len(tests) / 2 else "no"))
        hn, hc = lookup(v, m2_test), lookup(v, m2_test, top) if top else None
        fn, fc = lookup("flatness", m2_test), lookup("flatness", m2_test, top) if top else None
        if hn and hc and fn and fc:
            gh = _worst(hc["metrics"]) / _worst(hn["metrics"])
            gf = _worst(fc["metrics"]) / _worst(fn["metrics"])
            rows.append(row(f"{v} is more robust to m2 than flatness", "its error grows less at m2 "
                            f"{top:+.0%}", f"{v} {gh:.3g}x, flatness {gf:.3g}x", "yes" if gh < gf else "no"))
    if compare:
        ratios = [(name, r.get("ratio hinf / CT, with observer")) for name, r in compare.items() if name != "nominal"]
        better = sum(w is not None and w < 1.0 for _, w in ratios)
        rows.append(row("hinf-parameters tracks better than computed torque with the same observer, at equal "
                        "bandwidth", "ratio < 1 on every perturbation",
                        "; ".join(f"{n}: {w:.2g}x" for n, w in ratios if w is not None),
                        "yes" if better == len(ratios) else "no"))
    if rho_rows:
        best = min(rho_rows, key=lambda r: r["median_worst_rmse"])
        swept = ", ".join(f"{r['rho']:.3g}" for r in rho_rows)
        rows.append(row("the smallest feasible rho gives the most robustness (Q fixed: rho also moves the bandwidth)",
                        "the best Monte Carlo median at the smallest rho",
                        f"best at rho = {best['rho']:.3g} of {swept}",
                        "yes" if best is rho_rows[0] else "no"))
    if tradeoff and tradeoff.get("holds") is not None:
        ratios = ", ".join(f"{r:.2g}" for r in tradeoff.get("ratios_hinf_over_ct", []))
        rows.append(row("the H-infinity term buys robustness: at equal torque noise, hinf (over rho) rejects the "
                        "disturbances better than computed torque (over wn), both with the paper's filter",
                        "every hinf point below the computed-torque front at its torque noise (figures/tradeoff)",
                        f"{tradeoff['below']} of {tradeoff['compared']} points below; hinf / CT {ratios}",
                        "yes" if tradeoff["holds"] else "no"))
    return rows


def _cell(text) -> str:
    """A table cell's text: a '|' in it (a norm, an absolute value) escaped."""
    return str(text).replace("|", "\\|")


def claims_markdown(rows, project=None) -> str:
    lines = ["| the paper's claim | quoted | where | criterion (fixed before the runs) | "
             + " | ".join(f"`{v}`" for v in JUDGED) + " |",
             "|---|---|---|---|" + "---|" * len(JUDGED)]
    for r in rows:
        cells = " | ".join(f"**{r['verdicts'][v]}** ({_cell(r['measured'][v])})" for v in JUDGED)
        lines.append(f"| {_cell(r['claim'])} | \"{_cell(r['quote'])}\" | {_cell(r['where'])} | "
                     f"{_cell(r['criterion'])} | {cells} |")
    if project:
        lines += ["", "This project's claims (not the paper's):", "",
                  "| claim | criterion | measured | verdict |", "|---|---|---|---|"]
        lines += [f"| {_cell(r['claim'])} | {_cell(r['criterion'])} | {_cell(r['measured'])} | **{r['verdict']}** |"
                  for r in project]
    lines += ["", "Flatness-based control in successive loops (eq. 107-119, corrected: ERRATA) is computed "
              "torque here, with Kp = K1 K2 and Kd = K1 + K2 (tests/test_flatness_controller.py, "
              "test_equals_computed_torque_with_kp_k1k2_kd_k1_plus_k2): their rows differ by the gains only."]
    return "\n".join(lines) + "\n"
