"""Run an estimator offline on a recorded segment and package it like a simulation's result.

:func:`estimate` feeds the measured states and torques, tick by tick at the estimator's
period, into the estimator component's own compiled kernels (the driver of
:mod:`rehabgp.recordings.replay_template`, specialised and cached like the simulation loop).
:func:`segment_result` wraps the outcome in a :class:`~rehabgp.sim.result.SimulationResult`
whose true-state and true-h columns are NaN (a recording has no truth), with the
integrate-and-dump samples of every tick, so that the identification pipeline
(:meth:`IntegrateAndDump.samples`, the Lemma-1 bound, the figures) takes it as it takes a run.
"""

from __future__ import annotations

import time

import numpy as np

from rehabgp._version import __version__
from rehabgp.core import layout as L
from rehabgp.core.components import Estimator, LoopContext, fresh_state
from rehabgp.core.compose import compose_loop
from rehabgp.estimators.sampling import IntegrateAndDump, integrate_and_dump
from rehabgp.recordings import replay_template
from rehabgp.recordings.clean import Segment
from rehabgp.robot.params import RobotParams
from rehabgp.sim.result import SimulationResult

__all__ = ["estimate", "segment_result"]


def estimate(estimator: Estimator, params: RobotParams, t, y, tau, period: float) -> np.ndarray:
    """The estimator's ``[h_hat1, h_hat2, aux1, aux2]`` at each tick of a recording.

    Parameters
    ----------
    estimator : Estimator
        Any estimator component; its state starts from ``initial_state`` with the first
        measured state as the initial state (the FTE's ``xi0`` is then the first measured rate).
    params : RobotParams
        Nominal model the estimator uses.
    t : ndarray, shape (n,)
        Tick times, s, uniform with step ``period``.
    y : ndarray, shape (n, 4)
        Measured ``[q1, q2, qd1, qd2]``.
    tau : ndarray, shape (n, 2)
        Torque of each tick, held over the period, N m.
    period : float
        Estimator period, s (checked by ``estimator.check_discretisation``).
    """
    if not isinstance(estimator, Estimator):
        raise TypeError(f"estimator must be an Estimator, got {type(estimator).__name__}")
    t = np.ascontiguousarray(t, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    tau = np.ascontiguousarray(tau, dtype=np.float64)
    n = t.shape[0]
    if t.ndim != 1 or y.shape != (n, 4) or tau.shape != (n, 2) or n < 1:
        raise ValueError(f"t, y and tau must have shapes (n,), (n, 4) and (n, 2) with n >= 1, "
                         f"got {t.shape}, {y.shape} and {tau.shape}")
    estimator.check_discretisation(period)
    ctx = LoopContext(params, params, period, period, float(t[0]), y[0].copy())
    p = estimator.params(ctx)
    s = fresh_state(estimator.initial_state(ctx))
    mod = compose_loop({"estimator": estimator}, template=replay_template)
    out = np.empty((n, 4))
    mod.run_estimator(t, y, tau, params.packed(), p, s, float(period), out)
    return out


def segment_result(segment: Segment, estimator: Estimator, params: RobotParams,
                   sampler: IntegrateAndDump, period: float, log_every: int = 1,
                   source: dict | None = None) -> SimulationResult:
    """A :class:`SimulationResult` of the estimator run on ``segment``.

    The log holds every ``log_every``-th tick (the first included); the samples average every
    tick in windows of ``sampler.window_ticks(period)`` ticks from the segment's start, a
    trailing incomplete window dropped, as the simulation loop does.
    """
    started = time.perf_counter()
    out = estimate(estimator, params, segment.t, segment.y, segment.tau, period)
    n = segment.t.size
    idx = np.arange(0, n, log_every)
    log = np.zeros((idx.size, L.LOG_SIZE))
    log[:, L.L_T] = segment.t[idx]
    log[:, L.L_X:L.L_X + 4] = np.nan  # the true state is unknown
    log[:, L.L_Y:L.L_Y + 4] = segment.y[idx]
    log[:, L.L_TAU:L.L_TAU + 2] = segment.tau[idx]
    log[:, L.L_TAU_CMD:L.L_TAU_CMD + 2] = segment.tau_cmd[idx]
    log[:, L.L_H:L.L_H + 2] = np.nan  # so is h
    log[:, L.L_HTRUE:L.L_HTRUE + 2] = np.nan
    log[:, L.L_HHAT:L.L_HHAT + 4] = out[idx]
    every = sampler.window_ticks(period)
    # the sample columns of the simulation loop (core/layout.py): window means, except the
    # estimator's diagnostic output (aux) taken at each window's first tick
    ticks = np.column_stack([segment.t, segment.y, out[:, :2], np.full((n, 2), np.nan),
                             out[:, 2:], np.full((n, 2), np.nan)])
    samples = integrate_and_dump(ticks, every)
    samples[:, L.SAMPLE_AUX] = out[:samples.shape[0] * every:every, 2:]
    metadata = {
        "rehabgp_version": __version__, "T": segment.duration + period, "dt": period,
        "control_dt": period, "t0": float(segment.t[0]), "n_ticks": n,
        "log_every": log_every, "params": params.to_dict(), "estimator": estimator.to_dict(),
        "sampler": sampler.to_dict(), "sensor": {}, "status": "ok", "loop": "replay",
        "source": {**(source or {}), "rows": list(segment.rows),
                   "resampled": segment.resampled},
        "wall_seconds": time.perf_counter() - started, "n_saturated_ticks": 0,
    }
    return SimulationResult(log, samples, metadata)
