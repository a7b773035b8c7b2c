"""Run configured experiments and write their outputs; reproduce the paper's examples."""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from rehabgp._errors import OutputError
from rehabgp._io import atomic_write, save_container
from rehabgp._outputs import check_output, output_transaction
from rehabgp._parallel import process_map
from rehabgp._validation import check_int
from rehabgp._version import __version__
from rehabgp.control import GP_COMPENSATIONS
from rehabgp.control.compensator import INFO_KEY, compensator_info
from rehabgp.experiments.config import ExperimentConfig, as_config, load_config
from rehabgp.experiments.figures import (
    GUARDED,
    control_figures,
    emg_figure,
    exercise_figures,
    identification_figures,
    safety_figure,
)
from rehabgp.experiments.pipeline import run_control, run_identification
from rehabgp.experiments.preflight import check_experiment
from rehabgp.sim import SimulationDiverged

__all__ = ["ALL", "EXAMPLES", "REPRODUCTIONS", "ExperimentPlan", "example_config_path",
           "plan_experiment", "plan_reproduce", "planned_outputs", "reproduce", "run_experiment",
           "write_identification", "write_json"]

#: reproducible experiments: name -> the shipped configurations it runs (in configs/)
REPRODUCTIONS = {
    "example1": ("example1",), "example2": ("example2",), "example3": ("example3",),
    # identification on a designed excitation, control on unseen exercises
    "generalization": ("generalization_friction", "generalization_human_force"),
    # a spastic knee following an EMG-derived reference, supervisor active
    "patient": ("patient",),
    # MyoSuite's musculoskeletal leg as the patient (the myoleg extra)
    "myoleg": ("myoleg",),
}
#: every shipped configuration
EXAMPLES = tuple(c for configs in REPRODUCTIONS.values() for c in configs)
#: what ``reproduce all`` runs (the Quickstart's main job): the paper's examples and the
#: generalisation experiment; the patient's reproduction takes minutes and runs by name
ALL = ("example1", "example2", "example3", *REPRODUCTIONS["generalization"])


def example_config_path(name: str) -> Path:
    """Path of a shipped configuration (one of :data:`EXAMPLES`)."""
    if name not in EXAMPLES:
        raise ValueError(f"unknown example {name!r}; known: {', '.join(EXAMPLES)}")
    return Path(str(resources.files("rehabgp.experiments") / "configs" / f"{name}.toml"))


def planned_outputs(cfg: ExperimentConfig) -> list[str]:
    """The files :func:`run_experiment` writes for ``cfg``, relative to its folder."""
    files = ["metrics.json", "timing.json", "data.npz", "config.json", "torques.png"]
    identifies, comps = cfg.has("identification"), cfg.control.compensations
    if identifies:
        files.append("gp.npz")
    if cfg.has("control"):
        files += ["joint1.png", "joint2.png", "exercises.png"]
        if identifies and any(c in GP_COMPENSATIONS for c in comps):
            files.append("gp_std.png")
        if identifies and any(c in GUARDED for c in comps):
            files.append("guard.png")
        if identifies:
            files += ["identification/identification.png", "identification/torques.png",
                      "coverage.png"]
    else:
        files.append("identification.png")
    if cfg.reference.source == "emg":
        files.append("emg.png")
    if cfg.safety.enabled and cfg.has("control"):
        files.append("safety.png")
    return files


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
            "tau": res.tau[::every], "h": res.h[::every], "h_true": res.h_true[::every],
            "h_hat": res.h_hat[::every]}


def write_identification(ident, out: Path, cfg: ExperimentConfig, params) -> dict:
    """Save an identification's GP as ``out/gp.npz`` (deterministic bytes, with what
    :meth:`rehabgp.Compensator.load` needs besides the model: features, the nominal robot
    ``params`` and the guard of ``cfg``); return its arrays for ``data.npz``:
    samples, split, test predictions and the run decimated by 10."""
    s = ident.samples
    arrays = {"samples_t": s.t, "samples_X": s.X, "samples_Y": s.Y, "samples_H": s.H,
              "train": ident.train, "test": ident.test, "test_mean": ident.mean,
              "test_std": ident.std}
    arrays.update({f"ident_{k}": v for k, v in _decimate(ident.result, 10).items()})
    guard = cfg.control.guard(cfg.controller)
    info = compensator_info(list(cfg.identification.features), params,
                            {**guard, "gains": list(guard["gains"])})
    ident.gp.save(out / "gp.npz", info={INFO_KEY: info})  # deterministic bytes already
    return arrays


