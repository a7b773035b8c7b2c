"""Offline identification from a robot's recording (``rehabgp identify``).

The configuration is an experiment configuration (the estimator, the robot's nominal model,
``[identification]``'s sampler, features and split, ``[gp]``) plus a ``[recording]`` table
(:class:`~rehabgp.recordings.RecordingSpec`). The pipeline is that of
:func:`rehabgp.experiments.pipeline.run_identification` with the simulation replaced by the
recording: read -> clean into segments (:func:`rehabgp.recordings.prepare`) -> the estimator's
own kernels on each segment -> integrate-and-dump samples after each segment's Lemma-1 bound
-> the same split, GP and predictions -> the outputs of ``rehabgp run``'s identification
without the fields that need the true h, plus ``recording.json`` (the cleaning report).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from rehabgp._io import save_container
from rehabgp._outputs import check_output, output_transaction
from rehabgp._version import __version__
from rehabgp.core.preflight import check_budget
from rehabgp.estimators import IntegrateAndDump
from rehabgp.experiments.config import (
    ConfigError,
    DynamicsTable,
    ExperimentConfig,
    as_config,
    read_toml,
    validate_config,
)
from rehabgp.experiments.figures import identification_figures
from rehabgp.experiments.metrics import sample_metrics
from rehabgp.experiments.pipeline import (
    IdentificationOutcome,
    fit_and_predict,
    fit_summary,
    join_results,
    split_samples,
    stack_samples,
)
from rehabgp.experiments.preflight import check_experiment
from rehabgp.experiments.runner import write_identification, write_json
from rehabgp.experiments.setup import Setup
from rehabgp.recordings import (
    PreparedRecording,
    RecordingError,
    RecordingSpec,
    prepare,
    read_table,
    segment_result,
    spec_from_table,
)

__all__ = ["IDENTIFY_OUTPUTS", "IdentifyPlan", "load_identify_config", "plan_identify",
           "run_identify"]

#: a recorded torque above this many times the largest torque gravity exerts on the joint in
#: the nominal model is refused. A rehabilitation robot's torque is of the order of what holds
#: the leg against gravity plus the inertial torque of slow exercises: 50 times the default
#: model's knee gravity torque (11.7 N m) is 585 N m, above the strongest knee extensions
#: (about 300 N m), while a torque logged in N mm is 1000 times its value in N m
TORQUE_PLAUSIBLE = 50.0
#: the samples are refused when the unknown dynamics the estimator saw exceed its ``nu`` this
#: many times: ``run`` warns from 1 (the finite-time guarantee is void), but 10 times is what
#: wrong units give (angles in degrees scale h by 57, torques in N mm by about 1000)
SLIDING_IMPLAUSIBLE = 10.0

#: the files ``rehabgp identify`` writes
IDENTIFY_OUTPUTS = ("metrics.json", "timing.json", "data.npz", "gp.npz", "config.json",
                    "recording.json", "identification.png", "torques.png")


def load_identify_config(path) -> tuple[ExperimentConfig, RecordingSpec]:
    """Read a TOML configuration of ``rehabgp identify``: ``(experiment configuration,
    recording spec)``; the ``[recording]`` table is optional (its defaults, documented in
    ``docs/recordings.md``), every other section is validated as by ``rehabgp run``.

    Raises :class:`ConfigError` naming the file and the key.
    """
    path = Path(path)
    data = read_toml(path)
    table = data.pop("recording", {})
    cfg = validate_config(data, where=str(path), base_dir=path.resolve().parent)
    try:
        spec = spec_from_table(table, str(path))
    except RecordingError as exc:
        raise ConfigError(str(exc)) from None
    return cfg, spec


@dataclass
class IdentifyPlan:
    """A recording and a configuration that passed every check (nothing written yet)."""

    cfg: ExperimentConfig
    setup: Setup
    prepared: PreparedRecording
    sampler: IntegrateAndDump
    out: Path
    force: bool

    def run(self, quiet: bool = False) -> dict:
        """Identify and write the outputs into :attr:`out` (through a temporary folder that
        replaces them only when everything is written); returns the metrics."""
        with output_transaction(self.out, self.force, list(IDENTIFY_OUTPUTS)) as staging:
            metrics = _write_identify(self, staging)
        if not quiet:
            m = metrics["identification"]
            rec = metrics["recording"]
            print(f"identified from {rec['n_segments']} segment(s), {rec['n_issues']} kind(s) "
                  f"of problem reported: n_train={m['n_train']} n_test={m['n_test']}; "
                  f"sample RMSE " + " / ".join(f"{o['sample_rmse']:.3g}" for o in m["outputs"])
                  + f"; outputs in {self.out}")
        return metrics


def plan_identify(recording, cfg: ExperimentConfig, spec: RecordingSpec, out, *,
                  force: bool = False,
                  max_steps: float | None = None,
                  max_log_bytes: float | None = None) -> IdentifyPlan:
    """Check the configuration, read and clean the recording, and check the output folder;
    nothing is written.

    Raises :class:`ConfigError` (configuration), :class:`RecordingError` (the recording, one
    line naming the rows) or :class:`rehabgp._errors.OutputError`.
    """
    cfg = as_config(cfg)
    where = cfg.source
    # a recording has its own dynamics: [dynamics] (possibly code) is neither loaded nor run
    setup = check_experiment(replace(cfg, dynamics=DynamicsTable(name="zero")))
    prepared = prepare(read_table(recording, spec), spec)
    ident = cfg.identification
    period = prepared.period
    try:
        setup.estimator.check_discretisation(period)
    except ValueError as exc:
        raise ConfigError(f"{where}: at the recording's estimator period {period:.4g} s: "
                          f"{exc}") from None
    sampler = ident.sampler()
    try:
        window = sampler.window_ticks(period)
    except ValueError as exc:
        raise ConfigError(f"{where}: [identification] sample_rate: {exc} (the estimator "
                          f"period is the recording's, {period:.4g} s; set [recording] "
                          f"period)") from None
    check_plausible_torque(prepared, setup.params)
    n_ticks = [s.t.size for s in prepared.segments]
    try:
        check_budget([(f"segment {i} of the recording", n, n, ident.log_every)
                      for i, n in enumerate(n_ticks)],
                     {"max_steps": "--max-steps", "max_log_bytes": "--max-log-bytes"},
                     cfg.limits.max_steps if max_steps is None else max_steps,
                     cfg.limits.max_log_bytes if max_log_bytes is None else max_log_bytes)
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    n_windows = sum(n // window for n in n_ticks)
    try:
        split_samples(n_windows, ident.test_fraction, ident.split, 0)
    except ValueError as exc:
        raise RecordingError(f"{prepared.source}: {n_windows} sample windows of "
                             f"{1 / ident.sample_rate:g} s in the segments: {exc}") from None
    out = check_output(out, force, list(IDENTIFY_OUTPUTS))
    return IdentifyPlan(cfg, setup, prepared, sampler, Path(out), force)


def gravity_torque_max(params) -> np.ndarray:
    """The largest torque gravity exerts on each joint of the nominal model, N m (over a
    grid of poses: joint 1 carries both links, joint 2 the leg)."""
    from rehabgp.robot.model import KneeRobot

    robot = KneeRobot(params)
    grid = np.linspace(-np.pi, np.pi, 73)
    return np.max([np.abs(robot.gravity([a, b])) for a in grid for b in grid], axis=0)


def check_plausible_torque(prepared: PreparedRecording, params) -> None:
    """Refuse torques far beyond what the nominal robot model makes plausible
    (:data:`TORQUE_PLAUSIBLE` times its gravity torque): N mm for N m, a corrupt cell."""
    limit = TORQUE_PLAUSIBLE * gravity_torque_max(params)
    for i, seg in enumerate(prepared.segments):
        at = np.argmax(np.abs(seg.tau), axis=0)
        for j in range(2):
            peak = abs(seg.tau[at[j], j])
            if peak > limit[j]:
                raise RecordingError(
                    f"{prepared.source}: torque of joint {j + 1} reaches {peak:.4g} N m at "
                    f"t = {seg.t[at[j]]:.6g} s (segment {i}), more than "
                    f"{TORQUE_PLAUSIBLE:g} times the largest gravity torque of the nominal "
                    f"model ({limit[j] / TORQUE_PLAUSIBLE:.3g} N m): is it in N mm? torques "
                    f"must be in N m (scale the column, or check [robot] params)")


def _check_sliding(res, estimator, source: str, i: int) -> None:
    """The sliding-condition check ``run`` performs (a warning), and a refusal when the
    unknown dynamics exceed the estimator's ``nu`` by :data:`SLIDING_IMPLAUSIBLE`: units."""
    diag = estimator.diagnose(res, warn=False)
    h_l1, nu = diag.get("h_l1_max", np.nan), diag.get("nu", np.nan)
    if diag.get("checked") and h_l1 > SLIDING_IMPLAUSIBLE * nu:
        raise RecordingError(
            f"{source}: in segment {i} the estimator sees unknown dynamics of "
            f"||h||_1 = {h_l1:.3g} rad/s^2, {h_l1 / nu:.3g} times its nu = {nu:g}: the samples "
            f"would be meaningless. Are the angles in degrees (set [recording] angle_unit = "
            f"'deg') or the torques in N mm (they must be in N m)? If the units are right, "
            f"raise [estimator] nu above {h_l1:.3g}")
    estimator.diagnose(res, stacklevel=4)  # warns as in ``run`` when the condition fails


