"""Diagnostics of a finite-time-estimator run, from what the robot's computer has.

The questions a user of a run has to ask before trusting the estimator's output: when did psi
converge (:func:`observed_convergence_time`, against the Lemma-1 bound
:meth:`FiniteTimeEstimator.convergence_time_bound`), how far does the discretised estimator
chatter (:func:`run_chatter_band`), and does the run satisfy the sliding condition
``nu > ||h||_1`` on which the guarantee rests (:func:`check_sliding_condition`). None of them
looks at the true h: they use only the measured state, the nominal model and the estimator
output. :meth:`FiniteTimeEstimator.diagnose` runs the sliding-condition check after every
simulation.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from numba import njit

from rehabgp._validation import check_real
from rehabgp.core.components import Estimator
from rehabgp.estimators.sampling import moving_average
from rehabgp.robot import kernels as K

__all__ = [
    "LOCAL_MEAN_WINDOW",
    "SlidingConditionWarning",
    "check_sliding_condition",
    "nominal_drift",
    "observed_convergence_time",
    "run_chatter_band",
]

#: default length in s of the local mean of h_hat used to estimate h from a run (see
#: :func:`check_sliding_condition`)
LOCAL_MEAN_WINDOW = 0.2

#: number of noise standard deviations taken as the bound on one noise sample
NOISE_SIGMAS = 4.0


class SlidingConditionWarning(RuntimeWarning):
    """The run does not satisfy ``nu > ||h||_1`` or psi did not converge: no guarantee."""


@njit(cache=True)
def _drift_rows(mv, y):
    out = np.empty((y.shape[0], 2))
    for k in range(y.shape[0]):
        out[k, 0], out[k, 1] = K.drift(mv, y[k, 0], y[k, 1], y[k, 2], y[k, 3])
    return out


def nominal_drift(result) -> np.ndarray:
    """Nominal drift ``p = M^-1 (-C qd - Q)`` along the *measured* state of a run, shape (n, 2).

    This is the ``p`` the estimator used at each logged tick (the nominal model
    ``result.nominal_params``), in rad/s^2.
    """
    mv = result.nominal_params.packed()
    return _drift_rows(mv, np.ascontiguousarray(result.y))


def require_estimator(result) -> None:
    """Raise unless ``result`` is a run with an estimator and at least one logged tick."""
    if not isinstance(getattr(result, "metadata", None), dict) or result.estimator is None:
        raise ValueError("result has no estimator output: run simulate(..., estimator=...)")
    if len(result) == 0:
        raise ValueError("result has no logged ticks")


def _noise_bound(result) -> float:
    """Bound on one sample of the velocity measurement error: 4 sigma plus half a step."""
    sensor = result.sensor_info
    std = np.asarray(sensor.get("noise_qd", (0.0, 0.0)), dtype=float)
    res = np.asarray(sensor.get("resolution_qd", (0.0, 0.0)), dtype=float)
    return float(np.max(NOISE_SIGMAS * std + 0.5 * res))


def run_chatter_band(est, result, window: float = LOCAL_MEAN_WINDOW) -> float:
    """The :meth:`FiniteTimeEstimator.chatter_band` of a run of ``est``, from what the robot's
    computer knows.

    ``p_max`` is the largest |p_i| of the nominal model along the logged *measured* state;
    ``h_max`` the largest |local mean of h_hat_i| over ``window`` s after the Lemma-1
    bound (``nu`` when there is no such mean, a valid bound under the sliding condition;
    see :func:`check_sliding_condition`); ``noise`` is 4 standard deviations plus half a
    quantisation step of the velocity sensor. The true h is not used.
    """
    require_estimator(result)
    p_max = float(np.max(np.abs(nominal_drift(result))))
    hbar = _local_mean(result, est.convergence_bound(result), window)
    h_max = float(np.max(np.abs(hbar))) if hbar.shape[0] else est.nu
    return est.chatter_band(result.control_dt, p_max, h_max, _noise_bound(result))


def observed_convergence_time(est, result, band: float | None = None) -> float:
    """Time from the start of the run after which ``max_i |psi_i|`` stays inside the band.

    Parameters
    ----------
    result : SimulationResult
        A run of this estimator (psi logged; with ``log_every > 1`` only logged ticks
        are seen).
    band : float, optional
        Band half-width in rad/s; :func:`run_chatter_band` by default.

    Returns
    -------
    float
        ``t_k - t_0`` for the first logged tick ``k`` from which every logged ``|psi_i|`` is
        ``<= band`` (0 if that holds from the start), directly comparable with
        :meth:`convergence_time_bound`; ``inf`` if psi is outside the band at the last
        logged tick (never converged, or left the band again).
    """
    require_estimator(result)
    band = run_chatter_band(est, result) if band is None else check_real(
        "band", band, low=0.0, allow_inf=True)
    outside = np.flatnonzero(np.max(np.abs(result.psi), axis=1) > band)
    t = result.t
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    if last == t.shape[0] - 1:
        return math.inf
    return float(t[last + 1] - t[0])


def _local_mean(result, after: float, window: float) -> np.ndarray:
    """Sliding means of h_hat over ``window`` s, for windows starting ``after`` s into the run.

    Uses the full-rate log when every tick was logged, otherwise the sampler's window averages;
    with neither it returns nothing, since the mean of a decimated switching signal aliases.
    Returns shape (m, 2), possibly m = 0.
    """
    t = result.t - result.t[0]
    step = result.control_dt
    values = result.h_hat
    if result.log_every > 1:
        if result.samples is None or not len(result.samples):
            return np.zeros((0, 2))
        rate = result.sampler_rate
        step = 1.0 / rate
        t = result.sample_t - result.t[0] - 0.5 * (1.0 / rate - result.control_dt)
        values = result.sample_h_hat
    n_win = max(1, round(window / step))
    keep = t >= after - 1e-9 * step
    values = values[keep]
    if values.shape[0] < n_win:
        return np.zeros((0, 2))
    return moving_average(values, n_win)


def check_sliding_condition(result, estimator=None,
                            window: float = LOCAL_MEAN_WINDOW, warn: bool = True,
                            stacklevel: int = 2) -> dict:
    """Check from a run's own signals that the sliding condition ``nu > ||h||_1`` held.

    The true h is unknown on a robot, but after convergence the local mean of h_hat is h: the
    mean of ``h_hat - h = psi'`` over a window of length ``Tw`` is ``(psi(end) - psi(start))
    / Tw``, at most ``2 band / Tw`` in size (``resolution`` below). So sup ||h||_1 is estimated
    as the largest ``|m_1| + |m_2|`` of the sliding means ``m`` of h_hat over ``window`` s,
    taken after the Lemma-1 bound. The local mean stays close to h even when the condition
    fails, because the linear term ``-kd psi`` then absorbs the excess at a constant offset of
    psi.

    A :class:`SlidingConditionWarning` is issued when the estimate reaches ``nu`` or when psi
    does not stay inside the chatter band from the Lemma-1 bound on (the guarantee is void in
    both cases). Note that the paper's condition is sufficient: the two channels of psi are
    decoupled and each only needs ``nu > |h_i|``, which is also reported. A run too short to
    hold one window after the bound is not checked (``checked`` is False, no warning), nor is
    one logged with ``log_every > 1`` and no sampler.

    Parameters
    ----------
    result : SimulationResult
        A run with an estimator.
    estimator : FiniteTimeEstimator, optional
        The estimator that ran; ``result.estimator`` (rebuilt from the metadata) when omitted.
    window : float
        Length of the local mean in s (> 0). Longer windows average the chatter better
        (``resolution`` falls as 1 / window) but smooth fast changes of h.
    warn : bool
        Issue the warning (otherwise only return the numbers).
    stacklevel : int
        Passed to :func:`warnings.warn` (3 attributes it to the caller of a function that
        calls this one, such as :func:`rehabgp.simulate`).

    Returns
    -------
    dict
        ``checked``, ``satisfied``, ``converged``, ``nu``, ``h_l1_max`` (estimated sup
        ||h||_1), ``h_abs_max`` (per channel), ``resolution`` (bound on the error of each local
        mean, rad/s^2), ``window``, ``bound`` (Lemma-1 time, s), ``band`` (rad/s) and
        ``observed_time`` (s, inf if psi did not settle), with times from the start of the run.
    """
    require_estimator(result)
    est = result.estimator if estimator is None else estimator
    if not isinstance(est, Estimator) or not hasattr(est, "chatter_band"):
        raise TypeError(f"estimator must be a FiniteTimeEstimator, got {type(est).__name__}")
    window = check_real("window", window, low=0.0, low_inclusive=False)
    bound = est.convergence_bound(result)
    hbar = _local_mean(result, bound, window)
    out = {"checked": hbar.shape[0] > 0, "nu": est.nu, "window": window, "bound": bound}
    p_max = float(np.max(np.abs(nominal_drift(result))))
    if not out["checked"]:
        out.update(satisfied=True, converged=math.nan, h_l1_max=math.nan,
                   h_abs_max=[math.nan, math.nan], resolution=math.nan,
                   band=est.chatter_band(result.control_dt, p_max, est.nu, _noise_bound(result)),
                   observed_time=math.nan)
        return out
    h_abs = np.max(np.abs(hbar), axis=0)
    h_l1 = float(np.max(np.sum(np.abs(hbar), axis=1)))
    band = est.chatter_band(result.control_dt, p_max, float(np.max(h_abs)), _noise_bound(result))
    t_obs = observed_convergence_time(est, result, band)
    tick = result.control_dt * result.log_every
    converged = bool(t_obs <= bound + tick * (1.0 + 1e-9))
    out.update(h_l1_max=h_l1, h_abs_max=h_abs.tolist(), resolution=2.0 * band / window,
               band=band, observed_time=t_obs, converged=converged,
               satisfied=bool(h_l1 < est.nu and converged))
    if warn and not out["satisfied"]:
        why = []
        if h_l1 >= est.nu:
            why.append(f"nu = {est.nu:g} rad/s^2 does not exceed the estimated sup ||h||_1 = "
                       f"{h_l1:.3g} rad/s^2 (local mean of h_hat over {window:g} s, "
                       f"+/- {out['resolution']:.2g})")
        if not converged:
            when = "never settled" if math.isinf(t_obs) else f"settled only at {t_obs:.3g} s"
            why.append(f"psi {when} inside the chatter band +/- {band:.3g} rad/s, after the "
                       f"Lemma-1 bound {bound:.3g} s (nu = {est.nu:g}, estimated ||h||_1 = "
                       f"{h_l1:.3g})")
        warnings.warn("sliding condition nu > ||h||_1 fails, the finite-time guarantee is "
                      "void: " + "; ".join(why), SlidingConditionWarning, stacklevel=stacklevel)
    return out
