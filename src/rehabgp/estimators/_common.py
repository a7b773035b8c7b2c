"""What the comparison estimators of SPEC section 8 share.

* :func:`nominal_f`, the per-tick known input ``f = M^-1 (tau - C qd - Q)`` of the nominal model
  at the measured state, and :func:`sign`: the per-joint scalar helpers of the kernels;
* :class:`ObserverBase`: ``to_dict`` / ``from_dict`` / ``repr`` from the constructor signature,
  and the generic :meth:`~ObserverBase.observed_convergence_time` (window means of h_hat
  against those of the true h);
* :class:`LinearObserver`: the observers whose error dynamics are linear (NDOB, ESO, GMO, Kalman
  filter). Each supplies the discrete error transition ``Phi`` of one joint at the control
  period; the discrete-stability check (:meth:`~LinearObserver.check_discretisation`,
  :meth:`~LinearObserver.diagnose`) and the settling-time bound
  (:meth:`~LinearObserver.convergence_bound`) follow from ``Phi`` alone.

Every estimator here runs at the control rate on the measured state, explicitly discretised as
the robot's computer would run it, and starts with ``h_hat = 0``.
"""

from __future__ import annotations

import inspect
import math
import warnings
from typing import NamedTuple

import numpy as np
from numba import njit

from rehabgp._validation import check_real
from rehabgp.core.components import Estimator
from rehabgp.estimators.diagnostics import require_estimator
from rehabgp.robot import kernels as K

__all__ = [
    "SETTLE_TOL",
    "DiscreteStabilityWarning",
    "EstimatorConditionWarning",
    "FirstOrderObserver",
    "GainParams",
    "LinearObserver",
    "ObserverBase",
    "nominal_f",
    "observed_convergence_time",
    "settling_time",
    "sign",
]

#: relative size of the homogeneous error at the settling-time bound (2 %: ln 50 ~ 3.9 time
#: constants of a first-order lag)
SETTLE_TOL = 0.02

#: default tolerance of :func:`observed_convergence_time`, relative to the largest window mean
#: of |h| (and at least ``ABS_TOL`` rad/s^2)
REL_TOL, ABS_TOL = 0.1, 1e-3

#: length in s of the local means used to estimate h and h' from a run
WINDOW = 0.1


class EstimatorConditionWarning(RuntimeWarning):
    """A run violates a condition of its estimator's theory: the guarantee does not apply."""


class DiscreteStabilityWarning(EstimatorConditionWarning):
    """The discretised error dynamics of a linear observer alternate in sign or diverge."""


@njit(cache=True, error_model="numpy")
def sign(x):
    """sign(x) with sign(0) = 0."""
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(cache=True, error_model="numpy")
def nominal_f(mv, y, tau):
    """Known acceleration ``f = M^-1 (tau - C qd - Q)`` of the nominal model at the measured
    state ``y`` with the applied torque ``tau`` (so that ``qdd = f + h``), rad/s^2."""
    return K.acceleration(mv, y[0], y[1], y[2], y[3], tau[0], tau[1], 0.0, 0.0)


def settling_time(phi: np.ndarray, dt: float, tol: float = SETTLE_TOL) -> float:
    """Time after which every homogeneous error ``Phi^k e0`` stays below ``tol |e0|``.

    The smallest ``k dt`` with ``||Phi^j||_2 <= tol`` for every ``j >= k`` (worst case over the
    initial error's direction). ``inf`` when the spectral radius is >= 1.

    Parameters
    ----------
    phi : ndarray, shape (n, n)
        Discrete error transition over one step.
    dt : float
        Step in s (> 0).
    tol : float
        Relative size in (0, 1).
    """
    phi = np.atleast_2d(np.asarray(phi, dtype=float))
    dt = check_real("dt", dt, low=0.0, low_inclusive=False)
    tol = check_real("tol", tol, low=0.0, high=1.0, low_inclusive=False, high_inclusive=False)
    rho = float(np.max(np.abs(np.linalg.eigvals(phi))))
    if rho >= 1.0:
        return math.inf
    if rho == 0.0 and np.linalg.norm(phi, 2) <= tol:
        return dt
    # ||Phi^j|| ~ poly(j) rho^j: walk until it is far below tol (the last crossing is then
    # behind us), counting the last power above tol; a slow matrix uses the asymptotic rate
    horizon = 3.0 * math.log(tol) / math.log(rho) + 8 * phi.shape[0] if rho > 0 else 8.0
    if horizon > 2e5:
        return math.log(tol) / math.log(rho) * dt
    power, last = np.eye(phi.shape[0]), 0
    for j in range(1, int(horizon) + 1):
        power = power @ phi
        if np.linalg.norm(power, 2) > tol:
            last = j
    return (last + 1) * dt


