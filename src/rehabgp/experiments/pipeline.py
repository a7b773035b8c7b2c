"""The identification algorithm (paper section 4.2) and the control comparison (section 5.3).

Configuration -> simulation with the estimator in the loop -> integrate-and-dump samples after
the Lemma-1 bound -> train/test split -> one GP per output -> metrics; then, for control, the
feedback-linearisation loop with each compensation term, the GP one through the compiled fast
predictor.
"""

from __future__ import annotations

import copy
import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from rehabgp._validation import check_real
from rehabgp.control import (
    GP_COMPENSATIONS,
    ConfidentGPCompensation,
    FeedbackLinearization,
    OnlineGPCompensation,
    make_compensation,
)
from rehabgp.control.compensation import BACKOFF_LEVEL, noise_std
from rehabgp.dynamics import PatientDynamics
from rehabgp.estimators import IdentificationSamples, IntegrateAndDump
from rehabgp.experiments.clinical import clinical_metrics
from rehabgp.experiments.config import ExperimentConfig, as_config
from rehabgp.experiments.metrics import identification_metrics, tracking_metrics, window_bias
from rehabgp.experiments.preflight import check_experiment
from rehabgp.experiments.setup import Setup
from rehabgp.gp import ConformalScale, UniversalKriging
from rehabgp.signals import MultiSine
from rehabgp.sim import Simulation, SimulationDiverged, SimulationResult, simulate

__all__ = [
    "ControlOutcome",
    "IdentificationOutcome",
    "OnlineRun",
    "build_setup",
    "confidence_trace",
    "fit_and_predict",
    "fit_summary",
    "guard_options",
    "in_phase",
    "join_results",
    "run_control",
    "run_identification",
    "run_online",
    "split_samples",
    "stack_samples",
]

def build_setup(cfg: ExperimentConfig) -> Setup:
    """Build the robot, plant, dynamics, estimator and sensor of a configuration.

    This is :func:`rehabgp.experiments.preflight.check_experiment`: a value that passes the
    schema but not the constructors or the checks across keys raises :class:`ConfigError`
    naming the file and the key.
    """
    return check_experiment(cfg)


def split_samples(n: int, test_fraction: float, kind: str, seed: int):
    """Indices ``(train, test)``: a seeded random split, or chronological ("forecast": the
    last ``test_fraction`` of the windows is the test set)."""
    n_test = max(1, round(test_fraction * n))
    if n - n_test < 2:
        raise ValueError(f"{n} samples are too few for a test fraction of {test_fraction}")
    if kind == "forecast":
        idx = np.arange(n)
    else:
        idx = np.random.default_rng(seed).permutation(n)
    train, test = np.sort(idx[: n - n_test]), np.sort(idx[n - n_test:])
    return train, test


@dataclass
class IdentificationOutcome:
    """Everything the identification produced: run, samples, split, GP, predictions, metrics."""

    result: SimulationResult
    samples: IdentificationSamples
    train: np.ndarray
    test: np.ndarray
    gp: UniversalKriging
    mean: np.ndarray
    std: np.ndarray
    metrics: dict
    #: wall-clock durations, kept apart so that ``metrics`` is the same on every run
    timing: dict = field(default_factory=dict)


