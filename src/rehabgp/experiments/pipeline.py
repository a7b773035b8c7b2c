"""The identification algorithm (paper section 4.2) and the control comparison (section 5.3).

Configuration -> simulation with the estimator in the loop -> integrate-and-dump samples after
the Lemma-1 bound -> train/test split -> one GP per output -> metrics; then, for control, the
feedback-linearisation loop with each compensation term, the GP one through the compiled fast
predictor.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from rehabgp.control import FeedbackLinearization
from rehabgp.estimators import IdentificationSamples, IntegrateAndDump
from rehabgp.experiments.metrics import identification_metrics, tracking_metrics
from rehabgp.gp import UniversalKriging
from rehabgp.robot import RobotParams
from rehabgp.signals import MultiSine
from rehabgp.sim import Sensor, SimulationResult, simulate
from rehabgp.sim.components import Estimator

__all__ = [
    "ControlOutcome",
    "IdentificationOutcome",
    "build_setup",
    "run_control",
    "run_identification",
    "split_samples",
]

#: excitation "multisine": a richer reference than eq. 37 (two incommensurate tones per joint)
MULTISINE_EXCITATION = MultiSine(amplitude=[[0.1, 0.05], [0.1, 0.05]],
                                 omega=[[2.0, 3.7], [2.0, 5.3]])


@dataclass
class Setup:
    """Objects built from a configuration (what ``simulate`` needs besides T and the controller)."""

    params: RobotParams
    true_params: RobotParams
    plant: object
    dynamics: object
    estimator: Estimator
    sensor: Sensor
    reference: MultiSine
    sim_kwargs: dict = field(default_factory=dict)


def build_setup(cfg: dict) -> Setup:
    """Build the robot, plant, dynamics, estimator and sensor of a validated configuration.

    This is :func:`rehabgp.experiments.preflight.check_experiment`: a value that passes the
    schema but not the constructors or the checks across keys raises :class:`ConfigError`
    naming the file and the key.
    """
    from rehabgp.experiments.preflight import check_experiment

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


def run_identification(cfg: dict, setup: Setup | None = None,
                       progress: bool = False) -> IdentificationOutcome:
    """Run the identification algorithm of a configuration and evaluate it on the test set."""
    setup = build_setup(cfg) if setup is None else setup
    ident = cfg["identification"]
    reference = MULTISINE_EXCITATION if ident["excitation"] == "multisine" else setup.reference
    controller = FeedbackLinearization(cfg["controller"]["k1"], cfg["controller"]["k2"],
                                       reference=reference, compensation="none")
    sampler = IntegrateAndDump(ident["sample_rate"])
    result = simulate(ident["T"], controller=controller, estimator=setup.estimator,
                      sampler=sampler, log_every=ident["log_every"], progress=progress,
                      **setup.sim_kwargs)
    bound = setup.estimator.convergence_bound(result)
    samples = sampler.samples(result, discard_before="bound", features=ident["features"])
    train, test = split_samples(len(samples), ident["test_fraction"], ident["split"],
                                cfg["experiment"]["seed"])
    g = cfg["gp"]
    gp = UniversalKriging(trend=g["trend"], nugget=g["nugget"], n_restarts=g["n_restarts"],
                          normalize=g["normalize"],
                          theta_bounds=None if g["theta_bounds"] is None
                          else tuple(g["theta_bounds"]),
                          random_state=cfg["experiment"]["seed"])
    started = time.perf_counter()
    gp.fit(samples.X[train], samples.Y[train])
    fit_seconds = time.perf_counter() - started
    mean, std = gp.predict(samples.X[test], return_std=True)
    outputs = identification_metrics(samples.H[test], mean, std, samples.Y[train])
    est = setup.estimator
    metrics = {
        "identification": {
            "outputs": outputs,
            "n_train": int(train.size), "n_test": int(test.size),
            "split": ident["split"],
            "features": list(ident["features"]),
            "theta": np.asarray(gp.theta_).tolist(), "nugget": np.asarray(gp.nugget_).tolist(),
        },
        "estimator": {
            "convergence_time_bound": bound,
            "convergence_time_observed": _finite_or_none(
                est.observed_convergence_time(result)),
            "sample_rmse": np.sqrt(np.mean((samples.Y - samples.H) ** 2, axis=0)).tolist(),
            "raw_chatter_rms": _raw_chatter(result, bound),
            "n_samples": len(samples),
        },
        "simulation": {"n_saturated_ticks": result.n_saturated_ticks},
    }
    timing = {"fit_seconds": fit_seconds,
              "simulation_wall_seconds": result.wall_seconds}
    return IdentificationOutcome(result, samples, train, test, gp, mean, std, metrics, timing)


def _finite_or_none(x: float):
    return float(x) if np.isfinite(x) else None


def _raw_chatter(result: SimulationResult, after: float) -> list[float]:
    late = result.t >= after
    return np.sqrt(np.mean((result.h_hat[late] - result.h[late]) ** 2, axis=0)).tolist()


@dataclass
class ControlOutcome:
    """Closed-loop runs for each compensation and their tracking metrics."""

    results: dict
    reference: MultiSine
    metrics: dict


def run_control(cfg: dict, gp: UniversalKriging | None, setup: Setup | None = None,
                progress: bool = False) -> ControlOutcome:
    """Track the reference with feedback linearisation under each configured compensation."""
    setup = build_setup(cfg) if setup is None else setup
    ctl = cfg["control"]
    c = cfg["controller"]
    results, per = {}, {"rms_error": {}, "max_abs_torque": {}, "torque_roughness": {}}
    for comp in ctl["compensations"]:
        controller = FeedbackLinearization(
            c["k1"], c["k2"], reference=setup.reference, compensation=comp,
            gp=gp if comp == "gp" else None, gp_features=cfg["identification"]["features"])
        # the estimator runs in every case, so that h_hat is logged for comparison
        res = simulate(ctl["T"], controller=controller, estimator=setup.estimator,
                       progress=progress, **setup.sim_kwargs)
        q_ref = setup.reference(res.t)[0]
        m = tracking_metrics(res.t, res.q, q_ref, res.tau, ctl["metric_start"])
        for key in per:
            per[key][comp] = m[key]
        results[comp] = res
    metrics = {"control": {**per, "metric_start": ctl["metric_start"]}}
    return ControlOutcome(results, setup.reference, metrics)
