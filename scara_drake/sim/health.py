"""Is a finished run trustworthy? The run-time counters turned into ``degraded`` and its reasons.

A simulation that ends with exit 0 may still have run degraded: periods without a Riccati
solution, measurements the filter threw away, a torque pinned at its limit, a joint resting on
its stop, a sensor frozen at one value. :func:`assess` compares the counters with the shares
stated here and names every one that is exceeded; metrics.json carries the result and the CLI
prints it as a warning line.
"""

from __future__ import annotations

#: any period without a gain (eq. 82 unsolvable at rho and every back-off) degrades a run
MAX_RICCATI_FAILURES = 0
#: the share of samples with a measurement the filter rejected (not finite, frozen) or gated
#: (outside its innovation gate): 0.1 % (issue #11)
MAX_MEASUREMENT_SHARE = 1e-3
#: the share of periods with a clamped torque: an initial transient saturates ~0.2 % of a 5 s run
MAX_SATURATION_SHARE = 0.01
#: the share of samples with a joint on one of its stops (per joint)
MAX_JOINT_STOP_SHARE = 0.01
#: the share of periods solved at a relaxed attenuation level (rho back-off)
MAX_BACKOFF_SHARE = 0.01


def measurement_counts(counters: dict, samples: int) -> dict:
    """The filter's measurement bookkeeping of one run (counts are samples with at least one
    channel affected)."""
    gated = int(counters.get("kf_gated_measurements", 0))
    rejected = int(counters.get("kf_rejected_measurements", 0))
    # the filter counts the samples with a rejected channel and those with a gated one apart: a
    # sample can be both, so their sum can exceed the samples ("544 of 500"). The union is at
    # most min(sum, samples); a filter that counts it itself is used as it is.
    union = counters.get("kf_rejected_or_gated_measurements")
    union = min(gated + rejected, int(samples)) if union is None else int(union)
    return {
        "samples": int(samples),
        "gated": gated,
        "rejected": rejected,
        "frozen": int(counters.get("kf_frozen_measurements", 0)),
        "dropouts": int(counters.get("kf_dropouts", 0)),
        "gate_resyncs": int(counters.get("kf_gate_resyncs", 0)),
        "rejected_or_gated": union,
        "rejected_or_gated_share": union / samples if samples else 0.0,
    }


def assess(counters: dict, samples: int) -> dict:
    """{"degraded": bool, "reasons": [text, ...]} for a run of ``samples`` periods."""
    reasons = []
    n = max(int(samples), 1)
    updates = max(int(counters.get("controller_updates", n)), 1)

    def share(count, of):
        return int(count) / of

    failures = int(counters.get("controller_riccati_failures", 0))
    if failures > MAX_RICCATI_FAILURES:
        reasons.append(f"{failures} periods without a Riccati solution (the last gain was kept)")
    nonfinite = int(counters.get("controller_nonfinite_outputs", 0))
    if nonfinite:
        reasons.append(f"{nonfinite} non-finite controller outputs (the last torque was held)")
    m = measurement_counts(counters, n)
    if m["rejected_or_gated_share"] > MAX_MEASUREMENT_SHARE:
        both = f"; {m['rejected']} rejected, {m['gated']} gated" if m["rejected"] and m["gated"] else ""
        reasons.append(f"{m['rejected_or_gated']} of {n} samples had a measurement rejected or gated "
                       f"({m['rejected_or_gated_share']:.2%} > {MAX_MEASUREMENT_SHARE:.1%}{both})")
    if m["frozen"]:
        reasons.append(f"a frozen sensor: {m['frozen']} samples repeated bit for bit")
    resets = int(counters.get("kf_resets", 0))
    if resets:
        reasons.append(f"the filter restarted {resets} times")
    saturated = share(counters.get("controller_saturated_updates", 0), updates)
    if saturated > MAX_SATURATION_SHARE:
        reasons.append(f"the torque was clamped in {saturated:.1%} of the periods (> {MAX_SATURATION_SHARE:.0%})")
    backoffs = share(counters.get("controller_rho_backoffs", 0), updates)
    if backoffs > MAX_BACKOFF_SHARE:
        reasons.append(f"rho was relaxed in {backoffs:.1%} of the periods (> {MAX_BACKOFF_SHARE:.0%})")
    for j in range(1, 5):
        stop = share(counters.get(f"joint{j}_at_limit_updates", 0), n)
        if stop > MAX_JOINT_STOP_SHARE:
            reasons.append(f"joint {j} rested on a stop {stop:.1%} of the time (> {MAX_JOINT_STOP_SHARE:.0%})")
    limited = [j for j in range(1, 5) if counters.get(f"actuator{j}_limited_updates", 0)]
    for j in limited:
        reasons.append(f"actuator {j} delivered less than commanded in "
                       f"{share(counters[f'actuator{j}_limited_updates'], n):.1%} of the periods")
    return {"degraded": bool(reasons), "reasons": reasons, "measurements": m}