def run_identification(cfg: ExperimentConfig, setup: Setup | None = None,
                       progress: bool = False) -> IdentificationOutcome:
    """Run the identification algorithm of a configuration and evaluate it on the test set.

    With ``[identification] passes = N > 1`` the excitation is tracked N times: the first pass
    without compensation, each later one compensated by a GP fitted on all earlier passes'
    samples, so that the later passes run on the excitation itself rather than offset from it
    by the uncompensated tracking error; the final GP is fitted on every pass's samples. The
    compensated passes use the guarded law of ``gp_confident``
    (:class:`ConfidentGPCompensation`): they compensate only inside the box of the earlier
    passes' samples, so a pass cannot be destabilised by the earlier GP's extrapolation. Each
    pass's tracking and the share of the designed envelope its states visited are in
    ``metrics["identification"]["passes"]``; a pass whose visited box misses the envelope, or
    that tracks the excitation with an RMS error above a tenth of the envelope, warns
    (:data:`PASS_TRACKING_LIMIT`). A divergence names its pass
    (:meth:`SimulationDiverged.in_phase`).
    """
    cfg = as_config(cfg)
    setup = build_setup(cfg) if setup is None else setup
    ident = cfg.identification
    features = ident.features
    sampler = ident.sampler()
    k1, k2 = cfg.controller.k1, cfg.controller.k2
    parts, pass_metrics = [], []
    for k in range(ident.passes):
        comp = "none"
        if parts:
            gp_pass = copy.deepcopy(setup.gp).fit(*_stack(parts)[1:3])
            comp = ConfidentGPCompensation(gp_pass, features, **guard_options(cfg))
        controller = FeedbackLinearization(k1, k2, reference=setup.excitation,
                                           compensation=comp)
        phase = {"phase": "identification", "pass": k + 1, "passes": ident.passes,
                 "compensation": controller.compensation.name}
        result = in_phase(phase, simulate, ident.T, controller=controller,
                          estimator=setup.estimator, sampler=sampler,
                          log_every=ident.log_every, progress=progress, **setup.sim_kwargs)
        bound = setup.estimator.convergence_bound(result)
        parts.append(sampler.samples(result, discard_before="bound", features=features))
        pass_metrics.append(_pass_metrics(k + 1, controller, result, parts[-1], cfg, setup))
    samples = stack_samples(parts, features)
    gp = setup.gp
    train, test, mean, std, fit_seconds = fit_and_predict(gp, samples, cfg)
    outputs = identification_metrics(samples.H[test], mean, std, samples.Y[train])
    bias = window_bias(result, sampler, setup.dynamics, discard_before=bound)
    est = setup.estimator
    metrics = {
        "identification": {
            "outputs": outputs,
            **fit_summary(gp, train, test, cfg),
            "window_bias_rms": bias,
            "excitation": setup.excitation.to_dict(),
            "passes": pass_metrics,
        },
        "estimator": {
            "convergence_time_bound": bound,
            "convergence_time_observed": _finite_or_none(
                est.observed_convergence_time(result)),
            "sample_rmse": np.sqrt(np.mean((samples.Y - samples.H) ** 2, axis=0)).tolist(),
            "raw_chatter_rms": _raw_chatter(result, bound),
            "n_samples": len(samples),
            "passes": ident.passes,
        },
        "simulation": {"n_saturated_ticks": result.n_saturated_ticks},
    }
    timing = {"fit_seconds": fit_seconds,
              "simulation_wall_seconds": result.wall_seconds}
    return IdentificationOutcome(result, samples, train, test, gp, mean, std, metrics, timing)


def fit_and_predict(gp, samples: IdentificationSamples, cfg: ExperimentConfig) -> tuple:
    """Split ``samples`` by ``[identification] split`` and ``test_fraction`` (seeded by
    ``[experiment] seed``), fit ``gp`` on the training windows and predict the test windows.

    Returns ``(train, test, mean, std, fit_seconds)``.
    """
    ident = cfg.identification
    train, test = split_samples(len(samples), ident.test_fraction, ident.split,
                                cfg.experiment.seed)
    started = time.perf_counter()
    gp.fit(samples.X[train], samples.Y[train])
    fit_seconds = time.perf_counter() - started
    mean, std = gp.predict(samples.X[test], return_std=True)
    return train, test, mean, std, fit_seconds


def fit_summary(gp, train: np.ndarray, test: np.ndarray, cfg: ExperimentConfig) -> dict:
    """The identification metrics that need no truth: sizes of the split, features and the
    fitted hyperparameters."""
    ident = cfg.identification
    return {"n_train": int(train.size), "n_test": int(test.size), "split": ident.split,
            "features": list(ident.features),
            "omega": np.asarray(gp.omega_).tolist(), "nugget": np.asarray(gp.nugget_).tolist(),
            "noise_std": noise_std(gp).tolist()}


