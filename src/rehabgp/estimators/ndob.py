"""Nonlinear disturbance observer of h (SPEC section 8).

Chen, Ballance, Gawthrop, O'Reilly, "A nonlinear disturbance observer for robotic manipulators",
IEEE TIE 47(4), 2000; Chen, "Disturbance observer based control for nonlinear systems", IEEE/ASME
TMech 9(4), 2004.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from rehabgp.estimators._common import FirstOrderObserver, nominal_f

__all__ = ["DisturbanceObserver"]


@njit(cache=True, error_model="numpy")
def _output_kernel(t, y, mv, p, s, out):  # pragma: no cover - compiled
    # s: the observer's z (2,); h_hat = z + g qd
    out[0], out[1] = s[0] + p.gain * y[2], s[1] + p.gain * y[3]
    out[2], out[3] = np.nan, np.nan


@njit(cache=True, error_model="numpy")
def _update_kernel(t, y, tau, mv, p, s, out, dtc):  # pragma: no cover - compiled
    # z' = -g z - g (g qd + f) = -g (h_hat + f)
    f1, f2 = nominal_f(mv, y, tau)
    s[0] -= dtc * p.gain * (out[0] + f1)
    s[1] -= dtc * p.gain * (out[1] + f2)


class DisturbanceObserver(FirstOrderObserver):
    """Nonlinear disturbance observer (Chen et al. 2000) with the linear choice ``p(x2) = g x2``.

    ``h_hat = z + g qd``,   ``z' = -g z - g (g qd + f)``,   ``f = M^-1 (tau - C qd - Q)``,

    so that ``h_hat' = g (qd' - f - h_hat) = g (h - h_hat)``: ``h_hat`` is ``h`` through a
    first-order lag of bandwidth ``g`` (1/s). On a constant ``h`` from ``h_hat(0) = 0`` the
    estimate is ``h (1 - exp(-g t))``; on a ramp of slope ``b`` it lags by ``b / g``. Explicit
    Euler at the control period multiplies the error by ``1 - g dt`` per tick: stable for
    ``g dt < 2``, monotone for ``g dt < 1``. Measurement noise on qd reaches ``h_hat``
    multiplied by ``g``.

    Parameters
    ----------
    gain : float
        The observer bandwidth ``g`` in 1/s (> 0); see :class:`FirstOrderObserver`.
    """

    def kernels(self):
        return {"output": _output_kernel, "update": _update_kernel}

    def initial_state(self, ctx) -> np.ndarray:
        return -self.gain * np.asarray(ctx.x0[2:], dtype=float)  # h_hat(0) = 0
