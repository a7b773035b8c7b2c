"""Generalised-momentum observer of h (SPEC section 8).

De Luca, Mattone, "Sensorless robot collision detection and hybrid force/motion control", ICRA
2005; De Luca, Albu-Schaeffer, Haddadin, Hirzinger, "Collision detection and safe reaction with
the DLR-III lightweight manipulator arm", IROS 2006.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from rehabgp.estimators._common import FirstOrderObserver
from rehabgp.robot import kernels as K
from rehabgp.robot.model import KneeRobot

__all__ = ["MomentumObserver", "MomentumState"]


class MomentumState(NamedTuple):
    """Carried state of the observer's kernels."""

    integral: np.ndarray  #: (2,) the integral I of tau + C^T qd - Q + r, N m s
    p0: np.ndarray  #: (2,) the momentum M(q0) qd0 at the initial state, N m s


@njit(cache=True, error_model="numpy")
def _output_kernel(t, y, mv, p, s, out):  # pragma: no cover - compiled
    # r = K_O (M qd - p0 - I); h_hat = M^-1 r; out[2:4] = r
    m1, m2 = K.mass_times(mv, y[1], y[2], y[3])
    r1 = p.gain * (m1 - s.p0[0] - s.integral[0])
    r2 = p.gain * (m2 - s.p0[1] - s.integral[1])
    out[0], out[1] = K.solve_mass(mv, y[1], r1, r2)
    out[2], out[3] = r1, r2


@njit(cache=True, error_model="numpy")
def _update_kernel(t, y, tau, mv, p, s, out, dtc):  # pragma: no cover - compiled
    # I' = tau + C^T qd - Q + r
    c11, c12, c21, c22 = K.coriolis_matrix(mv, y[1], y[2], y[3])
    g1, g2 = K.gravity(mv, y[0], y[1])
    s.integral[0] += dtc * (tau[0] + c11 * y[2] + c21 * y[3] - g1 + out[2])
    s.integral[1] += dtc * (tau[1] + c12 * y[2] + c22 * y[3] - g2 + out[3])


class MomentumObserver(FirstOrderObserver):
    """Generalised-momentum observer (De Luca & Mattone 2005) of ``tau_ext = M h``.

    With the momentum ``p = M(q) qd``, ``p' = tau + C(q, qd)^T qd - Q(q) + tau_ext`` (using
    ``M' = C + C^T``), the residual

    ``r(t) = K_O [p(t) - p(0) - integral_0^t (tau + C^T qd - Q + r) ds]``

    obeys ``r' = K_O (tau_ext - r)``: a first-order lag of bandwidth ``K_O`` (1/s) on the
    external torque, here ``tau_ext = M h``, so ``h_hat = M^-1 r`` (``r`` is logged in
    ``aux``, N m). It needs neither the acceleration nor a derivative of the measured rate,
    only ``q``, ``qd`` and ``tau``. The integral runs by explicit Euler at the control period,
    which multiplies the residual's error by ``1 - K_O dt`` per tick (stable for
    ``K_O dt < 2``). ``p(0)`` is taken at the initial state.

    Parameters
    ----------
    gain : float
        ``K_O`` in 1/s (> 0); see :class:`FirstOrderObserver`.
    """

    def kernels(self):
        return {"output": _output_kernel, "update": _update_kernel}

    def initial_state(self, ctx) -> MomentumState:
        x0 = np.asarray(ctx.x0, dtype=float)
        p0 = KneeRobot(ctx.params).mass_matrix(x0[:2]) @ x0[2:]
        return MomentumState(integral=np.zeros(2), p0=np.array([p0[0], p0[1]]))
