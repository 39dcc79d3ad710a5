"""Figures in the style of the paper's Figs. 3-20: states with setpoint (red), real value
(blue) and estimate (green); control inputs; tracking errors; the Lyapunov function."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

_STATE_LABELS = [r"$\theta_1$ [rad]", r"$\dot\theta_1$ [rad/s]", r"$\theta_2$ [rad]",
                 r"$\dot\theta_2$ [rad/s]", r"$\theta_3$ [m]", r"$\dot\theta_3$ [m/s]",
                 r"$\theta_4$ [rad]", r"$\dot\theta_4$ [rad/s]"]
_INPUT_LABELS = [r"$u_1$ [N m]", r"$u_2$ [N m]", r"$u_3$ [N]", r"$u_4$ [N m]"]


def _save(fig, path):
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)  # atomic: a reader never sees half a PNG
    return path


def plot_states(result, indices, path, title):
    fig, axes = plt.subplots(len(indices), 1, figsize=(8, 2.0 * len(indices)), sharex=True)
    for ax, i in zip(axes, indices):
        ax.plot(result.t, result.x_ref[:, i], "r", lw=1.2, label="setpoint")
        ax.plot(result.t, result.x[:, i], "b", lw=1.0, label="real")
        ax.plot(result.t, result.x_hat[:, i], "g--", lw=0.8, label="estimate")
        ax.set_ylabel(f"x{i + 1}: {_STATE_LABELS[i]}")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path)


def plot_result(result, out_dir, label: str = "") -> list[Path]:
    """Write the five figures of one run into ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    title = label or f"{result.config.get('controller', '')} / {result.config.get('reference', '')}"
    paths = [
        plot_states(result, [0, 2, 4, 6], out_dir / "states_x1_x3_x5_x7.png", f"{title}: positions"),
        plot_states(result, [1, 3, 5, 7], out_dir / "states_x2_x4_x6_x8.png", f"{title}: velocities"),
    ]
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(result.t, result.u[:, i], "b", lw=1.0)
        ax.set_ylabel(_INPUT_LABELS[i])
        ax.grid(alpha=0.3)
    axes[0].set_title(f"{title}: control inputs")
    axes[-1].set_xlabel("t [s]")
    paths.append(_save(fig, out_dir / "inputs.png"))
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    for ax, i in zip(axes, [0, 2, 4, 6]):
        ax.plot(result.t, result.x[:, i] - result.x_ref[:, i], "b", lw=1.0)
        ax.set_ylabel(f"e{i + 1}")
        ax.grid(alpha=0.3)
    axes[0].set_title(f"{title}: tracking errors e1, e3, e5, e7")
    axes[-1].set_xlabel("t [s]")
    paths.append(_save(fig, out_dir / "errors.png"))
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(result.t, result.V, "b", lw=1.0)
    ax.set_yscale("symlog", linthresh=1e-8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("V")
    ax.set_title(f"{title}: Lyapunov function")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out_dir / "lyapunov.png"))
    return paths