#: a pass tracking its excitation with an RMS error above this share of the envelope's
#: q_max (or above this many rad without an envelope) warns that it missed what it was asked
PASS_TRACKING_LIMIT = 0.1


def guard_options(cfg: ExperimentConfig) -> dict:
    """The guard of ``gp_confident`` and ``gp_online`` from ``[control]`` and the loop's gains
    ``[controller]``: the keyword arguments of :class:`ConfidentGPCompensation`
    (:meth:`~rehabgp.experiments.config.ControlTable.guard`)."""
    return cfg.control.guard(cfg.controller)


def in_phase(phase: dict, fn, *args, **kwargs):
    """``fn(*args, **kwargs)``; a :class:`SimulationDiverged` it raises is re-raised named by
    ``phase`` (:meth:`SimulationDiverged.in_phase`)."""
    try:
        return fn(*args, **kwargs)
    except SimulationDiverged as exc:
        raise exc.in_phase(phase) from None


def _pass_metrics(number: int, controller, result: SimulationResult, samples,
                  cfg: ExperimentConfig, setup) -> dict:
    """One identification pass: its tracking of the excitation, the box its samples' inputs
    span against the designed envelope, and (compensated passes) the guard's activity. Warns
    when the pass tracked badly or its states missed part of the envelope."""
    q_ref = setup.excitation(result.t)[0]
    late = result.t >= cfg.control.metric_start
    rms = np.sqrt(np.mean((result.q[late] - q_ref[late]) ** 2, axis=0))
    env = cfg.identification.envelope
    out = {"pass": number, "compensation": controller.compensation.name,
           "rms_tracking_error": rms.tolist(),
           "visited_q_min": result.q.min(axis=0).tolist(),
           "visited_q_max": result.q.max(axis=0).tolist(),
           "visited_qd_max": np.abs(result.qd).max(axis=0).tolist()}
    problems = []
    limit = np.full(2, PASS_TRACKING_LIMIT)
    if env is not None:
        centre = np.asarray(env.get("centre") or (0.0, 0.0), float)
        q_max, qd_max = np.asarray(env["q_max"], float), np.asarray(env["qd_max"], float)
        limit = PASS_TRACKING_LIMIT * q_max
        # share of the envelope's box [centre - q_max, centre + q_max] x [-qd_max, qd_max]
        # that the visited box covers, per joint
        lo = np.maximum(result.q.min(axis=0), centre - q_max)
        hi = np.minimum(result.q.max(axis=0), centre + q_max)
        q_share = np.clip(hi - lo, 0.0, None) / (2 * q_max)
        qd_share = np.minimum(out["visited_qd_max"], qd_max) / qd_max
        out["envelope_share_q"], out["envelope_share_qd"] = q_share.tolist(), qd_share.tolist()
        if np.any(q_share < 0.9) or np.any(qd_share < 0.9):
            problems.append(f"its states spanned {np.round(q_share, 2).tolist()} of the "
                            f"envelope's q range and {np.round(qd_share, 2).tolist()} of its "
                            f"qd range")
    if np.any(rms > limit):
        problems.append(f"it tracked the excitation with RMS error {np.round(rms, 3).tolist()} "
                        f"rad (limit {np.round(limit, 3).tolist()})")
    out["tracked"] = not problems
    if isinstance(controller.compensation, ConfidentGPCompensation):
        ev = controller.compensation.evaluate(_inputs(result.t[::10], result.y[::10],
                                                      controller.compensation.features))
        out["guard"] = _guard_activity(ev)
    if problems:
        warnings.warn(f"identification pass {number}: {'; '.join(problems)}; the GP is only "
                      f"trusted where the samples are (the guard compensates there only)",
                      RuntimeWarning, stacklevel=3)
    return out


def _guard_activity(ev: dict) -> dict:
    """The guard's activity along a run from :meth:`ConfidentGPCompensation.evaluate`: per
    joint the share of ticks outside the identified box, the share backed off (weight below
    :data:`BACKOFF_LEVEL`) and the mean weight."""
    return {"outside_fraction": np.mean(ev["dist"] > 0.0, axis=0).tolist(),
            "backoff_fraction": np.mean(ev["weight"] < BACKOFF_LEVEL, axis=0).tolist(),
            "weight_mean": ev["weight"].mean(axis=0).tolist()}