def write_json(path: Path, data: dict) -> None:
    """Write ``data`` as strict JSON (non-finite floats as null), atomically."""
    _write_json(path, _json_safe(data))


@dataclass
class ExperimentPlan:
    """Configurations that passed every check, and where their outputs go.

    Made by :func:`plan_experiment` or :func:`plan_reproduce` (the validation phase: nothing
    has run or been written); :meth:`run` is the run phase. Each entry's configuration is an
    :class:`~rehabgp.experiments.config.ExperimentConfig`.
    """

    out: Path
    force: bool
    #: (name, configuration, setup, subfolder or "" for the output folder itself)
    entries: list = field(default_factory=list)
    scope: list | None = None
    #: the options of :func:`check_experiment` the entries passed with (a worker process
    #: builds its setup again with them)
    checks: dict = field(default_factory=dict)

    def planned(self) -> list[str]:
        """Every output file, relative to :attr:`out`."""
        return [str(Path(sub) / f) for _, cfg, _, sub in self.entries
                for f in planned_outputs(cfg)]

    def run(self, quiet: bool = False, print_summary: bool = True, workers: int = 1) -> dict:
        """Run every entry into a temporary folder and move the outputs into :attr:`out` when
        all have finished; returns the metrics by name. A failure leaves :attr:`out` as it
        was; a divergence (:class:`SimulationDiverged`, named by its phase: identification
        pass k, exercise, compensation, time) writes the failing entry's metrics up to it,
        with ``"failure"``, to ``<out>.partial-metrics.json`` beside :attr:`out`.

        ``workers`` > 1 runs the entries on that many spawned processes at once (at most one
        per entry); the outputs are the same bytes as a serial run's, only ``timing.json``
        differs. A script that calls this with ``workers > 1`` needs the usual
        ``if __name__ == "__main__":`` guard (a spawned worker imports the calling script).
        """
        workers = min(check_int("workers", workers, low=1), len(self.entries))
        try:
            return self._run(quiet, print_summary, workers)
        except SimulationDiverged as exc:
            if exc.partial_metrics is None:
                raise
            # the output folder keeps the earlier run; the partial metrics go beside it, never
            # over a user's file of that name
            path = _partial_metrics_path(self.out)
            write_json(path, exc.partial_metrics)
            raise type(exc)(f"{exc}; the metrics up to the failure are in {path}", exc.time,
                            exc.state, exc.result, exc.phase, exc.partial_metrics) from None

    def _run(self, quiet: bool, print_summary: bool, workers: int) -> dict:
        results, timing = {}, {}
        started = time.perf_counter()
        with output_transaction(self.out, self.force, self.planned(), self.scope) as staging:
            if workers == 1:
                for name, cfg, setup, sub in self.entries:
                    if not quiet and sub:
                        print(f"running {name} ...", file=sys.stderr, flush=True)
                    results[name], timing[name] = _write_experiment(cfg, setup, staging / sub,
                                                                    quiet)
            else:
                if not quiet:
                    print(f"running {', '.join(e[0] for e in self.entries)} on {workers} "
                          f"processes ...", file=sys.stderr, flush=True)
                # longest first: the last entry to finish is then a short one started late,
                # not a long one (reproduce all on 2 processes: 66 s of the serial entries'
                # times instead of 81 s in the plan's order)
                order = sorted(range(len(self.entries)),
                               key=lambda i: -_simulated_steps(self.entries[i][1]))
                jobs = [(self.entries[i][1], staging / self.entries[i][3], self.checks)
                        for i in order]
                done = {}
                for k, (metrics, wall) in process_map(_run_entry, jobs, workers):
                    i = order[k]
                    done[i] = metrics, wall
                    if not quiet:
                        print(f"  {self.entries[i][0]} done ({wall['wall_seconds']:.1f} s)",
                              file=sys.stderr, flush=True)
                for i, (name, *_) in enumerate(self.entries):  # in the plan's order
                    results[name], timing[name] = done[i]
        if print_summary:
            print(summary_table(results, timing))
            if len(self.entries) > 1 or self.entries[0][3]:
                print(f"total {time.perf_counter() - started:.1f} s; outputs in {self.out}")
        return results


def _simulated_steps(cfg: ExperimentConfig) -> float:
    """Integration steps an entry simulates (identification passes, control runs of every
    compensation and exercise): what its run time, compile apart, grows with."""
    ident, ctl = cfg.identification, cfg.control
    seconds = ident.T * ident.passes if cfg.has("identification") else 0.0
    if cfg.has("control"):
        seconds += ctl.T * len(ctl.compensations) * max(1, len(ctl.exercises or ()))
    return seconds / cfg.simulation.dt