def _window_errors(result) -> tuple[np.ndarray, np.ndarray]:
    """Start times (from the run's start) and errors ``mean(h_hat) - mean(h_true)`` of windows of
    about :data:`WINDOW` s: the sampler's windows when there are any, else sliding windows
    of the log."""
    require_estimator(result)
    if result.samples is not None and len(result.samples):
        err = result.sample_h_hat - result.sample_h_true
        t = result.sample_t - result.t[0]
        return t, err
    from rehabgp.estimators.sampling import moving_average

    n = max(1, round(WINDOW / (result.control_dt * result.log_every)))
    if len(result) < n:
        return np.zeros(0), np.zeros((0, 2))
    err = moving_average(result.h_hat - result.h_true, n)
    return result.t[: err.shape[0]] - result.t[0], err


def observed_convergence_time(result, tol: float | None = None) -> float:
    """Time from the start after which every window mean of ``h_hat`` stays within ``tol``
    of the window mean of the true unknown dynamics ``h_true`` (both channels; everything the
    nominal model lacks, :attr:`SimulationResult.h_true`).

    A simulation measure, the same for every estimator (h_true is logged): windows are
    the sampler's (integrate-and-dump) when the run had one, sliding windows of the log
    otherwise. ``tol`` defaults to 10 % of the largest window mean of |h_true| (at least 1e-3
    rad/s^2). Returns ``inf`` when the last window is outside, NaN without windows.
    """
    t, err = _window_errors(result)
    if err.shape[0] == 0:
        return math.nan
    if tol is None:
        if result.samples is not None and len(result.samples):
            h = result.sample_h_true
        else:
            h = result.h_true
        tol = max(ABS_TOL, REL_TOL * float(np.max(np.abs(h))))
    tol = check_real("tol", tol, low=0.0, low_inclusive=False)
    outside = np.flatnonzero(np.max(np.abs(err), axis=1) > tol)
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    return math.inf if last == err.shape[0] - 1 else float(t[last + 1])


@njit(cache=True)
def _f_rows(mv, y, tau):
    out = np.empty((y.shape[0], 2))
    for k in range(y.shape[0]):
        out[k, 0], out[k, 1] = K.acceleration(mv, y[k, 0], y[k, 1], y[k, 2], y[k, 3],
                                              tau[k, 0], tau[k, 1], 0.0, 0.0)
    return out