def stack_samples(parts: list, features) -> IdentificationSamples:
    """One :class:`IdentificationSamples` of several runs' (passes', segments') samples."""
    return IdentificationSamples(*_stack(parts), features=tuple(features))


def sampler_from_config(cfg: ExperimentConfig) -> IntegrateAndDump:
    """The integrate-and-dump sampler of ``[identification]``."""
    return cfg.identification.sampler()


def _stack(parts: list) -> tuple:
    """``(t, X, Y, H)`` of several passes' samples, one after the other."""
    return tuple(np.concatenate([getattr(p, k) for p in parts])
                 for k in ("t", "X", "Y", "H"))


def _finite_or_none(x: float):
    return float(x) if np.isfinite(x) else None


def _raw_chatter(result: SimulationResult, after: float) -> list[float]:
    late = result.t >= after
    return np.sqrt(np.mean((result.h_hat[late] - result.h_true[late]) ** 2, axis=0)).tolist()


@dataclass
class ControlOutcome:
    """Closed-loop runs for each exercise and compensation, and their metrics."""

    #: the first exercise's runs by compensation
    results: dict
    #: the first exercise's reference
    reference: MultiSine
    metrics: dict
    #: every run: exercise name -> compensation -> SimulationResult
    exercise_results: dict = field(default_factory=dict)
    #: exercise name -> reference
    exercises: dict = field(default_factory=dict)
    #: exercise name -> compensation -> (t, weight (n, 2), std (n, 2), q (n, 2), outside
    #: (n, 2)) along the GP runs (:func:`confidence_trace`)
    traces: dict = field(default_factory=dict)
    #: ``(features, lo, hi)``: the identified GP's training box (the guard's envelope)
    envelope: tuple | None = None


def _inputs(t, y, features) -> np.ndarray:
    """GP inputs (n, d) from times and measured states, columns named by ``features``."""
    cols = {"t": t, **{f: y[:, i] for i, f in enumerate(("q1", "q2", "qd1", "qd2"))}}
    return np.column_stack([cols[f] for f in features])


def confidence_trace(comp, result: SimulationResult, every: int = 10):
    """``(t, w, std, q, outside)`` along a run: the weight a GP compensation applied (the
    share ``c / mean`` of the guarded law; 1 for the plain "gp" compensation), the GP's latent
    std, the measured q and whether the input was outside the guard's box (per joint: its
    envelope distance > 0), recomputed at every ``every``-th logged tick from the measured
    state."""
    t, y = result.t[::every], result.y[::every]
    X = _inputs(t, y, comp.features)
    if isinstance(comp, ConfidentGPCompensation):
        ev = comp.evaluate(X)
        w, std, outside = ev["weight"], ev["std"], ev["dist"] > 0.0
    else:
        _, std = comp.gp.predict(X, return_std=True)
        w, outside = np.ones_like(std), np.zeros(std.shape, bool)
    return t, w, std, y[:, :2], outside


@dataclass
class OnlineRun:
    """A "gp_online" run: the joined result, the final model and what was learned."""

    result: SimulationResult
    gp: UniversalKriging
    trace: tuple  #: as :func:`confidence_trace`, each segment with its model
    n_admitted: int
    n_offered: int
    #: per output, share of the samples of windows starting after ``coverage_start`` inside the
    #: 95 % interval (noise included) of the model the segment ran with, before it learned
    #: them: the calibration of the std the controller acted on (NaN without such samples)
    coverage95_prequential: list = field(default_factory=list)
    #: the same with the std calibrated online (:class:`ConformalScale`)
    coverage95_calibrated: list = field(default_factory=list)
    #: the calibration's final factor on the std, per output
    std_scale: list = field(default_factory=list)


