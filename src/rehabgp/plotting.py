"""Figures: matplotlib with the non-interactive Agg backend, written atomically as PNG."""

from __future__ import annotations

from pathlib import Path

from rehabgp._io import atomic_write


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path) -> Path:
    """Save ``fig`` as PNG atomically and close it."""
    plt = _pyplot()
    out = atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"), suffix=".png")
    plt.close(fig)
    return out


def plot_states_and_torques(result, path: str | Path | None = None):
    """Three stacked panels: joint angles, joint rates and applied torques over time."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    t = result.t
    for j in range(2):
        axes[0].plot(t, result.q[:, j], label=f"q{j + 1}")
        axes[1].plot(t, result.qd[:, j], label=f"qd{j + 1}")
        axes[2].plot(t, result.tau[:, j], label=f"tau{j + 1}")
    for ax, unit in zip(axes, ("angle [rad]", "rate [rad/s]", "torque [N m]")):
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path)
    return fig