def model_h_means(result, window: float = WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """Window means of h from the measured state and the applied torque alone, independent of
    the estimator: over ``[t_k, t_k + window]``, ``mean(h) = (qd(t_k + window) - qd(t_k)) /
    window - mean(f)`` with ``f = M^-1 (tau - C qd - Q)`` of the nominal model. Returns the
    start times (from the run's start) and the means, shape (m, 2)."""
    require_estimator(result)
    n = max(1, round(window / (result.control_dt * result.log_every)))
    if len(result) <= n:
        return np.zeros(0), np.zeros((0, 2))
    f = _f_rows(result.nominal_params.packed(), np.ascontiguousarray(result.y),
                np.ascontiguousarray(result.tau))
    qd = result.y[:, 2:]
    csum = np.vstack([np.zeros((1, 2)), np.cumsum(f, axis=0)])
    f_mean = (csum[n:-1] - csum[: -n - 1]) / n
    span = result.t[n:] - result.t[:-n]
    means = (qd[n:] - qd[:-n]) / span[:, None] - f_mean
    return result.t[:-n] - result.t[0], means


def estimated_rate_bound(result, after: float, window: float = WINDOW) -> float:
    """Estimate of sup |h_i'| from a run, rad/s^3: the largest change of
    :func:`model_h_means` over ``window`` s divided by ``window``, for windows starting
    ``after`` s into the run or later (NaN when there are none). It uses the measured rates,
    the applied torque and the nominal model, not the estimator's output (which a gain limit
    such as the super-twisting alpha caps) nor the true h. A jump of h of size J shows as
    about ``J / window``; rate noise sigma adds about ``2 sigma / window^2``."""
    t, hbar = model_h_means(result, window)
    n = max(1, round(window / (result.control_dt * result.log_every)))
    keep = t >= after - 1e-12
    hbar = hbar[keep]
    if hbar.shape[0] <= n:
        return math.nan
    return float(np.max(np.abs(hbar[n:] - hbar[:-n]))) / window


class ObserverBase(Estimator):
    """Common machinery of the comparison estimators.

    ``to_dict`` records every constructor argument (stored under its own name), so that
    ``from_dict`` rebuilds the estimator from result metadata.
    """

    def to_dict(self) -> dict:
        out = {"type": type(self).__name__}
        for name in inspect.signature(type(self)).parameters:
            value = getattr(self, name)
            out[name] = value.tolist() if isinstance(value, np.ndarray) else value
        return out

    @classmethod
    def from_dict(cls, data: dict):
        if not isinstance(data, dict):
            raise TypeError(f"estimator data must be a dict, got {type(data).__name__}")
        return cls(**{k: v for k, v in data.items() if k != "type"})

    def observed_convergence_time(self, result, tol: float | None = None) -> float:
        """:func:`observed_convergence_time` of a run of this estimator, s."""
        return observed_convergence_time(result, tol)

    def __repr__(self) -> str:
        d = self.to_dict()
        d.pop("type")
        return f"{type(self).__name__}(" + ", ".join(f"{k}={v!r}" for k, v in d.items()) + ")"


class LinearObserver(ObserverBase):
    """An estimator whose error dynamics are linear: ``e_{k+1} = Phi e_k`` per joint (plus
    the forcing by the change of h). Subclasses implement :meth:`error_transition` and name
    their gain in :attr:`gain_name`."""

    gain_name = "gain"

    def error_transition(self, control_dt: float, joint: int = 0) -> np.ndarray:
        """Discrete error transition ``Phi`` of one joint over one control period."""
        raise NotImplementedError

    def _eigenvalues(self, control_dt: float) -> np.ndarray:
        return np.concatenate([np.linalg.eigvals(self.error_transition(control_dt, j))
                               for j in (0, 1)])

    def gain_product(self, control_dt: float) -> float:
        """The dimensionless ``gain x control_dt`` that decides discrete stability."""
        return getattr(self, self.gain_name) * control_dt

    def spectral_radius(self, control_dt: float) -> float:
        """Largest |eigenvalue| of :meth:`error_transition` over both joints; < 1 for a stable
        observer."""
        return float(np.max(np.abs(self._eigenvalues(control_dt))))

    def alternates(self, control_dt: float) -> bool:
        """Whether an eigenvalue of ``Phi`` has a negative real part: the error then flips
        sign from tick to tick (the explicit-Euler analogue of ``gain x dt > 1``)."""
        return bool(np.any(self._eigenvalues(control_dt).real < -1e-12))

    def check_discretisation(self, control_dt: float, *, qd_max: float | None = None,
                             names: dict | None = None) -> None:
        """Refuse an unstable discretisation (spectral radius of ``Phi`` >= 1); ``qd_max`` is
        not used, ``names`` spells the gain and ``control_dt`` as the caller does."""
        names = names or {}
        gain, period = names.get(self.gain_name, self.gain_name), names.get("control_dt",
                                                                            "control_dt")
        dtc = check_real(period, control_dt, low=0.0, low_inclusive=False)
        rho = self.spectral_radius(dtc)
        if rho >= 1.0:
            raise ValueError(
                f"{gain} x {period} = {self.gain_product(dtc):.3g}: the discretised error "
                f"dynamics of {type(self).__name__} diverge (spectral radius {rho:.4g} >= 1); "
                f"lower {gain} or {period}")

    def planned_bound(self, control_dt: float, qd0=None) -> float:
        """:func:`settling_time` of ``Phi`` at ``control_dt`` (``qd0`` is not used), s."""
        return max(settling_time(self.error_transition(control_dt, j), control_dt)
                   for j in (0, 1))

    def convergence_bound(self, result) -> float:
        """Settling time of the homogeneous error to :data:`SETTLE_TOL` of its initial value
        (:func:`settling_time` of ``Phi`` at the run's control period), s."""
        return self.planned_bound(result.control_dt)

    def diagnose(self, result, warn: bool = True, stacklevel: int = 2) -> dict:
        """Discrete stability of the run's error dynamics.

        Returns ``gain_dt`` (gain x control period), ``spectral_radius``, ``stable`` (< 1),
        ``alternates`` (an eigenvalue with negative real part), ``satisfied`` (stable and not
        alternating), ``bound`` (settling time, s), ``rate_bound`` (estimated sup |h'| from
        the run, rad/s^3) and ``observed_time`` (s). Warns with
        :class:`DiscreteStabilityWarning` unless satisfied.
        """
        require_estimator(result)
        dtc = result.control_dt
        rho, alt = self.spectral_radius(dtc), self.alternates(dtc)
        bound = self.convergence_bound(result)
        out = {"gain_dt": self.gain_product(dtc), "spectral_radius": rho,
               "stable": rho < 1.0, "alternates": alt, "satisfied": rho < 1.0 and not alt,
               "bound": bound, "rate_bound": estimated_rate_bound(result, min(bound, 1e300)),
               "observed_time": observed_convergence_time(result)}
        out.update(self._extra_diagnostics(result))
        if warn and not out["satisfied"]:
            what = "diverge" if rho >= 1.0 else "alternate in sign every tick"
            warnings.warn(f"{type(self).__name__}: {self.gain_name} x control_dt = "
                          f"{out['gain_dt']:.3g}, the discretised error dynamics {what} "
                          f"(spectral radius {rho:.4g}); lower {self.gain_name} or control_dt",
                          DiscreteStabilityWarning, stacklevel=stacklevel)
        return out

    def _extra_diagnostics(self, result) -> dict:
        return {}


class GainParams(NamedTuple):
    """Parameters of a first-order observer's kernels."""

    gain: float  #: bandwidth, 1/s


class FirstOrderObserver(LinearObserver):
    """A linear observer whose estimate follows its target through ``x' = gain (target - x)``
    (the NDOB on h, the momentum observer on ``M h``): explicit Euler multiplies the error by
    ``1 - gain dt`` per tick, stable for ``gain dt < 2`` and monotone for ``gain dt < 1``.

    Parameters
    ----------
    gain : float
        Bandwidth in 1/s (> 0), the same on both joints. Default 50: a 2 % settling time of
        ``ln 50 / 50 = 0.08`` s and a lag of 0.02 s behind a slowly varying h.
    """

    gain_name = "gain"

    def __init__(self, gain: float = 50.0) -> None:
        self.gain = check_real("gain", gain, low=0.0, low_inclusive=False)

    def params(self, ctx=None) -> GainParams:
        return GainParams(self.gain)

    def error_transition(self, control_dt: float, joint: int = 0) -> np.ndarray:
        """``[[1 - gain dt]]`` (the same on both joints)."""
        return np.array([[1.0 - self.gain * control_dt]])