def run_online(T: float, controller: FeedbackLinearization, estimator, sampler: IntegrateAndDump,
               sim_kwargs: dict, features, coverage_start: float = 0.0,
               calibration_rate: float = 1.0) -> OnlineRun:
    """Run an exercise while the GP learns from it, in segments of ``comp.segment`` s.

    ``controller.compensation`` is an :class:`OnlineGPCompensation`. Each segment is simulated
    from the previous one's end state (joint state, time and the estimator's state ``xi``)
    with the current model; its integrate-and-dump samples that the model finds unsure or
    wrong (:meth:`OnlineGPCompensation.admit`) are added with ``UniversalKriging.update``
    (fixed hyperparameters, at most ``max_samples`` kept, oldest dropped first), and the
    compensation is rebuilt on the updated model for the next segment. Refits, if asked, happen
    between segments. The model is a copy: the caller's controller, compensation, estimator
    and GP are not changed. Before a segment's samples are learned, those
    of windows starting at or after ``coverage_start`` are scored against the model the segment
    ran with (:attr:`OnlineRun.coverage95_prequential`), and against its std calibrated online
    at ``calibration_rate`` (:class:`ConformalScale`; every sample moves the scale). The
    calibration is measured, not acted on: the weights use the model's own std.

    Implementation: one :class:`rehabgp.Simulation` of ``T`` advanced a segment at a time
    (:meth:`~rehabgp.Simulation.advance`), its compensation swapped for one on the updated
    model between segments (:meth:`~rehabgp.Simulation.replace`; the compensation's state,
    whose size follows the model's, starts afresh). The run is continuous: one sensor-noise
    stream (``seed``), every other component's state carried over. A window whose target
    needs the next window's first tick (``target = "corrected"``) is offered with the next
    segment's samples.
    """
    comp = controller.compensation
    if not isinstance(comp, OnlineGPCompensation):
        raise TypeError(f"controller.compensation must be an OnlineGPCompensation, got "
                        f"{type(comp).__name__}")
    T = check_real("T", T, low=0.0, low_inclusive=False)
    n_seg = round(T / comp.segment)
    if n_seg < 1 or abs(n_seg * comp.segment - T) > 1e-9 * T:
        raise ValueError(f"T = {T} s must be a whole number (>= 1) of the compensation's "
                         f"segments of {comp.segment} s")
    phase = {"phase": "control", "compensation": comp.name}
    gp = copy.deepcopy(comp.gp)
    seg_comp = comp.with_gp(gp)
    ctrl = FeedbackLinearization(controller.k1, controller.k2, controller.reference,
                                 compensation=seg_comp)
    sim = in_phase(phase, Simulation, T, controller=ctrl, estimator=estimator, sampler=sampler,
                   log_every=1, **sim_kwargs)
    dtc = sim.control_dt
    traces, covered = [], []
    n_admitted = n_offered = 0
    offered_until = -math.inf  # mid-time of the last sample offered
    cal = ConformalScale(2, 0.95, calibration_rate)
    for i in range(n_seg):
        first = sim.ticks_done
        sim.advance(comp.segment)  # stops early, without raising, on a divergence
        # at the end (or after a divergence, raised as simulate raises it) run() finishes
        result = in_phase(phase, sim.run) if sim.done else sim.result()
        segment = SimulationResult(result.log[first:sim.ticks_done], None, result.metadata)
        traces.append(confidence_trace(seg_comp, segment))
        data = sampler.samples(result, discard_before="bound", features=features)
        new = data.t > offered_until
        data = IdentificationSamples(data.t[new], data.X[new], data.Y[new], data.H[new],
                                     data.features)
        if len(data):
            offered_until = float(data.t[-1])
        covered.append(_score(gp, data, sampler.starts_after(data.t, dtc, coverage_start),
                              cal))
        keep = seg_comp.admit(data.X, data.Y)
        n_offered += len(data)
        n_admitted += int(keep.sum())
        if keep.any():
            gp.update(data.X[keep], data.Y[keep], max_samples=comp.max_samples)
        if comp.refit_every and (i + 1) % comp.refit_every == 0 and i + 1 < n_seg:
            gp.refit()
        if i + 1 < n_seg:
            seg_comp = comp.with_gp(gp)
            sim.replace("compensation", seg_comp)
    result.metadata["segments"] = n_seg
    trace = tuple(np.concatenate([tr[k] for tr in traces]) for k in range(len(traces[0])))
    hits = np.concatenate(covered)
    coverage = hits.mean(axis=0).tolist() if hits.size else [float("nan")] * 2
    return OnlineRun(result, gp, trace, n_admitted, n_offered, coverage, cal.coverage(),
                     cal.scale_.tolist())


