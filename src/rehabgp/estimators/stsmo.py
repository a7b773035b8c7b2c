"""Super-twisting (second-order sliding-mode) observer of h (SPEC section 8).

Levant, "Robust exact differentiation via sliding mode technique", Automatica 34(3), 1998;
Davila, Fridman, Levant, "Second-order sliding-mode observer for mechanical systems", IEEE TAC
50(11), 2005; the convergence-time bound from Moreno, Osorio, "Strict Lyapunov functions for the
super-twisting algorithm", IEEE TAC 57(4), 2012.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np
from numba import njit

from rehabgp._deprecation import UNRELEASED, RenamedKeys, renamed_keywords
from rehabgp._validation import check_real
from rehabgp.estimators._common import (
    WINDOW,
    EstimatorConditionWarning,
    ObserverBase,
    estimated_rate_bound,
    nominal_f,
    observed_convergence_time,
    sign,
)
from rehabgp.estimators.diagnostics import _local_mean, require_estimator

__all__ = ["STSMOParams", "STSMOState", "SuperTwistingGainWarning", "SuperTwistingObserver",
           "super_twisting_step"]


class SuperTwistingGainWarning(EstimatorConditionWarning):
    """The super-twisting gain alpha does not exceed the estimated bound L on |h'|."""


@njit(cache=True, error_model="numpy")
def super_twisting_step(e, v, z, f, alpha, lam, dtc):
    """One explicit-Euler step of one joint: ``v' = f + lam |e|^(1/2) sign(e) + z``,
    ``z' = alpha sign(e)`` with ``e = qd - v``; returns ``(v, z)``."""
    s = sign(e)
    return v + dtc * (f + lam * math.sqrt(abs(e)) * s + z), z + dtc * alpha * s


#: relative size of the error (in homogeneous units) at which the error dynamics count as
#: converged in :meth:`SuperTwistingObserver.convergence_time`
REACHED = 0.01


@njit(cache=True, error_model="numpy")
def _unit_reaching_time(e0, s0, alpha, lam, step, t_max):  # pragma: no cover - compiled
    # Euler integration of e' = -lam |e|^(1/2) sign(e) + s, s' = -alpha sign(e) from a unit
    # initial condition; the last time with |s| or |e|^(1/2) above REACHED, or inf. Once
    # inside, the discrete solution chatters in a band of order alpha step (1e-3 here, ten
    # times below REACHED); the integration stops when it has stayed inside as long as it
    # took to get there (and at least 2000 steps)
    e, s, last, n = e0, s0, 0, int(t_max / step)
    for k in range(n):
        if abs(s) > REACHED or math.sqrt(abs(e)) > REACHED:
            last = k + 1
        elif k - last > max(2000, last):
            return last * step
        sg = sign(e)
        e, s = e + step * (-lam * math.sqrt(abs(e)) * sg + s), s - step * alpha * sg
    return math.inf


class STSMOParams(NamedTuple):
    """Parameters of the observer's kernels."""

    alpha: float  #: gain of the integral (twisting) term, rad/s^3
    lam: float  #: gain of the square-root term


class STSMOState(NamedTuple):
    """Carried state of the observer's kernels, per joint."""

    v: np.ndarray  #: (2,) the observer's rate, rad/s
    z: np.ndarray  #: (2,) the estimate of h, rad/s^2


@njit(cache=True, error_model="numpy")
def _output_kernel(t, y, mv, p, s, out):  # pragma: no cover - compiled
    # out = [z1, z2, e1, e2]
    for i in range(2):
        out[i] = s.z[i]
        out[2 + i] = y[2 + i] - s.v[i]


@njit(cache=True, error_model="numpy")
def _update_kernel(t, y, tau, mv, p, s, out, dtc):  # pragma: no cover - compiled
    f1, f2 = nominal_f(mv, y, tau)
    s.v[0], s.z[0] = super_twisting_step(out[2], s.v[0], s.z[0], f1, p.alpha, p.lam, dtc)
    s.v[1], s.z[1] = super_twisting_step(out[3], s.v[1], s.z[1], f2, p.alpha, p.lam, dtc)


