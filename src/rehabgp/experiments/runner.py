"""Run configured experiments and write their outputs; reproduce the paper's examples."""

from __future__ import annotations

import json
import shutil
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np

from rehabgp import __version__
from rehabgp._io import atomic_write, save_container
from rehabgp.experiments.config import load_config
from rehabgp.experiments.figures import control_figures, identification_figures
from rehabgp.experiments.pipeline import build_setup, run_control, run_identification

__all__ = ["EXAMPLES", "example_config_path", "reproduce", "run_experiment"]

EXAMPLES = ("example1", "example2", "example3")

#: what :func:`run_experiment` writes into its folder (removed first, so no earlier run mixes in)
OUTPUTS = ("metrics.json", "data.npz", "config.json", "gp.npz", "identification.png",
           "torques.png", "joint1.png", "joint2.png", "identification")


def example_config_path(name: str) -> Path:
    """Path of a shipped example configuration (``example1`` .. ``example3``)."""
    if name not in EXAMPLES:
        raise ValueError(f"unknown example {name!r}; known: {', '.join(EXAMPLES)}")
    return Path(str(resources.files("rehabgp.experiments") / "configs" / f"{name}.toml"))


def _write_json(path: Path, data: dict) -> None:
    text = json.dumps(data, indent=2, allow_nan=False, default=float)
    atomic_write(path, lambda tmp: tmp.write_text(text + "\n"))


def _json_safe(obj):
    """Replace non-finite floats by None so that metrics.json is strict JSON."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    return obj


def _decimate(res, every: int) -> dict:
    return {"t": res.t[::every], "q": res.q[::every], "qd": res.qd[::every],
            "tau": res.tau[::every], "h": res.h[::every], "h_hat": res.h_hat[::every]}


def run_experiment(cfg: dict, out: str | Path, quiet: bool = False,
                   print_summary: bool = True) -> dict:
    """Run the tasks of a validated configuration and write its outputs into ``out``.

    Writes ``metrics.json``, ``data.npz`` (samples, split, predictions, decimated time series),
    ``config.json`` (the complete configuration with defaults) and PNG figures; returns the
    metrics.
    """
    out = Path(out)
    setup = build_setup(cfg)
    out.mkdir(parents=True, exist_ok=True)
    for name in OUTPUTS:
        stale = out / name
        if stale.is_dir() and not stale.is_symlink():
            shutil.rmtree(stale)
        else:
            stale.unlink(missing_ok=True)
    started = time.perf_counter()
    tasks = cfg["experiment"]["tasks"]
    title = cfg["experiment"]["name"]
    progress = not quiet
    metrics: dict = {"experiment": title, "rehabgp_version": __version__,
                     "seed": cfg["experiment"]["seed"]}
    arrays: dict = {}
    ident = None
    if "identification" in tasks:
        ident = run_identification(cfg, setup, progress=progress)
        metrics.update(ident.metrics)
        s = ident.samples
        arrays.update({"samples_t": s.t, "samples_X": s.X, "samples_Y": s.Y, "samples_H": s.H,
                       "train": ident.train, "test": ident.test, "test_mean": ident.mean,
                       "test_std": ident.std})
        arrays.update({f"ident_{k}": v for k, v in _decimate(ident.result, 10).items()})
        ident.gp.save(out / "gp.npz")
    if "control" in tasks:
        control = run_control(cfg, ident.gp if ident else None, setup, progress=progress)
        metrics.update(control.metrics)
        every = max(1, round(1e-3 / cfg["simulation"]["control_dt"]))
        for comp, res in control.results.items():
            arrays.update({f"control_{comp}_{k}": v for k, v in _decimate(res, every).items()})
    if ident is not None and "control" not in tasks:
        identification_figures(ident, out, title)
    if "control" in tasks:
        compare = "none" if "none" in control.results else next(iter(control.results))
        control_figures(control, out, title, compare=compare)
        if ident is not None:
            identification_figures(ident, out / "identification", title)
    metrics["wall_seconds"] = time.perf_counter() - started
    metrics = _json_safe(metrics)
    save_container(out / "data.npz", "rehabgp.experiment", 1, metrics, arrays)
    _write_json(out / "config.json", {k: v for k, v in cfg.items() if not k.startswith("_")})
    _write_json(out / "metrics.json", metrics)
    if print_summary:
        print(summary_table({title: metrics}))
    return metrics


def summary_table(all_metrics: dict) -> str:
    """Plain-text table of the headline numbers of one or more experiments."""
    lines = []
    for name, m in all_metrics.items():
        if "identification" in m:
            e = m["estimator"]
            lines.append(f"{name}: identification  n_train={m['identification']['n_train']} "
                         f"n_test={m['identification']['n_test']} "
                         f"fit={m['identification']['fit_seconds']:.2f}s  "
                         f"FTE bound={e['convergence_time_bound']:.3f}s "
                         f"observed={_fmt(e['convergence_time_observed'])}s")
            lines.append(f"  {'output':8s}{'RMSE':>10s}{'NRMSE':>9s}{'R2':>8s}{'cov95':>8s}"
                         f"{'MSLL':>8s}{'sample RMSE':>13s}")
            for j, o in enumerate(m["identification"]["outputs"]):
                lines.append(f"  h{j + 1:<7d}{o['rmse']:10.4f}{100 * o['nrmse']:8.2f}%"
                             f"{o['r2']:8.3f}{o['coverage95']:8.3f}{o['msll']:8.2f}"
                             f"{e['sample_rmse'][j]:13.4f}")
        if "control" in m:
            c = m["control"]
            lines.append(f"{name}: control (RMS tracking error after {c['metric_start']} s)")
            lines.append(f"  {'compensation':14s}{'e1 [rad]':>11s}{'e2 [rad]':>11s}"
                         f"{'max|tau| [N m]':>20s}{'roughness [N m/step]':>24s}")
            for comp, err in c["rms_error"].items():
                mt, rough = c["max_abs_torque"][comp], c["torque_roughness"][comp]
                lines.append(f"  {comp:14s}{err[0]:11.2e}{err[1]:11.2e}"
                             f"{mt[0]:10.2f}{mt[1]:10.2f}{rough[0]:12.4f}{rough[1]:12.4f}")
    return "\n".join(lines)


def _fmt(x) -> str:
    return "never" if x is None else f"{x:.3f}"


def reproduce(example: str, out: str | Path, quiet: bool = False,
              print_summary: bool = True) -> dict:
    """Reproduce one of the paper's examples (or ``"all"``) into ``out/<example>/``.

    Each example is :func:`run_experiment` on its shipped configuration
    (:func:`example_config_path`). Returns the metrics by example.
    """
    names = EXAMPLES if example == "all" else (example,)
    for name in names:
        example_config_path(name)
    out = Path(out)
    results = {}
    started = time.perf_counter()
    for name in names:
        cfg = load_config(example_config_path(name))
        target = out / name
        if target.exists():
            shutil.rmtree(target)
        if not quiet:
            print(f"running {name} ...", file=sys.stderr, flush=True)
        results[name] = run_experiment(cfg, target, quiet=quiet, print_summary=False)
    if print_summary:
        print(summary_table(results))
        print(f"total {time.perf_counter() - started:.1f} s; outputs in {out}")
    return results
