"""Figures in the style of the paper's Figs. 3-20: states with setpoint (red), real value
(blue) and estimate (green); control inputs; tracking errors; the Lyapunov function.

The tracking errors are drawn as log |e| (:func:`error_figure`): a linear axis scaled by
the initial offset (0.1-0.8 rad) shows the 1e-6 rad steady state as a flat zero line. Beside
the whole run, a second-half panel (the samples the metrics' ``rmse_second_half`` uses) has
its own decades and the RMSE drawn, so the steady state is read off the figure.

Every axis carries its quantity and unit; titles are words (the controller's and the test's
names), not internal ids. Figures are written atomically through
:func:`scara_drake.base.io.atomic_savefig` (a unique temporary name, so two runs writing one folder
do not collide) in PNG, SVG or PDF (:data:`FIGURE_FORMATS`).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from scara_drake.base.io import atomic_savefig  # noqa: E402

FIGURE_FORMATS = ("png", "svg", "pdf")

_STATE_LABELS = [r"$\theta_1$ [rad]", r"$\dot\theta_1$ [rad/s]", r"$\theta_2$ [rad]",
                 r"$\dot\theta_2$ [rad/s]", r"$\theta_3$ [m]", r"$\dot\theta_3$ [m/s]",
                 r"$\theta_4$ [rad]", r"$\dot\theta_4$ [rad/s]"]
_STATE_WORDS = ["shoulder angle", "shoulder speed", "elbow angle", "elbow speed", "quill height", "quill speed",
                "wrist angle", "wrist speed"]
_INPUT_LABELS = [r"shoulder $u_1$ [N m]", r"elbow $u_2$ [N m]", r"quill $u_3$ [N]", r"wrist $u_4$ [N m]"]
_ERROR_LABELS = [r"shoulder $|e_1|$ [rad]", r"elbow $|e_3|$ [rad]", r"quill $|e_5|$ [m]", r"wrist $|e_7|$ [rad]"]
_TIME_LABEL = "time t [s]"

#: the registry's names in words, for titles and legends
CONTROLLER_TITLES = {
    "hinf": "nonlinear H-infinity",
    "hinf-nominal": "nonlinear H-infinity on the nominal model",
    "hinf-printed": "H-infinity, the paper's printed law",
    "flatness": "flatness-based",
    "computed-torque": "computed torque",
    "lqr": "LQR",
    "pd": "PD + gravity compensation",
}


def controller_title(name: str) -> str:
    return CONTROLLER_TITLES.get(str(name), str(name))


def reference_title(name: str) -> str:
    text = str(name)
    if text.startswith("setpoint") and text[len("setpoint"):].isdigit():
        return f"setpoint test {text[len('setpoint'):]}"
    return f"reference {text}"


#: a figure line keeps at most this many points: ~2 per pixel column of an 8-inch figure at
#: 100 dpi, with every bucket's minimum and maximum (a spike survives decimation)
MAX_LINE_POINTS = 4000


def envelope(t, y, max_points: int = MAX_LINE_POINTS):
    """(t, y) decimated to at most ``max_points``: per bucket of samples its first minimum and
    maximum, in time order. Short series are returned as they are."""
    import numpy as np

    t, y = np.asarray(t), np.asarray(y)
    n = len(t)
    if n <= max_points:
        return t, y
    buckets = max_points // 2
    edges = np.linspace(0, n, buckets + 1).astype(int)
    keep = np.empty(2 * buckets, dtype=int)
    finite = np.where(np.isfinite(y), y, 0.0)
    for b in range(buckets):
        lo, hi = edges[b], edges[b + 1]
        seg = finite[lo:hi]
        i, j = lo + int(np.argmin(seg)), lo + int(np.argmax(seg))
        keep[2 * b], keep[2 * b + 1] = min(i, j), max(i, j)
    return t[keep], y[keep]


def upper_envelope(t, y, max_points: int = MAX_LINE_POINTS):
    """(t, y) decimated to at most ``max_points``: per bucket of samples its largest value (at
    the bucket's middle time). For magnitudes on a log axis, where a bucket's minimum (an
    error crossing zero) would draw a spike down to the axis' floor. Short series are
    returned as they are."""
    import numpy as np

    t, y = np.asarray(t), np.asarray(y)
    n = len(t)
    if n <= max_points:
        return t, y
    edges = np.linspace(0, n, max_points + 1).astype(int)
    finite = np.where(np.isfinite(y), y, -np.inf)
    top = np.maximum.reduceat(finite, edges[:-1])
    return t[(edges[:-1] + edges[1:]) // 2], np.where(np.isfinite(top), top, np.nan)


def log_limits(values, floor_percentile: float = 1.0):
    """(low, high) of a log axis for the positive finite ``values``, on whole decades: from
    the ``floor_percentile`` percentile (the samples where an error crosses zero go as deep
    as rounding, and would stretch the axis over decades of nothing) to the largest value;
    at least one decade. None if no value is positive."""
    import numpy as np

    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v) & (v > 0)]
    if v.size == 0:
        return None
    lo = 10.0 ** np.floor(np.log10(np.percentile(v, floor_percentile)))
    hi = 10.0 ** np.ceil(np.log10(v.max()))
    return (lo, hi) if hi > lo else (lo / 10.0, hi)


def _line(ax, t, y, *args, **kwargs):
    ax.plot(*envelope(t, y), *args, **kwargs)


def _log_magnitude(ax, t, magnitude, **kwargs):
    """|y| on a log axis with :func:`log_limits`; an all-zero series says so in words."""
    import numpy as np

    ax.set_yscale("log")
    limits = log_limits(magnitude)
    if limits is None:
        ax.set_ylim(1e-12, 1.0)
        ax.text(0.5, 0.5, "zero throughout", transform=ax.transAxes, ha="center", va="center", fontsize=8)
        return
    ax.plot(*upper_envelope(t, np.where(magnitude > 0, magnitude, np.nan)), **kwargs)
    ax.set_ylim(*limits)


def _save(fig, path):
    fig.tight_layout()
    try:
        atomic_savefig(fig, path, dpi=100)  # atomic: a reader never sees half a figure
    finally:
        plt.close(fig)
    return path


def plot_states(result, indices, path, title):
    fig, axes = plt.subplots(len(indices), 1, figsize=(8, 2.0 * len(indices)), sharex=True)
    for ax, i in zip(axes, indices):
        _line(ax, result.t, result.x_ref[:, i], "r", lw=1.2, label="setpoint")
        _line(ax, result.t, result.x[:, i], "b", lw=1.0, label="real")
        _line(ax, result.t, result.x_hat[:, i], "g--", lw=0.8, label="estimate")
        ax.set_ylabel(f"{_STATE_WORDS[i]}\n{_STATE_LABELS[i]}", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel(_TIME_LABEL)
    return _save(fig, path)


def plot_result(result, out_dir, label: str = "", figure_format: str = "png") -> list[Path]:
    """Write the five figures of one run into ``out_dir`` as ``figure_format`` (png, svg or
    pdf); returns their paths."""
    if figure_format not in FIGURE_FORMATS:
        from scara_drake.base.errors import ConfigError

        raise ConfigError(f"figure format {figure_format!r}: choose one of {', '.join(FIGURE_FORMATS)}")
    out_dir = Path(out_dir)
    ext = figure_format
    title = label or (f"{controller_title(result.config.get('controller', ''))} controller, "
                      f"{reference_title(result.config.get('reference', ''))}")
    paths = [
        plot_states(result, [0, 2, 4, 6], out_dir / f"states_x1_x3_x5_x7.{ext}", f"{title}: joint positions"),
        plot_states(result, [1, 3, 5, 7], out_dir / f"states_x2_x4_x6_x8.{ext}", f"{title}: joint velocities"),
    ]
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    for i, ax in enumerate(axes):
        _line(ax, result.t, result.u[:, i], "b", lw=1.0)
        ax.set_ylabel(_INPUT_LABELS[i], fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_title(f"{title}: control inputs (torques and force)")
    axes[-1].set_xlabel(_TIME_LABEL)
    paths.append(_save(fig, out_dir / f"inputs.{ext}"))
    paths.append(_save(error_figure(result, title), out_dir / f"errors.{ext}"))
    if not np.isfinite(result.V).any():  # a controller without a Lyapunov function: no figure
        return paths
    fig, ax = plt.subplots(figsize=(8, 3))
    _line(ax, result.t, result.V, "b", lw=1.0)
    ax.set_yscale("symlog", linthresh=1e-8)
    ax.set_xlabel(_TIME_LABEL)
    ax.set_ylabel(r"$V = \frac{1}{2} e^T P e$ (dimensionless)")
    ax.set_title(f"{title}: Lyapunov function")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out_dir / f"lyapunov.{ext}"))
    return paths


def error_figure(result, title: str):
    """The position tracking errors |x - x_ref| of ``result`` on log axes: the whole run (left,
    the second half shaded) and the second half alone (right: its own decades, and the
    second-half RMSE of metrics.py drawn as a dashed line)."""
    import numpy as np

    from scara_drake.base.state import POSITION_INDICES

    t = np.asarray(result.t)
    error = np.abs(np.asarray(result.x)[:, POSITION_INDICES] - np.asarray(result.x_ref)[:, POSITION_INDICES])
    half = len(t) // 2  # as compute_metrics' rmse_second_half
    fig, axes = plt.subplots(4, 2, figsize=(11, 8), sharex="col")
    for k in range(4):
        whole, late = axes[k]
        _log_magnitude(whole, t, error[:, k], color="b", lw=1.0)
        if len(t) > 1:
            whole.axvspan(t[half], t[-1], color="0.85", alpha=0.5, lw=0)
        _log_magnitude(late, t[half:], error[half:, k], color="b", lw=1.0)
        rmse = float(np.sqrt(np.mean(error[half:, k] ** 2))) if len(t) else float("nan")
        if np.isfinite(rmse) and rmse > 0:
            late.axhline(rmse, color="r", ls="--", lw=1.0, label=f"RMSE {rmse:.2g}")
            late.legend(loc="upper right", fontsize=7)
        for ax in (whole, late):
            ax.set_ylabel(_ERROR_LABELS[k], fontsize=8)
            ax.grid(alpha=0.3)
    axes[0, 0].set_title("whole run (second half shaded)", fontsize=9)
    axes[0, 1].set_title("second half", fontsize=9)
    axes[-1, 0].set_xlabel(_TIME_LABEL)
    axes[-1, 1].set_xlabel(_TIME_LABEL)
    if len(t) > 1:
        axes[-1, 1].set_xlim(t[half], t[-1])
    fig.suptitle(f"{title}: tracking errors |real - setpoint|")
    return fig
