"""Evaluation metrics of identification and tracking."""

from __future__ import annotations

import numpy as np

from rehabgp._validation import as_array

__all__ = ["identification_metrics", "sample_metrics", "tracking_metrics", "window_bias"]


def identification_metrics(y_true, mean, std, y_train) -> list[dict]:
    """Per-output accuracy and calibration of a probabilistic prediction on a test set.

    Parameters
    ----------
    y_true : array_like, shape (n, m)
        True values (the window-averaged true h on the test windows), rad/s^2.
    mean, std : array_like, shape (n, m)
        Predictive mean and standard deviation of the latent function.
    y_train : array_like, shape (k, m)
        Training targets; the trivial model N(mean, var) of MSLL is fitted on them.

    Returns
    -------
    list of dict
        For each output: ``rmse``; ``nrmse`` (RMSE over the range of ``y_true``); ``r2``;
        ``coverage95`` (fraction of ``y_true`` inside mean +- 1.96 std); ``msll`` (mean
        standardised log loss: the Gaussian negative log predictive density minus that of the
        trivial model, Rasmussen & Williams eq. 2.34; negative is better than trivial).
    """
    y = as_array("y_true", y_true, ndim=2)
    mu = as_array("mean", mean, shape=y.shape)
    sd = as_array("std", std, shape=y.shape)
    ytr = as_array("y_train", y_train, shape=(None, y.shape[1]))
    out = []
    for j in range(y.shape[1]):
        err = y[:, j] - mu[:, j]
        rmse = float(np.sqrt(np.mean(err**2)))
        span = float(np.ptp(y[:, j]))
        ss_tot = float(np.sum((y[:, j] - y[:, j].mean()) ** 2))
        var = np.maximum(sd[:, j] ** 2, 1e-300)
        nlpd = 0.5 * np.log(2 * np.pi * var) + err**2 / (2 * var)
        m0, v0 = ytr[:, j].mean(), max(ytr[:, j].var(), 1e-300)
        nlpd0 = 0.5 * np.log(2 * np.pi * v0) + (y[:, j] - m0) ** 2 / (2 * v0)
        out.append({
            "rmse": rmse,
            "nrmse": rmse / span if span > 0 else float("nan"),
            "r2": 1.0 - float(np.sum(err**2)) / ss_tot if ss_tot > 0 else float("nan"),
            "coverage95": float(np.mean(np.abs(err) <= 1.96 * sd[:, j])),
            "msll": float(np.mean(nlpd - nlpd0)),
        })
    return out


def sample_metrics(y_samples, mean, std_noisy) -> list[dict]:
    """Per-output agreement of a GP with held-out estimator samples, without any truth.

    What a recording allows: the samples are the estimator's window averages (h plus the
    estimator's window error), so these measure fit and calibration against that noisy target,
    not against h.

    Parameters
    ----------
    y_samples : array_like, shape (n, m)
        Held-out samples (the test windows' estimator averages), rad/s^2.
    mean, std_noisy : array_like, shape (n, m)
        Predictive mean and standard deviation of a new sample (noise included).

    Returns
    -------
    list of dict
        For each output: ``sample_rmse`` (RMS of sample minus mean) and
        ``sample_coverage95`` (fraction of samples inside mean +- 1.96 std).
    """
    y = as_array("y_samples", y_samples, ndim=2)
    mu = as_array("mean", mean, shape=y.shape)
    sd = as_array("std_noisy", std_noisy, shape=y.shape)
    err = y - mu
    return [{"sample_rmse": float(np.sqrt(np.mean(err[:, j] ** 2))),
             "sample_coverage95": float(np.mean(np.abs(err[:, j]) <= 1.96 * sd[:, j]))}
            for j in range(y.shape[1])]


def tracking_metrics(t, q, q_ref, tau, start: float) -> dict:
    """RMS tracking error after ``start``, peak torque and torque roughness, per joint.

    Roughness is the RMS of the torque's change from one logged control step to the next
    (N m per step), over the same interval.
    """
    t = as_array("t", t, ndim=1)
    q = as_array("q", q, shape=(t.size, None))
    q_ref = as_array("q_ref", q_ref, shape=q.shape)
    tau = as_array("tau", tau, shape=(t.size, None))
    late = t >= start
    if late.sum() < 2:
        raise ValueError(f"start = {start} s leaves fewer than 2 samples of a {t[-1]:.3g} s run")
    e = q[late] - q_ref[late]
    tau = tau[late]
    return {
        "rms_error": np.sqrt(np.mean(e**2, axis=0)).tolist(),
        "max_abs_torque": np.abs(tau).max(axis=0).tolist(),
        "torque_roughness": np.sqrt(np.mean(np.diff(tau, axis=0) ** 2, axis=0)).tolist(),
    }


def window_bias(result, sampler, h, discard_before: float | None = None) -> list[float] | None:
    """RMS over the windows of ``mean_window(h) - h(mean_window(t, q, qd))``, per output.

    The GP is trained on window averages of the estimator output (whose local mean is h) at
    window averages of the measured state; for a nonlinear h the two averages do not commute.
    This is that bias, measured with the true ``h(t, q, qd)`` on a run's windows (noise-free
    sensing: the sampler averages the measured state). For a smooth h it falls like the square
    of the window length.

    Parameters
    ----------
    result : SimulationResult
        A run with ``sampler`` and an estimator.
    sampler : IntegrateAndDump
    h : callable
        ``h(t, q, qd) -> (2,)``, the dynamics that ran (a scenario or a user function).
    discard_before : float, optional
        Drop windows that start before this time, s.

    Returns
    -------
    list of float, or None
        None for dynamics with memory (``h.has_memory``: fatigue, a delayed reflex), whose
        h at the window's mean state depends on the run's past and cannot be evaluated from
        ``(t, q, qd)``: the bias is then not measurable this way.
    """
    if getattr(h, "has_memory", False):
        return None
    data = sampler.samples(result, discard_before=discard_before,
                           features=("t", "q1", "q2", "qd1", "qd2"), truth="h")
    if len(data) == 0:
        raise ValueError("the run has no sample windows after discard_before")
    at = np.array([np.asarray(h(x[0], x[1:3], x[3:5]), float) for x in data.X])
    return np.sqrt(np.mean((data.H - at) ** 2, axis=0)).tolist()