def run_identify(prepared: PreparedRecording, cfg: ExperimentConfig, setup: Setup,
                 sampler: IntegrateAndDump | None = None) -> IdentificationOutcome:
    """Identify from a prepared recording: the estimator on each segment, the samples after
    each segment's convergence bound, the GP of ``[gp]`` fitted as by ``run_identification``.

    ``outcome.result`` is the segments' results joined (its true-state and true-h columns NaN);
    ``outcome.metrics`` has no field that needs the true h.
    """
    cfg = as_config(cfg)
    ident = cfg.identification
    features = ident.features
    sampler = ident.sampler() if sampler is None else sampler
    started = time.perf_counter()
    results, parts, bounds = [], [], []
    for seg in prepared.segments:
        res = segment_result(seg, setup.estimator, setup.params, sampler, prepared.period,
                             ident.log_every, {"recording": prepared.source})
        _check_sliding(res, setup.estimator, prepared.source, len(results))
        bounds.append(setup.estimator.convergence_bound(res))
        results.append(res)
        parts.append(sampler.samples(res, discard_before="bound", features=features))
    samples = stack_samples(parts, features)
    try:
        split_samples(len(samples), ident.test_fraction, ident.split, 0)
    except ValueError as exc:
        raise RecordingError(f"{prepared.source}: {len(samples)} sample windows after the "
                             f"estimator's convergence bound of each segment: {exc}") from None
    estimator_seconds = time.perf_counter() - started
    gp = setup.gp
    train, test, mean, std, fit_seconds = fit_and_predict(gp, samples, cfg)
    _, std_noisy = gp.predict(samples.X[test], return_std=True, include_noise=True)
    metrics = {
        "identification": {"outputs": sample_metrics(samples.Y[test], mean, std_noisy),
                           **fit_summary(gp, train, test, cfg)},
        "estimator": {"convergence_time_bound": bounds, "n_samples": len(samples),
                      "segments": len(prepared.segments)},
        "recording": {"n_rows": prepared.n_rows, "period": prepared.period,
                      "n_segments": len(prepared.segments),
                      "n_issues": len(prepared.issues),
                      "rates": prepared.rates.get("source")},
    }
    timing = {"fit_seconds": fit_seconds, "estimator_seconds": estimator_seconds}
    result = results[0] if len(results) == 1 else join_results(
        results, sum(r.metadata["T"] for r in results), drop_last=False)
    return IdentificationOutcome(result, samples, train, test, gp, mean, std, metrics, timing)


def _write_identify(plan: IdentifyPlan, out: Path) -> dict:
    started = time.perf_counter()
    cfg = plan.cfg
    title = cfg.experiment.name
    ident = run_identify(plan.prepared, cfg, plan.setup, plan.sampler)
    arrays = write_identification(ident, out, cfg, plan.setup.params)
    for k in ("ident_q", "ident_qd", "ident_h"):  # the truth a recording does not have
        arrays.pop(k)
    arrays["ident_y"] = ident.result.y[::10]
    arrays.pop("samples_H")
    identification_figures(ident, out, title)
    metrics = {"experiment": title, "rehabgp_version": __version__,
               "seed": cfg.experiment.seed, **ident.metrics}
    timing = {**ident.timing, "wall_seconds": time.perf_counter() - started}
    save_container(out / "data.npz", "rehabgp.identify", 1, metrics, arrays)
    write_json(out / "config.json", {**cfg.to_dict(), "recording": plan.prepared.spec.to_dict()})
    write_json(out / "recording.json", plan.prepared.report())
    write_json(out / "metrics.json", metrics)
    write_json(out / "timing.json", timing)
    return metrics
