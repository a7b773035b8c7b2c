"""Finite-time estimator of the unknown dynamics (paper eqs. 18-27, SPEC section 3)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from rehabgp._validation import as_array, check_choice, check_int, check_real
from rehabgp.robot import kernels as K

__all__ = ["FiniteTimeEstimator"]

VARIANTS = ("paper", "compensated")
VARIANT_CODES = {"paper": 0, "compensated": 1}


@njit(cache=True)
def _switch(psi, delta):
    """sign(psi), or sat(psi / delta) inside a boundary layer of width delta > 0."""
    if delta > 0.0:
        s = psi / delta
        return 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)
    return 1.0 if psi > 0.0 else (-1.0 if psi < 0.0 else 0.0)


@njit(cache=True)
def _channel(psi, p, kd, nu, eps, expo, delta, variant):
    s = _switch(psi, delta)
    frac = math.copysign(abs(psi) ** expo, psi)
    base = -kd * psi - nu * s - eps * frac
    if variant == 0:
        return base - abs(p) * s - p
    return base


@njit(cache=True)
def fte_output(mv, xi1, xi2, q1, q2, qd1, qd2, kd, nu, eps, expo, delta, variant):
    """Estimator output at one instant.

    Returns ``(hhat1, hhat2, psi1, psi2, p1, p2)`` with ``psi = xi - qd`` and ``p`` the nominal
    drift; the state then advances as ``xi' = hhat + p + M^-1 tau`` for both variants (for the
    paper's variant this is eq. 19, for the compensated one it is its definition).
    """
    p1, p2 = K.drift(mv, q1, q2, qd1, qd2)
    psi1, psi2 = xi1 - qd1, xi2 - qd2
    h1 = _channel(psi1, p1, kd, nu, eps, expo, delta, variant)
    h2 = _channel(psi2, p2, kd, nu, eps, expo, delta, variant)
    return h1, h2, psi1, psi2, p1, p2


class FiniteTimeEstimator:
    """Finite-time estimator of the unknown dynamics h (paper eqs. 19-20).

    With ``psi = xi - qd`` the estimator state error,

    ``xi' = -kd psi - nu sign(psi) - eps sig(psi)^(p0/q0) - |p| sign(psi) + M^-1 tau``

    ``hhat = -kd psi - nu sign(psi) - eps sig(psi)^(p0/q0) - |p| sign(psi) - p``

    so that ``hhat - h = psi'``, and psi reaches zero in finite time when ``nu > ||h||_1``
    (Lemma 1). It runs at the controller rate on the *measured* state, integrated by explicit
    Euler, as it would on the robot's computer.

    Parameters
    ----------
    kd : float
        Linear gain in 1/s (> 0).
    nu : float
        Switching gain in rad/s^2 (> 0); must exceed sup ||h||_1 for the guarantee.
    eps : float
        Gain of the fractional-power term (> 0).
    p0, q0 : int
        Odd positive integers with ``p0 < q0``; the fractional power is ``p0 / q0``.
    variant : {"paper", "compensated"}
        ``"paper"`` is eqs. 19-20 exactly. ``"compensated"`` adds the known drift ``+p`` to
        ``xi'`` so the ``|p| sign(psi)`` term and the ``-p`` in ``hhat`` drop out; its output
        chatters with an amplitude of about ``nu`` instead of ``nu + |p|``.
    boundary_layer : float, optional
        Width ``delta`` (rad/s) of a boundary layer that replaces ``sign(psi)`` by
        ``sat(psi / delta)``; ``None`` keeps the discontinuous sign.
    xi0 : array_like, shape (2,), optional
        Initial estimator state in rad/s; by default the first measured velocity (psi0 = 0).
    """

    def __init__(self, kd: float = 20.0, nu: float = 6.0, eps: float = 5.0, p0: int = 3,
                 q0: int = 5, variant: str = "paper", boundary_layer: float | None = None,
                 xi0=None) -> None:
        self.kd = check_real("kd", kd, low=0.0, low_inclusive=False)
        self.nu = check_real("nu", nu, low=0.0, low_inclusive=False)
        self.eps = check_real("eps", eps, low=0.0, low_inclusive=False)
        self.p0 = check_int("p0", p0, low=1)
        self.q0 = check_int("q0", q0, low=1)
        for name, v in (("p0", self.p0), ("q0", self.q0)):
            if v % 2 == 0:
                raise ValueError(f"{name} must be an odd positive integer, got {v}")
        if self.p0 >= self.q0:
            raise ValueError(f"p0 must be smaller than q0, got p0={self.p0}, q0={self.q0}")
        self.variant = check_choice("variant", variant, VARIANTS)
        if boundary_layer is not None:
            boundary_layer = check_real("boundary_layer", boundary_layer, low=0.0,
                                        low_inclusive=False)
        self.boundary_layer = boundary_layer
        self.xi0 = None if xi0 is None else as_array("xi0", xi0, shape=(2,))

    @property
    def exponent(self) -> float:
        """Fractional power p0 / q0."""
        return self.p0 / self.q0

    @property
    def lyapunov_constants(self) -> tuple[float, float, float]:
        """``(a, b, c)`` of ``V' <= -a V - b V^c`` (eqs. 23-27): a = 2 kd, b = 2^c eps."""
        c = (self.p0 + self.q0) / (2.0 * self.q0)
        return 2.0 * self.kd, 2.0**c * self.eps, c

    def convergence_time_bound(self, psi0) -> float:
        """Lemma 1 bound on the time for psi to reach zero from ``psi0``.

        ``T <= ln(1 + a V0^(1-c) / b) / (a (1 - c))`` with ``V0 = psi0^T psi0 / 2``.

        Parameters
        ----------
        psi0 : array_like, shape (2,)
            Initial estimation error xi(0) - qd(0) in rad/s.

        Returns
        -------
        float
            Bound in s (0 when psi0 = 0). Valid only while ``nu > ||h||_1``.
        """
        psi0 = as_array("psi0", psi0, shape=(2,))
        a, b, c = self.lyapunov_constants
        v0 = 0.5 * float(psi0 @ psi0)
        return math.log1p(a * v0 ** (1.0 - c) / b) / (a * (1.0 - c))

    def chatter_band(self, control_dt: float, p_max: float = 0.0, h_max: float = 0.0) -> float:
        """Half-width of the band in which a discretised estimator keeps |psi| after convergence.

        An explicit-Euler step of length ``dt_c`` moves psi by at most
        ``dt_c * (kd |psi| + nu + eps |psi|^(p0/q0) + s |p| + |h|)``, where ``s`` is 1 for the
        paper's variant and 0 for the compensated one. Once psi has reached zero it cannot leave
        one such step, so the band is ``2 dt_c (nu + s p_max + h_max)`` with a factor 2 covering
        the small linear and fractional terms of the overshoot (which are themselves bounded by
        the band for ``kd dt_c < 1``).

        Parameters
        ----------
        control_dt : float
            Estimator step in s.
        p_max, h_max : float
            Bounds on |p| and |h| along the run, rad/s^2 (per channel).
        """
        control_dt = check_real("control_dt", control_dt, low=0.0, low_inclusive=False)
        s = 1.0 if self.variant == "paper" else 0.0
        return 2.0 * control_dt * (self.nu + s * abs(p_max) + abs(h_max))

    def describe(self) -> dict:
        """JSON-serialisable description for metadata."""
        return {
            "kd": self.kd, "nu": self.nu, "eps": self.eps, "p0": self.p0, "q0": self.q0,
            "variant": self.variant, "boundary_layer": self.boundary_layer,
            "xi0": None if self.xi0 is None else self.xi0.tolist(),
        }

    def __repr__(self) -> str:
        d = self.describe()
        return "FiniteTimeEstimator(" + ", ".join(f"{k}={v!r}" for k, v in d.items()) + ")"

    def _initial_state(self, qd_measured: np.ndarray) -> np.ndarray:
        return np.array(qd_measured if self.xi0 is None else self.xi0, dtype=float)
