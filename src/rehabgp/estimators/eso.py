"""Linear extended state observer of h, bandwidth-parameterised (SPEC section 8).

Han, "From PID to active disturbance rejection control", IEEE TIE 56(3), 2009 (the ESO idea);
Gao, "Scaling and bandwidth-parameterization based controller tuning", ACC 2003 (the gains).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from rehabgp._validation import check_choice, check_real
from rehabgp.estimators._common import LinearObserver, nominal_f

__all__ = ["MEASUREMENTS", "ESOParams", "ESOState", "ExtendedStateObserver", "eso_step"]

MEASUREMENTS = ("position", "rate")


@njit(cache=True, error_model="numpy")
def eso_step(z0, z1, z2, q, qd, f, b1, b2, b3, position, dtc):
    """One explicit-Euler step of one joint's ESO; returns ``(z0, z1, z2)``.

    ``z0 ~ q`` (position form only), ``z1 ~ qd``, ``z2 ~ h``. Position form, ``e = q - z0``:
    ``z0' = z1 + b1 e``, ``z1' = z2 + f + b2 e``, ``z2' = b3 e``. Rate form, ``e = qd - z1``:
    ``z1' = z2 + f + b1 e``, ``z2' = b2 e`` (``b3`` unused).
    """
    if position:
        e = q - z0
        return z0 + dtc * (z1 + b1 * e), z1 + dtc * (z2 + f + b2 * e), z2 + dtc * b3 * e
    e = qd - z1
    return z0, z1 + dtc * (z2 + f + b1 * e), z2 + dtc * b2 * e


class ESOParams(NamedTuple):
    """Parameters of the observer's kernels: the gains :attr:`ExtendedStateObserver.gains`."""

    b1: float
    b2: float
    b3: float
    position: bool  #: the position form (else the rate form)


class ESOState(NamedTuple):
    """Carried state of the observer's kernels, per joint."""

    z0: np.ndarray  #: (2,) estimate of q (position form), rad
    z1: np.ndarray  #: (2,) estimate of qd, rad/s
    z2: np.ndarray  #: (2,) estimate of h, rad/s^2


@njit(cache=True, error_model="numpy")
def _output_kernel(t, y, mv, p, s, out):  # pragma: no cover - compiled
    # out = [z2 (h_hat) per joint, innovation per joint]
    for i in range(2):
        out[i] = s.z2[i]
        out[2 + i] = y[i] - s.z0[i] if p.position else y[2 + i] - s.z1[i]


@njit(cache=True, error_model="numpy")
def _update_kernel(t, y, tau, mv, p, s, out, dtc):  # pragma: no cover - compiled
    f = nominal_f(mv, y, tau)
    for i in range(2):
        s.z0[i], s.z1[i], s.z2[i] = eso_step(s.z0[i], s.z1[i], s.z2[i], y[i], y[2 + i], f[i],
                                             p.b1, p.b2, p.b3, p.position, dtc)


class ExtendedStateObserver(LinearObserver):
    """Linear extended state observer per joint, gains from one bandwidth ``w`` (Gao 2003).

    Position form (default; ``e = q - z0`` with ``q`` measured, ``f = M^-1 (tau - C qd - Q)``
    at the measured state, a known input):

    ``z0' = z1 + 3 w e``,   ``z1' = z2 + f + 3 w^2 e``,   ``z2' = w^3 e``,   ``h_hat = z2``.

    The error ``(q - z0, qd - z1, h - z2)`` obeys ``e' = A e + (0, 0, h')`` with
    ``A = [[-3w, 1, 0], [-3w^2, 0, 1], [-w^3, 0, 0]]``, characteristic polynomial ``(s + w)^3``:
    all three error poles at ``-w``; a ramp of h of slope ``b`` leaves a lag ``3 b / w``. The
    reduced-order rate form (``measurement="rate"``, ``e = qd - z1``) uses ``(2 w, w^2)``, poles
    ``(s + w)^2``, lag ``2 b / w``. Explicit Euler at the control period makes every pole
    ``1 - w dt``: stable for ``w dt < 2``, non-alternating for ``w dt < 1``.

    Parameters
    ----------
    bandwidth : float
        ``w`` in rad/s (> 0). Default 50: 2 % settling in about 0.17 s (position form), a lag of
        0.06 s on the paper's slowly varying h. Noise on q reaches h_hat amplified by about w^3
        (position form), noise on qd by w^2 (rate form).
    measurement : {"position", "rate"}
        Which measured signal the observer corrects with.
    """

    gain_name = "bandwidth"

    def __init__(self, bandwidth: float = 50.0, measurement: str = "position") -> None:
        self.bandwidth = check_real("bandwidth", bandwidth, low=0.0, low_inclusive=False)
        self.measurement = check_choice("measurement", measurement, MEASUREMENTS)

    @property
    def gains(self) -> tuple[float, float, float]:
        """``(b1, b2, b3)``: ``(3w, 3w^2, w^3)`` (position) or ``(2w, w^2, 0)`` (rate)."""
        w = self.bandwidth
        if self.measurement == "position":
            return 3.0 * w, 3.0 * w * w, w**3
        return 2.0 * w, w * w, 0.0

    def kernels(self):
        return {"output": _output_kernel, "update": _update_kernel}

    def params(self, ctx=None) -> ESOParams:
        return ESOParams(*self.gains, self.measurement == "position")

    def initial_state(self, ctx) -> ESOState:
        x0 = np.asarray(ctx.x0, dtype=float)
        return ESOState(z0=x0[:2].copy(), z1=x0[2:].copy(), z2=np.zeros(2))

    def error_matrix(self) -> np.ndarray:
        """Continuous error dynamics ``A`` of one joint (eigenvalues all ``-w``)."""
        b1, b2, b3 = self.gains
        if self.measurement == "position":
            return np.array([[-b1, 1.0, 0.0], [-b2, 0.0, 1.0], [-b3, 0.0, 0.0]])
        return np.array([[-b1, 1.0], [-b2, 0.0]])

    def error_transition(self, control_dt: float, joint: int = 0) -> np.ndarray:
        """``I + dt A``, the explicit-Euler step of the error (eigenvalues ``1 - w dt``; the
        same on both joints)."""
        A = self.error_matrix()
        return np.eye(A.shape[0]) + control_dt * A