def _run_entry(job: tuple) -> tuple[dict, dict]:
    """One entry of a plan in a worker process: its setup built again from the configuration
    (deterministic), its outputs written into its staging subfolder."""
    cfg, folder, checks = job
    return _write_experiment(cfg, check_experiment(cfg, **checks), folder, quiet=True)


def plan_experiment(cfg: ExperimentConfig, out: str | Path, *, force: bool = False,
                    allow_outside: bool = False, allow_import: bool = False,
                    max_steps: float | None = None,
                    max_log_bytes: float | None = None) -> ExperimentPlan:
    """Check a validated configuration and its output folder completely (nothing is written).

    Raises :class:`ConfigError`, :class:`rehabgp._errors.OutputError` or, for user code that
    fails when loaded, :class:`rehabgp._errors.UserCodeError`.
    """
    cfg = as_config(cfg)
    checks = {"allow_outside": allow_outside, "allow_import": allow_import,
              "max_steps": max_steps, "max_log_bytes": max_log_bytes}
    setup = check_experiment(cfg, **checks)
    plan = ExperimentPlan(Path(out), force, [(cfg.experiment.name, cfg, setup, "")],
                          checks=checks)
    check_output(plan.out, force, plan.planned())
    return plan


def plan_reproduce(example: str, out: str | Path, *, force: bool = False,
                   max_steps: float | None = None,
                   max_log_bytes: float | None = None) -> ExperimentPlan:
    """:func:`plan_experiment` for a reproduction of :data:`REPRODUCTIONS` (or ``"all"``), each
    of its configurations into ``out/<configuration>/``.

    Only the named configurations' earlier outputs are replaced; another's stay.
    """
    if example != "all" and example not in REPRODUCTIONS:
        raise ValueError(f"unknown reproduction {example!r}; known: "
                         f"{', '.join(REPRODUCTIONS)}, all")
    names = ALL if example == "all" else REPRODUCTIONS[example]
    checks = {"max_steps": max_steps, "max_log_bytes": max_log_bytes}
    plan = ExperimentPlan(Path(out), force, scope=list(names), checks=checks)
    for name in names:
        cfg = load_config(example_config_path(name))
        setup = check_experiment(cfg, **checks)
        plan.entries.append((name, cfg, setup, name))
    check_output(plan.out, force, plan.planned())
    return plan


def run_experiment(cfg: ExperimentConfig, out: str | Path, quiet: bool = False,
                   print_summary: bool = True, **options) -> dict:
    """Run the tasks of a validated configuration and write its outputs into ``out``.

    Writes ``metrics.json`` (deterministic: the same configuration gives the same bytes),
    ``timing.json`` (wall-clock durations), ``data.npz`` (samples, split, predictions,
    decimated time series), ``gp.npz``, ``config.json`` (the complete configuration with
    defaults) and PNG figures; returns the metrics. ``options`` are those of
    :func:`plan_experiment` (``force``, ``allow_outside``, ``allow_import``, ``max_steps``,
    ``max_log_bytes``); a folder that already holds files needs ``force=True``.
    """
    plan = plan_experiment(cfg, out, **options)
    return plan.run(quiet=quiet, print_summary=print_summary)[plan.entries[0][0]]


def _partial_metrics_path(out: Path) -> Path:
    """``OUT.partial-metrics.json`` if free or an earlier failure's (a JSON table with
    ``"failure"``), else the first such ``OUT-k.partial-metrics.json``."""
    for k in range(1, 10_000):
        path = out.with_name(out.name + (f"-{k}" if k > 1 else "") + ".partial-metrics.json")
        if not os.path.lexists(path):
            return path
        try:
            if (path.is_file() and not path.is_symlink()
                    and "failure" in json.loads(path.read_text(encoding="utf-8"))):
                return path
        except (OSError, ValueError, TypeError):
            pass
    raise OutputError(f"--out {out}: no free name for {out.name}.partial-metrics.json next "
                      f"to it")


