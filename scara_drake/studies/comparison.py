"""What the robust parts buy, measured: the equal-bandwidth comparison and the rho sweep.

Two studies that ``reproduce`` runs beside the paper's tables (issue #11):

* **Equal bandwidth, with and without the observer**: the default H-infinity controller and
  computed torque, both tuned to wn = 10 rad/s, zeta = 1 at mid-range (:mod:`scara_drake.control.tuning`),
  each with the filter's parameter estimate (the observer) and without it, on the nominal robot
  and three perturbed ones. The figure of merit is the worst 2nd-half position RMSE.
* **The rho sweep**: the attenuation level rho from just above the smallest feasible one (the
  paper's rule, section 7.1) to practically infinity (plain LQR), each on the same Monte Carlo
  robots; beside it the distance of the gain from the LQR gain at mid-range, i.e. how much the
  H-infinity term changes the controller at all.
"""

from __future__ import annotations

import numpy as np

from scara_drake.sim.scenario import Scenario
from scara_drake.studies.experiments import Run
from scara_drake.studies.montecarlo import perturbed_scenario

POSITIONS = ("x1", "x3", "x5", "x7")

#: the robots of the comparison (RobotConfig fields on top of the base robot)
PERTURBATIONS = {
    "nominal": {},
    "m2 +60 %": {"scale": {"m2": 1.6}},
    "payload 2 kg": {"payload_kg": 2.0},
    "heavy corner": {"payload_kg": 2.0, "scale": {**{f"m{i}": 1.6 for i in range(1, 5)},
                                                  **{f"b{i}": 1.5 for i in range(1, 5)}}},
}
#: (column, registry controller, estimator.disturbance: None = the registry's default)
CONTROLLERS = (
    ("hinf (observer)", "hinf-parameters", None),
    ("hinf without observer", "hinf-nominal", None),
    ("computed torque + observer", "computed-torque", "parameters"),
    ("computed torque", "computed-torque", None),
)
#: rho / rho_envelope (the smallest rho feasible along the eight references, tuning.py); 1.2 is
#: the default (the stated margin), 1000 is practically LQR
RHO_FACTORS = (1.05, 1.2, 2.0, 5.0, 30.0, 1000.0)
COMPARISON_TEST = "setpoint3"
#: the design whose rho the sweep scales: the 10 rad/s weights of tuning.py (the default hinf
#: runs at 30 rad/s with its own weights)
RHO_SWEEP_CONTROLLER = "hinf-parameters"


def worst_position_rmse(metrics: dict) -> float:
    return float(max(metrics["rmse_second_half"][k] for k in POSITIONS))


# ---------------------------------------------------------------- the comparison
def comparison_specs(base: Scenario, duration: float) -> list[tuple[tuple, Run]]:
    """[((column, perturbation), Run)] on setpoint3."""
    out = []
    for column, controller, disturbance in CONTROLLERS:
        for name, robot in PERTURBATIONS.items():
            sc = base.replace(reference=COMPARISON_TEST, controller=controller, duration_s=duration,
                              robot=base.robot.replace(**robot) if robot else base.robot)
            if disturbance is not None:
                sc = sc.replace(estimator=sc.estimator.replace(disturbance=disturbance))
            out.append(((column, name), Run.of(sc, label=f"compare/{column}/{name}")))
    return out


def comparison_table(keyed_results) -> dict:
    """{perturbation: {column: worst 2nd-half position RMSE}} plus the ratios H-inf / CT."""
    table = {name: {} for name in PERTURBATIONS}
    for (column, name), r in keyed_results:
        table[name][column] = worst_position_rmse(r["metrics"])
    for row in table.values():
        if {"hinf (observer)", "computed torque + observer"} <= set(row):
            row["ratio hinf / CT, with observer"] = row["hinf (observer)"] / row["computed torque + observer"]
        if {"hinf without observer", "computed torque"} <= set(row):
            row["ratio hinf / CT, without"] = row["hinf without observer"] / row["computed torque"]
    return table


# ---------------------------------------------------------------- the rho sweep
def rho_values(model, factors=RHO_FACTORS) -> list[float]:
    from scara_drake.control.tuning import hinf_tuning

    envelope = hinf_tuning(model).rho_envelope
    return [float(f * envelope) for f in factors]