def join_results(parts: list, T: float, drop_last: bool = True) -> SimulationResult:
    """One result from consecutive segments of total duration ``T``; ``drop_last`` drops each
    segment's last logged tick (in :func:`run_online` it is the next segment's first)."""
    log = np.concatenate([r.log[:-1] if drop_last else r.log for r in parts])
    samples = np.concatenate([r.samples for r in parts])
    first = parts[0]
    metadata = {**first.metadata, "T": T, "wall_seconds": sum(r.wall_seconds for r in parts),
        "n_saturated_ticks": sum(r.n_saturated_ticks for r in parts), "segments": len(parts)}
    return SimulationResult(log, samples, metadata)


def run_control(cfg: ExperimentConfig, gp: UniversalKriging | None, setup: Setup | None = None,
                progress: bool = False) -> ControlOutcome:
    """Track each exercise with feedback linearisation under each configured compensation.

    The estimator runs in every case (so that h_hat is logged) and, when the configuration
    identifies, so does its integrate-and-dump sampler: the unseen exercises' samples give the
    coverage of the identified GP.
    """
    cfg = as_config(cfg)
    setup = build_setup(cfg) if setup is None else setup
    ctl, c = cfg.control, cfg.controller
    features = cfg.identification.features
    sampler = cfg.identification.sampler() if gp is not None else None
    guard = ctl.guard(c)
    options = {"gp_confident": guard}
    supervisor = setup.sim_kwargs.get("supervisor")
    if getattr(supervisor, "std_max", None) is not None:
        # a supervisor that stops on an unsure GP needs the plain GP's std at every tick
        options["gp"] = {"with_std": True}
    clinical = {}
    runs, traces, per_exercise = {}, {}, {}
    for ex_name, reference in setup.exercises.items():
        runs[ex_name], traces[ex_name] = {}, {}
        m_ex = per_exercise[ex_name] = {"reference": reference.to_dict()}
        for comp in ctl.compensations:
            if comp == "gp_online":  # its settings, checks and construction: config.py
                compensation = ctl.online.compensation(gp, features, guard)
            else:
                compensation = make_compensation(
                    comp, gp if comp in GP_COMPENSATIONS else None, features,
                    **options.get(comp, ctl.options(comp)))
            controller = FeedbackLinearization(c.k1, c.k2, reference=reference,
                                               compensation=compensation)
            phase = {"phase": "control", "exercise": ex_name, "compensation": comp}
            if comp == "gp_online":
                run = in_phase(phase, run_online, ctl.T, controller, setup.estimator,
                               sampler, setup.sim_kwargs, features,
                               coverage_start=ctl.metric_start,
                               calibration_rate=ctl.calibration_rate)
                res, traces[ex_name][comp] = run.result, run.trace
                m_ex.setdefault("online", {})[comp] = {
                    "n_admitted": run.n_admitted, "n_offered": run.n_offered,
                    "n_samples_final": int(run.gp.X_train_.shape[0]),
                    "coverage95_prequential": run.coverage95_prequential,
                    "coverage95_calibrated": run.coverage95_calibrated,
                    "std_scale": run.std_scale}
            else:
                res = in_phase(phase, simulate, ctl.T, controller=controller,
                               estimator=setup.estimator, sampler=sampler, progress=progress,
                               **setup.sim_kwargs)
                if comp in GP_COMPENSATIONS:
                    traces[ex_name][comp] = confidence_trace(compensation, res)
            runs[ex_name][comp] = res
            _exercise_metrics(m_ex, comp, res, reference, ctl, traces[ex_name].get(comp))
            if isinstance(setup.dynamics, PatientDynamics) and ex_name == next(
                    iter(setup.exercises)):
                clinical[comp] = clinical_metrics(res, reference(res.t)[0], setup.true_params,
                                                  ctl.metric_start,
                                                  safety=supervisor is not None)
        if gp is not None:
            for comp, res in runs[ex_name].items():
                cov = _coverage(gp, sampler, res, features, ctl.metric_start,
                                ctl.calibration_rate)
                for key, value in zip(("coverage95", "coverage95_calibrated", "std_scale"),
                                      cov):
                    m_ex.setdefault(key, {})[comp] = value
    first = next(iter(setup.exercises))
    keys = ("rms_error", "max_abs_torque", "torque_roughness")
    metrics = {"control": {**{k: per_exercise[first][k] for k in keys},
                           "metric_start": ctl.metric_start, "exercises": per_exercise}}
    if clinical:
        metrics["clinical"] = clinical
    envelope = None
    if gp is not None:
        X = np.asarray(gp.X_train_, float)
        envelope = (tuple(features), X.min(axis=0), X.max(axis=0))
    return ControlOutcome(runs[first], setup.exercises[first], metrics, runs,
                          dict(setup.exercises), traces, envelope)


