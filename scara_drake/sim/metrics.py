"""Performance measures of a closed-loop run, as the paper reports them (section 7).

* RMSE of state i: sqrt(mean_k (x_i(t_k) - x_i^d(t_k))^2) over the whole run (Tables I, VI);
  ``rmse_second_half`` over the second half of the run only (after the initial transient).
* Estimation RMSE: the same for x - x_hat (Tables III, VIII).
* Convergence time of state i (Tables IV, IX): from the initial offset, the first instant
  after which |e_i| stays inside the band max(BAND_FRACTION max |e_i|, floor_i) until the
  reference's first step (or the end of the run): 5 % of the segment's largest error (the
  initial offset), but at least floor_i = 1e-4 rad or m for positions and 1e-3 rad/s or m/s
  for velocities. ``None`` (null in metrics.json) if it never settles there: a number is
  never the length of the run in disguise (it must then stay inside for MIN_HOLD_S = 0.1 s).
* Settling after each step (``settling_after_steps_s``): the same, measured from each step of
  the reference (the events of ``Trajectory.events()``) to the next, with the band taken from
  that segment's own largest error.
* Energy share of input i (Tables V, X): integral of u_i^2 dt over the sum of the four,
  in percent (by Parseval's theorem the actuators' energy is proportional to it).
"""

from __future__ import annotations

import numpy as np

from scara_drake.base.state import INPUT_NAMES, STATE_NAMES

BAND_FRACTION = 0.05
BAND_FLOOR = np.tile([1e-4, 1e-3], 4)
#: an error counts as settled only if it then stays in the band at least this long [s]
MIN_HOLD_S = 0.1


def rmse(a, b) -> np.ndarray:
    return np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2, axis=0))


def settling_times(t, error, start: float = None, end: float = None, fraction: float = BAND_FRACTION,
                   floor=BAND_FLOOR, min_hold: float = MIN_HOLD_S) -> list:
    """Per column: the time from ``start`` after which |error| stays inside the band until
    ``end`` (the module docstring); None where it does not stay inside for at least
    ``min_hold`` seconds before the segment ends (an error crossing the band in the last
    samples has not settled). The band is max(fraction x the segment's largest |error|, floor)."""
    t = np.asarray(t)
    e = np.abs(np.asarray(error))
    start = t[0] if start is None else start
    end = t[-1] + 0.5 * (t[1] - t[0] if len(t) > 1 else 0.0) if end is None else end
    inside = (t >= start - 1e-12) & (t < end - 1e-12)
    if not inside.any():
        return [None] * e.shape[1]
    seg_t, seg = t[inside], e[inside]
    band = np.maximum(fraction * seg.max(axis=0), floor)
    out = []
    for i in range(seg.shape[1]):
        outside = np.nonzero(seg[:, i] > band[i])[0]
        if outside.size == 0:
            out.append(0.0)
        elif outside[-1] == len(seg_t) - 1 or seg_t[-1] - seg_t[outside[-1] + 1] < min_hold - 1e-12:
            out.append(None)  # outside at the end of the segment, or inside only briefly: not settled
        else:
            out.append(float(seg_t[outside[-1] + 1] - start))
    return out


def convergence_times(t, error, events=(), fraction: float = BAND_FRACTION, floor=BAND_FLOOR) -> list:
    """Per column: the settling from the initial offset, up to the reference's first event."""
    first = min((e for e in events if e > t[0]), default=None)
    return settling_times(t, error, t[0], first, fraction, floor)


def energy_shares(t, u) -> np.ndarray:
    """Percent of the total integral of u_i^2 dt per input (trapezoidal rule)."""
    u = np.asarray(u)
    energy = np.trapezoid(u**2, t, axis=0) if len(t) > 1 else u[0] ** 2
    total = energy.sum()
    return 100.0 * energy / total if total > 0 else np.zeros(u.shape[1])


def compute_metrics(t, x, x_hat, x_ref, u, events=()) -> dict:
    """The metrics dictionary written to metrics.json (keys x1..x8 and u1..u4); ``events``:
    the reference's step times (``Trajectory.events()``)."""
    def keyed(names, values):
        return {n: (None if v is None else float(v)) for n, v in zip(names, values)}

    half = len(t) // 2
    error = np.asarray(x) - np.asarray(x_ref)
    steps = sorted(e for e in events if t[0] < e <= t[-1])
    bounds = steps + [None]
    return {
        "rmse": keyed(STATE_NAMES, rmse(x, x_ref)),
        "rmse_second_half": keyed(STATE_NAMES, rmse(np.asarray(x)[half:], np.asarray(x_ref)[half:])),
        "estimation_rmse": keyed(STATE_NAMES, rmse(x, x_hat)),
        "convergence_time_s": keyed(STATE_NAMES, convergence_times(t, error, steps)),
        "settling_after_steps_s": {
            "steps_s": [float(e) for e in steps],
            **{name: [settling_times(t, error[:, [i]], a, b)[0] for a, b in zip(steps, bounds[1:])]
               for i, name in enumerate(STATE_NAMES)}},
        "energy_share_percent": keyed(INPUT_NAMES, energy_shares(t, u)),
        # int u_i^2 dt [N^2 m^2 s or N^2 s] (trapezoidal): the energy the claims compare
        "energy_integral": keyed(INPUT_NAMES, np.trapezoid(np.asarray(u) ** 2, t, axis=0) if len(t) > 1
                                 else np.zeros(np.shape(u)[1])),
        "max_abs_u": keyed(INPUT_NAMES, np.abs(u).max(axis=0)),
        "convergence_band": {
            "fraction_of_largest_error": BAND_FRACTION,
            "floor": keyed(STATE_NAMES, BAND_FLOOR),
        },
    }
