"""Figures like the paper's: identification (figs. 2, 4), torques (3, 5), control (6-8)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rehabgp.plotting import _pyplot, save_figure

__all__ = ["control_figures", "emg_figure", "exercise_figures", "guard_figure",
           "identification_figures", "safety_figure"]

#: most points of a time series drawn in the torque figure of an identification (a
#: 10-minute recording logged at 1 kHz is decimated; a figure shows no more anyway)
MAX_POINTS = 50_000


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
        m = outcome.metrics["identification"]["outputs"][j]
        if "nrmse" in m:  # a simulation: the true h is known
            ax.plot(tt, s.H[test][order, j], color="tab:blue", lw=1.6, label="true h")
            score = f"NRMSE {100 * m['nrmse']:.1f}%, coverage95 {m['coverage95']:.2f}"
        else:  # a recording: only the samples
            score = (f"sample RMSE {m['sample_rmse']:.3g}, sample coverage95 "
                     f"{m['sample_coverage95']:.2f}")
        ax.plot(tt, s.Y[test][order, j], ".", color="0.45", ms=3, label="estimator samples")
        ax.plot(tt, mean, color="tab:red", lw=1.2, label="GP mean")
        ax.set_ylabel(f"h{j + 1} [rad/s²]")
        ax.set_title(f"output {j + 1}: {score}", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncol=4)
    axes[-1].set_xlabel("time [s] (test windows)")
    fig.suptitle(title)
    fig.tight_layout()
    paths = [save_figure(fig, out / "identification.png")]

    r = outcome.result
    step = max(1, len(r) // MAX_POINTS)
    fig, ax = plt.subplots(1, 1, figsize=(9, 3.5))
    for j in range(2):
        ax.plot(r.t[::step], r.tau[::step, j], lw=0.8, label=f"tau{j + 1}")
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


def emg_figure(emg, out: Path, title: str) -> Path:
    """Raw EMG, its envelope and activation per channel, and the derived knee reference."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    for j, (ax, name) in enumerate(zip(axes[:2], ("flexor", "extensor"))):
        ax.plot(emg.t, emg.emg[:, j], color="0.6", lw=0.3, label=f"raw EMG ({name})")
        ax.plot(emg.t, emg.envelope[:, j], color="tab:blue", lw=1.2, label="envelope (MVC)")
        ax.plot(emg.t, emg.activation[:, j], color="tab:red", lw=1.0, label="activation")
        ax.set_ylabel(name)
        ax.legend(loc="upper right", fontsize=8, ncol=3)
        ax.grid(alpha=0.3)
    ax = axes[2]
    if emg.intended is not None:
        ax.plot(emg.t, np.degrees(emg.intended), "k--", lw=1.2, label="intended")
    ax.plot(emg.t, np.degrees(emg.knee), color="tab:red", lw=1.2, label="derived reference")
    cal = emg.calibration
    ax.set_title(f"transformer calibration: R² {cal['r2']:.3f}, RMSE "
                 f"{np.degrees(cal['rmse']):.1f} deg", fontsize=9)
    ax.set_ylabel("knee flexion [deg]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle(f"{title}: EMG front end")
    fig.tight_layout()
    return save_figure(fig, out / "emg.png")


def safety_figure(outcome, supervisor, out: Path, title: str) -> Path:
    """Per joint: q against the range of motion (limits and margins) and the torque against its
    limits, for each compensation, with the supervisor's interventions marked."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    for comp, res in outcome.results.items():
        active = res.flag != 0
        for j in range(2):
            axes[0, j].plot(res.t, res.q[:, j], lw=1.0, label=comp)
            axes[1, j].plot(res.t, res.tau[:, j], lw=0.8, label=comp)
            if active.any():
                axes[1, j].plot(res.t[active], res.tau[active, j], "x", ms=3,
                                label=f"{comp}: intervention")
    for j in range(2):
        for lim, m in ((supervisor.q_min[j], supervisor.margin[j]),
                       (supervisor.q_max[j], -supervisor.margin[j])):
            axes[0, j].axhline(lim, color="k", lw=1.2)
            axes[0, j].axhline(lim + m, color="k", lw=0.8, ls=":")
        for lim in (-supervisor.tau_max[j], supervisor.tau_max[j]):
            axes[1, j].axhline(lim, color="k", lw=1.2)
        axes[0, j].set_ylabel(f"q{j + 1} [rad]")
        axes[1, j].set_ylabel(f"tau{j + 1} [N m]")
        axes[1, j].set_xlabel("time [s]")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[1, 0].legend(loc="upper right", fontsize=7)
    fig.suptitle(f"{title}: limits (solid), soft limits (dotted) and interventions")
    fig.tight_layout()
    return save_figure(fig, out / "safety.png")


def exercise_figures(outcome, out: Path, title: str) -> list[Path]:
    """Tracking error per exercise and compensation (``exercises.png``) and, when a GP
    compensation ran, the GP's std and the applied weight along the last exercise
    (``gp_std.png``; the last is the one furthest from the data in the shipped configs)."""
    plt = _pyplot()
    per = outcome.metrics["control"]["exercises"]
    names = list(per)
    comps = list(next(iter(per.values()))["rms_error"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    width = 0.8 / len(comps)
    x = np.arange(len(names))
    for j, ax in enumerate(axes):
        for k, comp in enumerate(comps):
            vals = [per[n]["rms_error"][comp][j] for n in names]
            ax.bar(x + (k - 0.5 * (len(comps) - 1)) * width, vals, width, label=comp)
        ax.set_xticks(x, names, fontsize=8)
        ax.set_yscale("log")
        ax.set_title(f"joint {j + 1}", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    axes[0].set_ylabel("RMS tracking error after metric_start [rad]")
    axes[1].legend(fontsize=8, ncol=2)
    fig.suptitle(f"{title}: tracking error per exercise")
    fig.tight_layout()
    paths = [save_figure(fig, out / "exercises.png")]
    if "coverage95" in per[names[0]]:
        paths.append(_coverage_figure(plt, per, out, title))
    last = names[-1]
    traces = outcome.traces.get(last, {})
    if traces:
        fig, axes = plt.subplots(2, 2, figsize=(11, 5.5), sharex=True)
        for comp, (t, w, std, *_) in traces.items():
            for j in range(2):
                axes[0, j].plot(t, std[:, j], lw=0.9, label=comp)
                axes[1, j].plot(t, w[:, j], lw=0.9, label=comp)
        for j in range(2):
            axes[0, j].set_title(f"joint {j + 1}", fontsize=9)
            axes[0, j].set_yscale("log")
            axes[1, j].set_xlabel("time [s]")
            for ax in axes[:, j]:
                ax.grid(alpha=0.3)
        axes[0, 0].set_ylabel("GP latent std [rad/s²]")
        axes[1, 0].set_ylabel("applied weight w")
        axes[0, 1].legend(fontsize=8)
        fig.suptitle(f"{title}: GP confidence along exercise {last!r}")
        fig.tight_layout()
        paths.append(save_figure(fig, out / "gp_std.png"))
    guard = guard_figure(outcome, out, title)
    if guard is not None:
        paths.append(guard)
    return paths


#: the compensations whose guard :func:`guard_figure` shows
GUARDED = ("gp_confident", "gp_online")


def guard_figure(outcome, out: Path, title: str) -> Path | None:
    """``guard.png``: where and when the guard of ``gp_confident`` and ``gp_online`` backed
    off. Top: the applied share ``c / mean`` per joint along every exercise (one line per
    exercise and guarded compensation; time offset per exercise so they follow each other).
    Bottom: the (q1, q2) states of each guarded compensation's runs coloured by the smaller of
    the two joints' shares, over the identified box (the GP's training inputs, drawn where
    q1 and q2 are GP inputs). None when no guarded compensation ran."""
    runs = {(ex, comp): tr for ex, by in outcome.traces.items() for comp, tr in by.items()
            if comp in GUARDED}
    if not runs:
        return None
    plt = _pyplot()
    comps = [c for c in GUARDED if any(k[1] == c for k in runs)]
    fig = plt.figure(figsize=(11, 7.5))
    grid = fig.add_gridspec(2, max(2, len(comps)))
    top = [fig.add_subplot(grid[0, : grid.ncols // 2]),
           fig.add_subplot(grid[0, grid.ncols // 2:])]
    exercises = list(outcome.traces)
    span = max(float(tr[0][-1] - tr[0][0]) for tr in runs.values()) if runs else 0.0
    styles = {"gp_confident": "-", "gp_online": "--"}
    for (ex, comp), (t, w, *_rest) in runs.items():
        off = exercises.index(ex) * span
        for j in range(2):
            top[j].plot(t - t[0] + off, w[:, j], styles[comp], lw=0.8,
                        color=f"C{exercises.index(ex)}", label=f"{ex} {comp}")
    for j, ax in enumerate(top):
        ax.axhline(0.9, color="k", lw=0.6, ls=":")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(f"joint {j + 1}: applied share c / mean (dotted: backed off below)",
                     fontsize=9)
        ax.set_xlabel("time, exercises one after the other [s]")
        ax.grid(alpha=0.3)
    top[0].set_ylabel("c / mean")
    top[1].legend(fontsize=7, ncol=2)
    box = None
    if outcome.envelope is not None:
        features, lo, hi = outcome.envelope
        if "q1" in features and "q2" in features:
            i1, i2 = features.index("q1"), features.index("q2")
            box = (lo[i1], lo[i2], hi[i1] - lo[i1], hi[i2] - lo[i2])
    for k, comp in enumerate(comps):
        ax = fig.add_subplot(grid[1, k])
        pts = [(tr[3], tr[1].min(axis=1)) for (ex, c), tr in runs.items() if c == comp]
        q = np.concatenate([p[0] for p in pts])
        w = np.concatenate([p[1] for p in pts])
        sc = ax.scatter(q[:, 0], q[:, 1], c=w, s=3, vmin=0.0, vmax=1.0, cmap="viridis")
        if box is not None:
            ax.add_patch(plt.Rectangle(box[:2], box[2], box[3], fill=False, color="tab:red",
                                       lw=1.2, label="identified box"))
            ax.legend(fontsize=7, loc="upper right")
        ax.set_xlabel("q1 [rad]")
        ax.set_ylabel("q2 [rad]")
        ax.set_title(f"{comp}: min over joints of c / mean", fontsize=9)
        ax.grid(alpha=0.3)
        fig.colorbar(sc, ax=ax)
    fig.suptitle(f"{title}: where and when the guard backed off")
    fig.tight_layout()
    return save_figure(fig, out / "guard.png")


def _coverage_figure(plt, per: dict, out: Path, title: str) -> Path:
    """``coverage.png``: per exercise and joint, the share of the gp run's samples inside the
    identified GP's 95 % interval, its own and calibrated online, against 0.95."""
    names = list(per)
    comp = "gp" if "gp" in per[names[0]]["coverage95"] else next(iter(per[names[0]]["coverage95"]))
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    x = np.arange(len(names))
    for j, ax in enumerate(axes):
        for k, (key, label) in enumerate((("coverage95", "GP's own std"),
                                          ("coverage95_calibrated", "calibrated online"))):
            vals = [per[n][key][comp][j] for n in names]
            ax.bar(x + (k - 0.5) * 0.38, vals, 0.38, label=label)
        ax.axhline(0.95, color="k", lw=0.8, ls="--")
        ax.set_xticks(x, names, fontsize=8)
        ax.set_ylim(0.0, 1.05)
        ax.set_title(f"joint {j + 1}", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    axes[0].set_ylabel(f"share of the {comp!r} run's samples\ninside the 95 % interval")
    axes[1].legend(fontsize=8, loc="lower right")
    fig.suptitle(f"{title}: coverage of the unseen exercises' samples")
    fig.tight_layout()
    return save_figure(fig, out / "coverage.png")
