"""Figures like the paper's: identification (figs. 2, 4), torques (3, 5), control (6-8)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rehabgp.plotting import _pyplot, save_figure

__all__ = ["control_figures", "identification_figures"]


def identification_figures(outcome, out: Path, title: str) -> list[Path]:
    """Per output: true h, estimator samples and GP mean +- 2 sigma on the test set; torques."""
    plt = _pyplot()
    s, test = outcome.samples, outcome.test
    t = s.t[test]
    order = np.argsort(t)
    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    for j, ax in enumerate(axes):
        mean, sd = outcome.mean[order, j], outcome.std[order, j]
        tt = t[order]
        ax.fill_between(tt, mean - 2 * sd, mean + 2 * sd, color="tab:red", alpha=0.2,
                        label="GP mean ± 2 sigma")
        ax.plot(tt, s.H[test][order, j], color="tab:blue", lw=1.6, label="true h")
        ax.plot(tt, s.Y[test][order, j], ".", color="0.45", ms=3, label="FTE samples")
        ax.plot(tt, mean, color="tab:red", lw=1.2, label="GP mean")
        m = outcome.metrics["identification"]["outputs"][j]
        ax.set_ylabel(f"h{j + 1} [rad/s²]")
        ax.set_title(f"output {j + 1}: NRMSE {100 * m['nrmse']:.1f}%, "
                     f"coverage95 {m['coverage95']:.2f}", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncol=4)
    axes[-1].set_xlabel("time [s] (test windows)")
    fig.suptitle(title)
    fig.tight_layout()
    paths = [save_figure(fig, out / "identification.png")]

    r = outcome.result
    fig, ax = plt.subplots(1, 1, figsize=(9, 3.5))
    for j in range(2):
        ax.plot(r.t, r.tau[:, j], lw=0.8, label=f"tau{j + 1}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("torque [N m]")
    ax.set_title(f"{title}: applied torque during identification", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")
    fig.tight_layout()
    paths.append(save_figure(fig, out / "torques.png"))
    return paths


def control_figures(outcome, out: Path, title: str, compare: str = "none") -> list[Path]:
    """q_i and qd_i against the reference per joint (figs. 6, 7) and the torques (fig. 8)."""
    plt = _pyplot()
    res = outcome.results
    gp = res.get("gp") or next(iter(res.values()))
    base = res.get(compare)
    ref, ref_d, _ = outcome.reference(gp.t)
    paths = []
    for j in range(2):
        fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
        for ax, series, rs, lab in ((axes[0], "q", ref, f"q{j + 1} [rad]"),
                                    (axes[1], "qd", ref_d, f"qd{j + 1} [rad/s]")):
            ax.plot(gp.t, rs[:, j], "k--", lw=1.2, label="reference")
            ax.plot(gp.t, getattr(gp, series)[:, j], color="tab:red", lw=1.2,
                    label="FL + GP")
            if base is not None and base is not gp:
                ax.plot(base.t, getattr(base, series)[:, j], color="tab:gray", lw=0.9,
                        alpha=0.8, label=f"FL, compensation {compare!r}")
            ax.set_ylabel(lab)
            ax.grid(alpha=0.3)
        axes[0].legend(loc="upper right", fontsize=8)
        axes[1].set_xlabel("time [s]")
        fig.suptitle(f"{title}: joint {j + 1}")
        fig.tight_layout()
        paths.append(save_figure(fig, out / f"joint{j + 1}.png"))

    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(gp.t, gp.tau[:, j], color="tab:red", lw=0.9, label="FL + GP")
        if base is not None and base is not gp:
            ax.plot(base.t, base.tau[:, j], color="tab:gray", lw=0.8, alpha=0.8,
                    label=f"FL, compensation {compare!r}")
        ax.set_ylabel(f"tau{j + 1} [N m]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time [s]")
    fig.suptitle(f"{title}: applied torque")
    fig.tight_layout()
    paths.append(save_figure(fig, out / "torques.png"))
    return paths
