"""What the H-infinity term buys, on an equal footing (issue #23, step 3): each family swept
over its own knob, plotted as disturbance rejection against the torque noise it costs.

* ``hinf`` (the paper's method, the 8-state filter: ``hinf-nominal``): rho = k x rho_min along
  the references (the tuned Q fixed), k from 1.05 to 1000 (~LQR);
* computed torque (the same filter): wn from 5 to 50 rad/s.

For each point: the worst 2nd-half position RMSE over the disturbance cases of the robustness
suite on setpoint3 (external torques on joint 1 and on the quill, Coulomb friction, a 1 ms
delay: what no model contains), and the RMS torque noise the sensor noise causes on the nominal
robot (largest joint; u minus the noise-free twin's u over the second half). A family is better
where its front lies below and left of the other's. The paper's claim that the H-infinity
design adds robustness holds where the H-infinity front lies below computed torque's at equal
torque noise (:func:`verdict`).
"""

from __future__ import annotations

import numpy as np

from scara_drake.sim.scenario import Scenario
from scara_drake.studies.experiments import Run

#: the robustness cases the fronts are measured on (packaged scenario names)
CASES = ("robust_sine_joint1", "robust_sine_quill", "robust_coulomb", "robust_delay")
NOMINAL = "robust_nominal"
RHO_FACTORS = (1.05, 1.2, 2.0, 5.0, 30.0, 1000.0)
CT_BANDWIDTHS = (5.0, 7.0, 10.0, 14.0, 20.0, 30.0, 50.0)
TEST = "setpoint3"


def points(model) -> list[tuple[str, float, str, dict]]:
    """[(family, knob value, registry name, options)]."""
    from scara_drake.studies.comparison import rho_values

    out = [("hinf", f, "hinf-nominal", {"rho": rho}) for f, rho in zip(RHO_FACTORS, rho_values(model, RHO_FACTORS))]
    out += [("computed torque", w, "computed-torque", {"omega": w}) for w in CT_BANDWIDTHS]
    return out


def specs(base: Scenario, model, duration: float = 5.0) -> list[tuple[tuple, Run]]:
    """[((family, knob, case, noisy), Run)]: every point on every case, the nominal case also
    noise-free (the torque noise's twin)."""
    from scara_drake.sim.scenario import packaged_scenarios

    packaged = packaged_scenarios()
    out = []
    for family, knob, name, options in points(model):
        for case in (NOMINAL, *CASES):
            c = packaged[case]
            sc = base.replace(reference=TEST, controller=name, duration_s=duration,
                              controller_options={**base.controller_options, **options}, robot=c.robot,
                              disturbance=c.disturbance, estimator=c.estimator)
            for noisy in ((True, False) if case == NOMINAL else (True,)):
                run = sc if noisy else sc.replace(noise_std=0.0)
                out.append(((family, knob, case, noisy), Run.of(run, label=f"tradeoff/{family} {knob:g}/{case}"
                                                                 + ("" if noisy else "/noise-free"), decimate=1)))
    return out


def _worst_rmse(metrics) -> float:
    return max(metrics["rmse_second_half"][k] for k in ("x1", "x3", "x5", "x7"))


def fronts(keyed_results) -> dict:
    """{family: [{"knob", "worst_rmse", "torque_noise_rms"}]} sorted by the knob."""
    by_key = dict(keyed_results)
    out = {}
    for (family, knob, case, noisy) in by_key:
        if case != NOMINAL or not noisy:
            continue
        worst = max(_worst_rmse(by_key[(family, knob, c, True)]["metrics"]) for c in CASES
                    if (family, knob, c, True) in by_key)
        noisy_u = np.asarray(by_key[(family, knob, NOMINAL, True)]["series"]["u"])
        quiet_u = np.asarray(by_key[(family, knob, NOMINAL, False)]["series"]["u"])
        n = min(len(noisy_u), len(quiet_u))
        half = n // 2
        noise = float(np.sqrt(np.mean((noisy_u[half:n] - quiet_u[half:n]) ** 2, axis=0)).max())
        out.setdefault(family, []).append({"knob": knob, "worst_rmse": worst, "torque_noise_rms": noise})
    for rows in out.values():
        rows.sort(key=lambda r: r["knob"])
    return out


def verdict(front: dict) -> dict:
    """Does the H-infinity front lie below computed torque's? At each H-infinity point the
    computed-torque front is interpolated (log-log) at the same torque noise; the claim holds
    when the H-infinity point is lower at every torque noise both fronts cover."""
    h, ct = front.get("hinf", []), sorted(front.get("computed torque", []), key=lambda r: r["torque_noise_rms"])
    if not h or len(ct) < 2:
        return {"holds": None, "compared": 0, "below": 0}
    xs = np.log([r["torque_noise_rms"] for r in ct])
    ys = np.log([r["worst_rmse"] for r in ct])
    compared = below = 0
    ratios = []
    for r in h:
        x = np.log(r["torque_noise_rms"])
        if xs[0] <= x <= xs[-1]:
            at = float(np.exp(np.interp(x, xs, ys)))
            compared += 1
            below += r["worst_rmse"] < at
            ratios.append(r["worst_rmse"] / at)
    return {"holds": bool(compared and below == compared), "compared": compared, "below": below,
            "ratios_hinf_over_ct": ratios}


def plot(front: dict, path, figure_format: str = "png"):
    """The fronts: worst RMSE over the cases against the torque noise, log-log, each point
    labelled with its knob."""
    import matplotlib

    matplotlib.use("Agg")
    from pathlib import Path

    import matplotlib.pyplot as plt

    from scara_drake.base.io import atomic_savefig

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (family, rows), marker in zip(front.items(), "os^"):
        x = [r["torque_noise_rms"] for r in rows]
        y = [r["worst_rmse"] for r in rows]
        ax.plot(x, y, marker=marker, ls="-", label=family)
        for r in rows:
            text = f"{r['knob']:g}x" if family == "hinf" else f"{r['knob']:g}"
            ax.annotate(text, (r["torque_noise_rms"], r["worst_rmse"]), fontsize=7, xytext=(3, 3),
                        textcoords="offset points")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("torque noise: RMS of u - u(noise-free), largest joint [N m or N]")
    ax.set_ylabel("worst 2nd-half position RMSE over the cases [rad or m]")
    ax.set_title("what the H-infinity term buys: hinf over rho / rho_min, computed torque over wn", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8)
    fig.tight_layout()
    try:
        return atomic_savefig(fig, Path(path).with_suffix(f".{figure_format}"), dpi=90)
    finally:
        plt.close(fig)