def _exercise_metrics(m_ex: dict, comp: str, res: SimulationResult, reference: MultiSine,
                      ctl, trace) -> None:
    """Add one run's tracking metrics (whole run after metric_start and its last half), and
    its GP's confidence along the run, to the exercise's metrics."""
    q_ref = reference(res.t)[0]
    m = tracking_metrics(res.t, res.q, q_ref, res.tau, ctl.metric_start)
    late = tracking_metrics(res.t, res.q, q_ref, res.tau, res.t[0] + 0.5 * ctl.T)
    for key, value in (*m.items(), ("rms_error_last_half", late["rms_error"])):
        m_ex.setdefault(key, {})[comp] = value
    if trace is not None:
        _, w, std, _, outside = trace
        m_ex.setdefault("gp_std_mean", {})[comp] = std.mean(axis=0).tolist()
        if comp != "gp":  # the plain GP compensation never backs off
            act = _guard_activity({"weight": w, "dist": outside.astype(float)})
            for key, value in act.items():
                m_ex.setdefault(key, {})[comp] = value


def _coverage(gp, sampler: IntegrateAndDump, res: SimulationResult, features, start: float,
              rate: float) -> tuple[list, list, list]:
    """How the identified GP's 95 % interval for a new sample (noise included) covers a run's
    samples of windows starting after ``start``: observable on a real robot, no true h needed.

    Returns ``(coverage, calibrated, scale)``: the share inside the GP's own interval; the
    share inside it calibrated online at ``rate`` (:class:`ConformalScale` over the run's
    samples in time order, each scored before it moves the scale; the windows before
    ``start`` only move it), and the calibration's final factor on the std.
    """
    data = sampler.samples(res, discard_before="bound", features=features)
    scored = sampler.starts_after(data.t, res.control_dt, start)
    if not scored.any():
        return [float("nan")] * 2, [float("nan")] * 2, [1.0, 1.0]
    cal = ConformalScale(2, 0.95, rate)
    coverage = _score(gp, data, scored, cal).mean(axis=0).tolist()
    return coverage, cal.coverage(), cal.scale_.tolist()


def _score(gp, data: IdentificationSamples, scored: np.ndarray, cal: ConformalScale):
    """Score the samples ``data`` against ``gp``'s interval for a new sample (noise included):
    returns the mask (scored samples, 2) of those inside the GP's own interval, and lets
    ``cal`` score them against its calibrated one (every sample moves its scale)."""
    mean, sd = gp.predict(data.X, return_std=True, include_noise=True)
    cal.update(data.Y, mean, sd, score=scored)
    return (np.abs(data.Y - mean) <= cal.z * sd)[scored]
