"""Performance measures of a closed-loop run, as the paper reports them (section 7).

* RMSE of state i: sqrt(mean_k (x_i(t_k) - x_i^d(t_k))^2) over the whole run (Tables I, VI);
  ``rmse_second_half`` over the second half of the run only (after the initial transient).
* Estimation RMSE: the same for x - x_hat (Tables III, VIII).
* Convergence time of state i (Tables IV, IX): the last sampling instant at which
  |e_i| exceeds the band max(BAND_FRACTION max_t |e_i|, floor_i): 5 % of the largest
  error of the run (the initial transient), but at least floor_i = 1e-4 rad or m for
  positions and 1e-3 rad/s or m/s for velocities; 0 if it never does.
* Energy share of input i (Tables V, X): integral of u_i^2 dt over the sum of the four,
  in percent (by Parseval's theorem the actuators' energy is proportional to it).
"""

from __future__ import annotations

import numpy as np

from scara_drake.state import INPUT_NAMES, STATE_NAMES

BAND_FRACTION = 0.05
BAND_FLOOR = np.tile([1e-4, 1e-3], 4)


def rmse(a, b) -> np.ndarray:
    return np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2, axis=0))


def convergence_times(t, error, fraction: float = BAND_FRACTION, floor=BAND_FLOOR) -> np.ndarray:
    """Per column: the last time |error| is outside the band (see the module docstring)."""
    t = np.asarray(t)
    e = np.abs(np.asarray(error))
    band = np.maximum(fraction * e.max(axis=0), floor)
    out = np.zeros(e.shape[1])
    for i in range(e.shape[1]):
        outside = np.nonzero(e[:, i] > band[i])[0]
        out[i] = t[outside[-1]] if outside.size else 0.0
    return out


def energy_shares(t, u) -> np.ndarray:
    """Percent of the total integral of u_i^2 dt per input (trapezoidal rule)."""
    u = np.asarray(u)
    energy = np.trapezoid(u**2, t, axis=0) if len(t) > 1 else u[0] ** 2
    total = energy.sum()
    return 100.0 * energy / total if total > 0 else np.zeros(u.shape[1])


def compute_metrics(t, x, x_hat, x_ref, u) -> dict:
    """The metrics dictionary written to metrics.json (keys x1..x8 and u1..u4)."""
    def keyed(names, values):
        return {n: float(v) for n, v in zip(names, values)}

    half = len(t) // 2
    return {
        "rmse": keyed(STATE_NAMES, rmse(x, x_ref)),
        "rmse_second_half": keyed(STATE_NAMES, rmse(np.asarray(x)[half:], np.asarray(x_ref)[half:])),
        "estimation_rmse": keyed(STATE_NAMES, rmse(x, x_hat)),
        "convergence_time_s": keyed(STATE_NAMES, convergence_times(t, np.asarray(x) - np.asarray(x_ref))),
        "energy_share_percent": keyed(INPUT_NAMES, energy_shares(t, u)),
        "max_abs_u": keyed(INPUT_NAMES, np.abs(u).max(axis=0)),
        "convergence_band": {
            "fraction_of_largest_error": BAND_FRACTION,
            "floor": keyed(STATE_NAMES, BAND_FLOOR),
        },
    }
