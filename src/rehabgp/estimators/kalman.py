"""Kalman filter with h as a random-walk state (SPEC section 8).

Kalman, "A new approach to linear filtering and prediction problems", J. Basic Eng. 82, 1960;
the random-walk disturbance model as in Simon, *Optimal State Estimation*, Wiley 2006, sec. 7.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import scipy.linalg
from numba import njit

from rehabgp._validation import as_array, check_real
from rehabgp.estimators._common import LinearObserver, nominal_f

__all__ = ["KalmanFilter", "KalmanParams", "KalmanState", "kf_correct", "kf_predict"]

class KalmanParams(NamedTuple):
    """Parameters of the filter's kernels."""

    q_h: float  #: process noise intensity of h, (rad/s^2)^2 / s
    r: np.ndarray  #: (2,) variance of the measured rate per joint, (rad/s)^2


class KalmanState(NamedTuple):
    """Carried state of the filter's kernels: per joint (rows) ``(qd, h, P11, P12, P22)``."""

    prior: np.ndarray  #: (2, 5) the prior of the tick
    post: np.ndarray  #: (2, 5) its posterior, which the update propagates


@njit(cache=True, error_model="numpy")
def kf_correct(x1, x2, p11, p12, p22, y, r):
    """Measurement update of one joint with ``H = [1, 0]``: returns the posterior
    ``(x1, x2, P11, P12, P22)`` from the prior and the measured rate ``y`` (variance ``r``)."""
    s = p11 + r
    k1, k2 = p11 / s, p12 / s
    innov = y - x1
    return (x1 + k1 * innov, x2 + k2 * innov, (1.0 - k1) * p11, (1.0 - k1) * p12,
            p22 - k2 * p12)


@njit(cache=True, error_model="numpy")
def kf_predict(x1, x2, p11, p12, p22, f, q, dtc):
    """Time update of one joint, ``F = [[1, dt], [0, 1]]``, input ``dt f`` on the rate and
    process noise ``diag(0, q dt)`` on h: returns the next prior."""
    return (x1 + dtc * (f + x2), x2, p11 + 2.0 * dtc * p12 + dtc * dtc * p22, p12 + dtc * p22,
            p22 + q * dtc)


@njit(cache=True, error_model="numpy")
def _output_kernel(t, y, mv, p, s, out):  # pragma: no cover - compiled
    # out = [h_hat (posterior) per joint, posterior std of h per joint]
    for i in range(2):
        a = s.prior[i]
        post = kf_correct(a[0], a[1], a[2], a[3], a[4], y[2 + i], p.r[i])
        for k in range(5):
            s.post[i, k] = post[k]
        out[i] = post[1]
        out[2 + i] = math.sqrt(post[4])


@njit(cache=True, error_model="numpy")
def _update_kernel(t, y, tau, mv, p, s, out, dtc):  # pragma: no cover - compiled
    f = nominal_f(mv, y, tau)
    for i in range(2):
        b = s.post[i]
        nxt = kf_predict(b[0], b[1], b[2], b[3], b[4], f[i], p.q_h, dtc)
        for k in range(5):
            s.prior[i, k] = nxt[k]