def gain_distance_from_lqr(model, rho: float) -> float:
    """|K(rho) - K_LQR| / |K_LQR| (Frobenius) of the torque gain M K at mid-range, the tuned Q,
    K_LQR the limit rho -> infinity (eq. 82 without the disturbance term; tuning.LQR_RHO)."""
    from scara_drake.control.tuning import LQR_RHO, hinf_design, hinf_tuning

    Q = np.diag(hinf_tuning(model).Q)
    M = model.mass_matrix(model.params.q_mid)
    K = M @ hinf_design(model, Q, rho)[3]
    K_lqr = M @ hinf_design(model, Q, LQR_RHO)[3]  # rho^-2 = 1e-8: LQR to round-off
    return float(np.linalg.norm(K - K_lqr) / np.linalg.norm(K_lqr))


def rho_specs(base: Scenario, model, runs: int, duration: float, seed: int = 0,
              factors=RHO_FACTORS) -> list[tuple[tuple, Run]]:
    """[((factor, i), Run)]: the Monte Carlo robots 0..runs-1 of :mod:`scara_drake.studies.montecarlo`
    under the 10 rad/s H-infinity design (hinf-parameters: rho_envelope is that design's) at each rho."""
    base = base.replace(reference=COMPARISON_TEST, controller=RHO_SWEEP_CONTROLLER, duration_s=duration)
    out = []
    for factor, rho in zip(factors, rho_values(model, factors)):
        sc = base.replace(controller_options={**base.controller_options, "rho": rho})
        for i in range(runs):
            out.append(((factor, i), Run.of(perturbed_scenario(sc, seed, i), label=f"rho x{factor:g}/robot {i}",
                                            decimate=50)))
    return out


def rho_sweep(keyed_results, model, bound: float = 1e-3, factors=RHO_FACTORS) -> list[dict]:
    """One row per rho: the gain's distance from LQR and the Monte Carlo figures."""
    by_factor = {f: [] for f in factors}
    for (factor, _), r in keyed_results:
        by_factor[factor].append(r)
    rows = []
    for factor, rho in zip(factors, rho_values(model, factors)):
        runs = by_factor[factor]
        if not runs:
            continue
        worst = np.array([worst_position_rmse(r["metrics"]) for r in runs])
        finite = np.array([bool(r["metrics"]["finite"]) for r in runs])
        counters = [r["metrics"]["counters"] for r in runs]
        updates = sum(c.get("controller_updates", 0) for c in counters) or 1
        rows.append({
            "rho_factor": factor, "rho": rho, "gain_distance_from_lqr": gain_distance_from_lqr(model, rho),
            "runs": len(runs), "fraction_within_bound": float(np.mean(finite & (worst <= bound))), "bound": bound,
            "median_worst_rmse": float(np.median(worst)), "max_worst_rmse": float(worst.max()),
            "nonfinite_runs": int((~finite).sum()),
            "degraded_runs": int(sum(bool(r["metrics"].get("degraded")) for r in runs)),
            "rho_backoff_share": sum(c.get("controller_rho_backoffs", 0) for c in counters) / updates,
            "riccati_failures": int(sum(c.get("controller_riccati_failures", 0) for c in counters)),
        })
    return rows


def plot_rho_sweep(rows, path, figure_format: str = "png"):
    """Two panels over rho: the Monte Carlo worst RMSE (median, largest) and the gain distance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from scara_drake.base.io import atomic_savefig

    rho = [r["rho"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
    a.loglog(rho, [r["median_worst_rmse"] for r in rows], "o-", label="median over the robots")
    a.loglog(rho, [r["max_worst_rmse"] for r in rows], "s--", label="largest")
    a.axhline(rows[0]["bound"], color="gray", lw=0.8, ls=":", label=f"bound {rows[0]['bound']:g}")
    a.set_xlabel("attenuation level rho (dimensionless)")
    a.set_ylabel("worst 2nd-half position RMSE [rad or m]")
    a.set_title(f"Monte Carlo ({rows[0]['runs']} robots) against rho")
    a.legend(fontsize=8)
    a.grid(alpha=0.3, which="both")
    b.loglog(rho, [max(r["gain_distance_from_lqr"], 1e-12) for r in rows], "o-")
    b.set_xlabel("attenuation level rho (dimensionless)")
    b.set_ylabel("|K(rho) - K_LQR| / |K_LQR| (dimensionless)")
    b.set_title("How far the H-infinity gain is from LQR (mid-range)")
    b.grid(alpha=0.3, which="both")
    fig.tight_layout()
    out = atomic_savefig(fig, path.with_suffix(f".{figure_format}"), dpi=90)
    plt.close(fig)
    return out
