"""Linear extended state observer of h, bandwidth-parameterised (SPEC section 8).

Han, "From PID to active disturbance rejection control", IEEE TIE 56(3), 2009 (the ESO idea);
Gao, "Scaling and bandwidth-parameterization based controller tuning", ACC 2003 (the gains).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from rehabgp._validation import check_choice, check_real
from rehabgp.estimators._common import LinearObserver, nominal_f

__all__ = ["MEASUREMENTS", "ExtendedStateObserver", "eso_step"]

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


@njit(cache=True, error_model="numpy")
def _output_kernel(t, y, mv, p, s, out):  # pragma: no cover - compiled
    # s = [z0, z1, z2] per joint; out = [z2 (h_hat) per joint, innovation per joint]
    for i in range(2):
        out[i] = s[3 * i + 2]
        out[2 + i] = y[i] - s[3 * i] if p[3] > 0.0 else y[2 + i] - s[3 * i + 1]


@njit(cache=True, error_model="numpy")
def _update_kernel(t, y, tau, mv, p, s, out, dtc):  # pragma: no cover - compiled
    f = nominal_f(mv, y, tau)
    for i in range(2):
        j = 3 * i
        s[j], s[j + 1], s[j + 2] = eso_step(s[j], s[j + 1], s[j + 2], y[i], y[2 + i], f[i],
                                            p[0], p[1], p[2], p[3] > 0.0, dtc)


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

    def params(self, ctx=None) -> np.ndarray:
        return np.array([*self.gains, 1.0 if self.measurement == "position" else 0.0])

    def state_size(self) -> int:
        return 6

    def initial_state(self, ctx) -> np.ndarray:
        x0 = np.asarray(ctx.x0, dtype=float)
        return np.array([x0[0], x0[2], 0.0, x0[1], x0[3], 0.0])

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