class KalmanFilter(LinearObserver):
    """Kalman filter per joint on the state ``(qd, h)`` with h a random walk.

    Discrete at the control period ``dt`` (``f_k = M^-1 (tau - C qd - Q)`` at the measured
    state, a known input):

    ``qd_{k+1} = qd_k + dt (f_k + h_k)``,   ``h_{k+1} = h_k + w_k``,   ``w ~ N(0, q_h dt)``,
    measurement ``y_k = qd_k + v_k``, ``v ~ N(0, sigma_qd^2)``.

    Each tick the filter corrects with the measured rate (``h_hat`` is the posterior of h,
    its posterior standard deviation is logged in ``aux``), then predicts with the applied
    torque. ``q_h`` ((rad/s^2)^2 / s) trades lag against noise: the steady filter's bandwidth
    grows as ``(q_h / (sigma_qd^2 dt))^(1/4)``. The pair ``(F, H)`` is observable for every
    ``dt > 0``, so the Riccati recursion converges to the stationary solution of the discrete
    algebraic Riccati equation (:meth:`steady_state`), whose error dynamics
    ``e_{k+1} = F (I - K H) e_k`` are stable.

    Parameters
    ----------
    q_h : float
        Intensity of the random walk of h, (rad/s^2)^2/s (> 0). Default 10: h changes by about
        3 rad/s^2 in a second, the scale of the paper's h and its rate.
    sigma_qd : float or pair
        Standard deviation of the rate measurement, rad/s (> 0), per joint or both. Default
        1e-3 (the experiment layer takes it from ``[sensor]`` unless given).
    p0_h : float, optional
        Initial variance of h, (rad/s^2)^2: the filter then starts from
        ``P0 = diag(sigma_qd^2, p0_h)`` and its gain converges to the steady one. By default
        the filter starts at the steady-state covariance (a stationary, fixed-gain filter).
    """

    gain_name = "q_h"

    def __init__(self, q_h: float = 10.0, sigma_qd=1e-3, p0_h: float | None = None) -> None:
        self.q_h = check_real("q_h", q_h, low=0.0, low_inclusive=False)
        sig = as_array("sigma_qd", sigma_qd, ndim=(0, 1))
        sig = np.broadcast_to(sig, (2,)).copy() if sig.ndim == 0 or sig.shape == (1,) else sig
        if sig.shape != (2,) or np.any(sig <= 0):
            raise ValueError(f"sigma_qd must be a number > 0 or a pair of them, got {sigma_qd!r}")
        self.sigma_qd = sig
        self.p0_h = None if p0_h is None else check_real("p0_h", p0_h, low=0.0,
                                                         low_inclusive=False)

    # --- theory ------------------------------------------------------------------------------
    @staticmethod
    def system(control_dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(F, H)`` of one joint."""
        return np.array([[1.0, control_dt], [0.0, 1.0]]), np.array([[1.0, 0.0]])

    def observable(self, control_dt: float) -> bool:
        """Rank of the observability matrix ``[H; H F]`` is 2."""
        F, H = self.system(control_dt)
        return bool(np.linalg.matrix_rank(np.vstack([H, H @ F])) == 2)

    def steady_state(self, control_dt: float, joint: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Stationary prior covariance ``P`` (the DARE's solution) and Kalman gain
        ``K = P H^T / (H P H^T + r)`` of one joint."""
        dtc = check_real("control_dt", control_dt, low=0.0, low_inclusive=False)
        F, H = self.system(dtc)
        Q = np.diag([0.0, self.q_h * dtc])
        r = np.array([[self.sigma_qd[joint] ** 2]])
        P = scipy.linalg.solve_discrete_are(F.T, H.T, Q, r)
        return P, (P @ H.T / (H @ P @ H.T + r)).ravel()

    def error_transition(self, control_dt: float, joint: int = 0) -> np.ndarray:
        """``F (I - K H)`` with the steady gain: the prior's error transition."""
        F, H = self.system(control_dt)
        _, gain = self.steady_state(control_dt, joint)
        return F @ (np.eye(2) - np.outer(gain, H))

    def gain_product(self, control_dt: float) -> float:
        """The steady bandwidth times dt, ``(q_h dt^3 / sigma^2)^(1/4)`` (largest joint)."""
        return float(np.max((self.q_h * control_dt**3 / self.sigma_qd**2) ** 0.25))

    def _extra_diagnostics(self, result) -> dict:
        P, gain = self.steady_state(result.control_dt)
        return {"observable": self.observable(result.control_dt),
                "steady_gain": gain.tolist(), "steady_std_h": math.sqrt(P[1, 1])}

    # --- component interface -----------------------------------------------------------------
    def kernels(self):
        return {"output": _output_kernel, "update": _update_kernel}

    def params(self, ctx=None) -> KalmanParams:
        return KalmanParams(self.q_h, np.array([self.sigma_qd[0] ** 2, self.sigma_qd[1] ** 2]))

    def initial_state(self, ctx) -> KalmanState:
        s = KalmanState(prior=np.zeros((2, 5)), post=np.zeros((2, 5)))
        for i in range(2):
            if self.p0_h is None:
                P = self.steady_state(ctx.control_dt, i)[0]
            else:
                P = np.diag([self.sigma_qd[i] ** 2, self.p0_h])
            s.prior[i] = [ctx.x0[2 + i], 0.0, P[0, 0], P[0, 1], P[1, 1]]
        return s