class SuperTwistingObserver(ObserverBase):
    """Super-twisting sliding-mode observer on the measured joint rate, per joint.

    With ``e = qd - v`` (``qd`` measured, ``f = M^-1 (tau - C qd - Q)`` the nominal part):

    ``v' = f + lam |e|^(1/2) sign(e) + z``,   ``z' = alpha sign(e)``,   ``h_hat = z``.

    The error ``(e, sigma = h - z)`` obeys the super-twisting algorithm
    ``e' = -lam |e|^(1/2) sign(e) + sigma``, ``sigma' = h' - alpha sign(e)``, which reaches
    ``e = sigma = 0`` in finite time when ``|h'| <= L`` with ``alpha > L`` (Levant 1998; Davila,
    Fridman, Levant 2005), ``L`` being a Lipschitz bound of h in time (rad/s^3; the common
    choice ``alpha = 1.1 L``, ``lam = 1.5 sqrt(L)`` is :meth:`from_lipschitz`). Explicit Euler
    at the control period: after convergence ``z`` chatters by about ``alpha dt`` per tick.

    Default gains ``alpha = 44``, ``lam = 9.49``: :meth:`from_lipschitz` with
    ``lipschitz = 40`` rad/s^3. Along 20 s of tracking eq. 37, sup |h'| is 0.9 rad/s^3 for
    eq. 35 and 31 for ``human_force`` (both covered); ``friction`` (92, a steep Coulomb term)
    and the discontinuous eq. 36 have no such bound: there the observer follows each jump at
    the rate alpha, and :meth:`diagnose` warns.

    Parameters
    ----------
    alpha : float
        Gain of the integral (twisting) term, rad/s^3 (> 0); must exceed sup |h'|.
    lam : float
        Gain of the square-root term, (rad/s)^(1/2)/s (> 0).
    """

    def __init__(self, alpha: float = 44.0, lam: float = 9.49) -> None:
        self.alpha = check_real("alpha", alpha, low=0.0, low_inclusive=False)
        self.lam = check_real("lam", lam, low=0.0, low_inclusive=False)

    @classmethod
    @renamed_keywords(UNRELEASED, L="lipschitz")
    def from_lipschitz(cls, lipschitz: float) -> SuperTwistingObserver:
        """The common gains for ``|h'| <= lipschitz`` (rad/s^3): ``alpha = 1.1 lipschitz``,
        ``lam = 1.5 sqrt(lipschitz)``. (``L=`` is the deprecated spelling of ``lipschitz=``.)"""
        lipschitz = check_real("lipschitz", lipschitz, low=0.0, low_inclusive=False)
        return cls(alpha=1.1 * lipschitz, lam=1.5 * math.sqrt(lipschitz))

    # --- component interface -----------------------------------------------------------------
    def kernels(self):
        return {"output": _output_kernel, "update": _update_kernel}

    def params(self, ctx=None) -> STSMOParams:
        return STSMOParams(self.alpha, self.lam)

    def initial_state(self, ctx) -> STSMOState:
        # v starts at the first rate (e0 = 0), z at 0 (h_hat = 0)
        return STSMOState(v=np.array(ctx.x0[2:], dtype=float), z=np.zeros(2))

    # --- theory ------------------------------------------------------------------------------
    @property
    def lyapunov_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """``(P, Q)`` of Moreno & Osorio (2012): ``V = zeta^T P zeta`` with
        ``zeta = (|e|^(1/2) sign(e), sigma)``, ``V' = -|e|^(-1/2) zeta^T Q zeta`` (h' = 0);
        ``P = [[4 alpha + lam^2, -lam], [-lam, 2]] / 2``,
        ``Q = lam / 2 [[2 alpha + lam^2, -lam], [-lam, 1]]``."""
        a, k = self.alpha, self.lam
        P = 0.5 * np.array([[4.0 * a + k * k, -k], [-k, 2.0]])
        Q = 0.5 * k * np.array([[2.0 * a + k * k, -k], [-k, 1.0]])
        return P, Q

    def lyapunov_time_bound(self, e0: float, sigma0: float) -> float:
        """Moreno-Osorio bound on the time to reach ``e = sigma = 0`` of one joint, s.

        ``T <= 2 V0^(1/2) / gamma`` with ``gamma = lmin(P)^(1/2) lmin(Q) / lmax(P)``, from
        ``V' <= -gamma V^(1/2)`` (for ``h' = 0``). A proof, but loose: about 60 s per rad/s^2 of
        ``sigma0`` for the default gains, where the error settles in a few hundredths.

        Parameters
        ----------
        e0 : float
            Initial rate error ``qd(0) - v(0)``, rad/s.
        sigma0 : float
            Initial disturbance error ``h(0) - z(0)``, rad/s^2.
        """
        e0 = check_real("e0", e0)
        sigma0 = check_real("sigma0", sigma0)
        P, Q = self.lyapunov_matrices
        zeta = np.array([math.copysign(math.sqrt(abs(e0)), e0), sigma0])
        lp, lq = np.linalg.eigvalsh(P), np.linalg.eigvalsh(Q)
        gamma = math.sqrt(lp[0]) * lq[0] / lp[-1]
        return 2.0 * math.sqrt(float(zeta @ P @ zeta)) / gamma

    def convergence_time(self, e0: float, sigma0: float) -> float:
        """Time for the error of one joint to fall to :data:`REACHED` (1 %) of its initial
        size and stay there, for ``h' = 0``, s.

        The error dynamics are homogeneous: ``(e, sigma, t) -> (k^2 e, k sigma, k t)`` maps
        solutions to solutions, so the time from ``(e0, sigma0)`` is ``k`` times the time from
        the unit initial condition ``(e0 / k^2, sigma0 / k)``, ``k = max(|sigma0|, |e0|^(1/2))``,
        which is integrated (explicit Euler, step 1e-3 / alpha, up to the Lyapunov bound
        :meth:`lyapunov_time_bound`, which it cannot exceed).
        """
        e0 = check_real("e0", e0)
        sigma0 = check_real("sigma0", sigma0)
        k = max(abs(sigma0), math.sqrt(abs(e0)))
        if k == 0.0:
            return 0.0
        e, s = e0 / k**2, sigma0 / k
        t_max = min(self.lyapunov_time_bound(e, s), 1e7 * 1e-3 / self.alpha)
        t = _unit_reaching_time(e, s, self.alpha, self.lam, 1e-3 / self.alpha, t_max)
        return k * t

    def planned_bound(self, control_dt: float, qd0=None) -> float:
        """:meth:`convergence_time` for ``e0 = 0`` and ``|h(0)| = alpha`` rad/s^2 (an
        assumption, used only to size the identification before the run), s."""
        return self.convergence_time(0.0, self.alpha)

    def convergence_bound(self, result) -> float:
        """:meth:`convergence_time` of the run, from its first logged rate error (``aux``) and
        the largest window mean of |h_hat| as the bound on |h(0)| (what the robot knows; the
        true h is not used), over both joints and both signs of h(0), s."""
        require_estimator(result)
        h0 = self._h_bound(result)
        return max(self.convergence_time(float(result.aux[0, i]), sgn * h0)
                   for i in range(2) for sgn in (-1.0, 1.0))

    @staticmethod
    def _h_bound(result) -> float:
        hbar = _local_mean(result, 0.0, WINDOW)
        return float(np.max(np.abs(hbar))) if hbar.shape[0] else 0.0

    def diagnose(self, result, warn: bool = True, stacklevel: int = 2) -> dict:
        """The gain condition ``alpha > L`` with the Lipschitz bound L estimated from the run.

        ``lipschitz`` is :func:`~rehabgp.estimators._common.estimated_rate_bound` over the whole
        run: the largest slope of the window means of h computed from the measured rates, the
        torque and the nominal model (independent of the observer, whose h_hat cannot change
        faster than alpha). Returns ``checked``, ``satisfied``, ``alpha``, ``lam``,
        ``lipschitz`` (rad/s^3; ``"L"`` is its deprecated key), ``lam_rule``
        (``1.5 sqrt(lipschitz)``, the rule-of-thumb value of lam), ``bound``,
        ``lyapunov_bound`` (Moreno-Osorio, from the same initial error) and ``observed_time``
        (s). Warns with :class:`SuperTwistingGainWarning` when ``alpha <= lipschitz``.
        """
        bound = self.convergence_bound(result)
        lipschitz = estimated_rate_bound(result, 0.0)
        checked = not math.isnan(lipschitz)
        out = {"checked": checked, "alpha": self.alpha, "lam": self.lam, "lipschitz": lipschitz,
               "lam_rule": 1.5 * math.sqrt(lipschitz) if checked else math.nan,
               "satisfied": (not checked) or self.alpha > lipschitz, "bound": bound,
               "lyapunov_bound": max(self.lyapunov_time_bound(float(result.aux[0, i]),
                                                              self._h_bound(result))
                                     for i in range(2)),
               "observed_time": observed_convergence_time(result)}
        if warn and not out["satisfied"]:
            warnings.warn(f"super-twisting condition alpha > L fails: alpha = {self.alpha:g} "
                          f"rad/s^3 against an estimated sup |h'| = {lipschitz:.3g} rad/s^3 "
                          f"(slope of the local mean of h_hat); finite-time convergence is not "
                          f"guaranteed",
                          SuperTwistingGainWarning, stacklevel=stacklevel)
        return RenamedKeys(out, {"L": "lipschitz"}, UNRELEASED,
                           "SuperTwistingObserver.diagnose()")