def _write_experiment(cfg: ExperimentConfig, setup, out: Path,
                      quiet: bool) -> tuple[dict, dict]:
    """Run one configuration and write its outputs into the (temporary) folder ``out``;
    returns ``(metrics, timing)``."""
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    tasks = cfg.experiment.tasks
    title = cfg.experiment.name
    progress = not quiet
    metrics: dict = {"experiment": title, "rehabgp_version": __version__,
                     "seed": cfg.experiment.seed}
    timing: dict = {}
    arrays: dict = {}
    ident = None
    try:
        if "identification" in tasks:
            ident = run_identification(cfg, setup, progress=progress)
            metrics.update(ident.metrics)
            timing.update(ident.timing)
            arrays.update(write_identification(ident, out, cfg, setup.params))
        if "control" in tasks:
            control = run_control(cfg, ident.gp if ident else None, setup, progress=progress)
            metrics.update(control.metrics)
    except SimulationDiverged as exc:
        # what ran before the failure, and where it failed (ExperimentPlan.run writes it)
        metrics["failure"] = {"message": str(exc), **(exc.phase or {"time": exc.time}),
                              "state": np.asarray(exc.state).tolist()}
        exc.partial_metrics = _json_safe(metrics)
        raise
    if "control" in tasks:
        every = max(1, round(1e-3 / setup.sim_kwargs["control_dt"]))
        for comp, res in control.results.items():
            arrays.update({f"control_{comp}_{k}": v for k, v in _decimate(res, every).items()})
    if ident is not None and "control" not in tasks:
        identification_figures(ident, out, title)
    if "control" in tasks:
        compare = "none" if "none" in control.results else next(iter(control.results))
        control_figures(control, out, title, compare=compare)
        exercise_figures(control, out, title)
        if ident is not None:
            identification_figures(ident, out / "identification", title)
        supervisor = setup.sim_kwargs.get("supervisor")
        if supervisor is not None:
            safety_figure(control, supervisor, out, title)
    if setup.emg is not None:
        emg_figure(setup.emg, out, title)
        arrays.update({"emg_t": setup.emg.t, "emg_raw": setup.emg.emg,
                       "emg_envelope": setup.emg.envelope, "emg_knee": setup.emg.knee})
        metrics["emg"] = {"calibration": setup.emg.calibration,
                          "tracking_of_intent": setup.emg.tracking_of_intent()}
    timing["wall_seconds"] = time.perf_counter() - started
    metrics = _json_safe(metrics)
    save_container(out / "data.npz", "rehabgp.experiment", 1, metrics, arrays)
    _write_json(out / "config.json", cfg.to_dict())
    _write_json(out / "metrics.json", metrics)
    _write_json(out / "timing.json", _json_safe(timing))
    return metrics, timing


def summary_table(all_metrics: dict, timing: dict | None = None) -> str:
    """Plain-text table of the headline numbers of one or more experiments (``timing``: the
    contents of their ``timing.json`` by name, for the fit times)."""
    lines = []
    for name, m in all_metrics.items():
        fit = (timing or {}).get(name, {}).get("fit_seconds", math.nan)
        if "identification" in m:
            e = m["estimator"]
            lines.append(f"{name}: identification  n_train={m['identification']['n_train']} "
                         f"n_test={m['identification']['n_test']} "
                         f"fit={fit:.2f}s  "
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
        for comp, cl in m.get("clinical", {}).items():
            n_safe = cl.get("safety", {}).get("n_interventions", 0)
            ratio = cl["assistance_ratio"]
            lines.append(f"  clinical {comp:6s} ROM {cl['rom_deg'][0]:.1f} / "
                         f"{cl['rom_deg'][1]:.1f} deg, assistance ratio "
                         f"{'n/a' if ratio is None else f'{ratio:.2f}'}, peak patient torque "
                         f"{max(cl['peak_interaction_torque']):.1f} N m, interaction work "
                         f"{cl['interaction_work']:.1f} J, safety interventions {n_safe}")
    return "\n".join(lines)


def _fmt(x) -> str:
    return "never" if x is None else f"{x:.3f}"


def reproduce(example: str, out: str | Path, quiet: bool = False,
              print_summary: bool = True, **options) -> dict:
    """Reproduce one of the paper's examples (or ``"all"``) into ``out/<example>/``.

    Each example is :func:`run_experiment` on its shipped configuration
    (:func:`example_config_path`); ``options`` are those of :func:`plan_reproduce`
    (``force``, ``max_steps``, ``max_log_bytes``) and ``workers`` (:meth:`ExperimentPlan.run`).
    Returns the metrics by example.
    """
    workers = options.pop("workers", 1)
    return plan_reproduce(example, out, **options).run(quiet=quiet, print_summary=print_summary,
                                                       workers=workers)
