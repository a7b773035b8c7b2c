"""Finite-time estimator of the unknown dynamics (paper eqs. 18-27, SPEC section 3).

The estimator is a :class:`~rehabgp.core.components.Estimator` component: its compiled kernels
run in the simulation loop; its theory (the Lyapunov constants, the Lemma-1 bound, the discrete
chatter band) is here, and the checks of a run built on it are in
:mod:`rehabgp.estimators.diagnostics`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from rehabgp._deprecation import moved_names, renamed_keywords, warn_deprecated
from rehabgp._validation import as_array, check_choice, check_int, check_real
from rehabgp.core.components import Estimator
from rehabgp.core.preflight import check_estimator_step
from rehabgp.core.sensor import JointLimits
from rehabgp.estimators import diagnostics as D
from rehabgp.robot import kernels as K

__all__ = ["FTEParams", "FTEState", "FiniteTimeEstimator"]

VARIANTS = ("paper", "compensated")
VARIANT_CODES = {"paper": 0, "compensated": 1}

#: relative allowance of the chatter band for the second-order effects its first-order
#: derivation leaves out (variation of p, M^-1 tau and h within one tick, and the error of an
#: h_max estimated from local means); the first-order band alone is attained to 0.2 %
BAND_MARGIN = 1.1


@njit(cache=True, error_model="numpy")
def _switch(psi, delta):
    """sign(psi), or sat(psi / delta) inside a boundary layer of width delta > 0."""
    if delta > 0.0:
        s = psi / delta
        return 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)
    return 1.0 if psi > 0.0 else (-1.0 if psi < 0.0 else 0.0)


@njit(cache=True, error_model="numpy")
def _channel(psi, p, kd, nu, eps, expo, delta, variant):
    s = _switch(psi, delta)
    frac = math.copysign(abs(psi) ** expo, psi)
    base = -kd * psi - nu * s - eps * frac
    if variant == 0:
        return base - abs(p) * s - p
    return base


@njit(cache=True, error_model="numpy")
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


class FTEParams(NamedTuple):
    """Parameters of the estimator's kernels."""

    kd: float  #: linear gain, 1/s
    nu: float  #: switching gain, rad/s^2
    eps: float  #: gain of the fractional-power term
    exponent: float  #: fractional power p0 / q0
    delta: float  #: boundary-layer width, rad/s (0: the discontinuous sign)
    variant: int  #: VARIANT_CODES of the variant


class FTEState(NamedTuple):
    """Carried state of the estimator's kernels."""

    xi: np.ndarray  #: (2,) the estimator's state, rad/s
    drift: np.ndarray  #: (2,) the nominal drift p of the last output, kept for the update


@njit(cache=True, error_model="numpy")
def _output_kernel(t, y, mv, p, s, out):  # pragma: no cover - compiled
    h1, h2, ps1, ps2, p1, p2 = fte_output(mv, s.xi[0], s.xi[1], y[0], y[1], y[2], y[3], p.kd,
                                          p.nu, p.eps, p.exponent, p.delta, p.variant)
    out[0], out[1], out[2], out[3] = h1, h2, ps1, ps2
    s.drift[0], s.drift[1] = p1, p2


@njit(cache=True, error_model="numpy")
def _update_kernel(t, y, tau, mv, p, s, out, dtc):  # pragma: no cover - compiled
    # xi' = hhat + p + M^-1 tau for both variants, explicit Euler at the control rate
    m1, m2 = K.solve_mass(mv, y[1], tau[0], tau[1])
    s.xi[0] += dtc * (out[0] + s.drift[0] + m1)
    s.xi[1] += dtc * (out[1] + s.drift[1] + m2)


class FiniteTimeEstimator(Estimator):
    """Finite-time estimator of the unknown dynamics h (paper eqs. 19-20).

    With ``psi = xi - qd`` the estimator state error,

    ``xi' = -kd psi - nu sign(psi) - eps sig(psi)^(p0/q0) - |p| sign(psi) + M^-1 tau``

    ``hhat = -kd psi - nu sign(psi) - eps sig(psi)^(p0/q0) - |p| sign(psi) - p``

    so that ``hhat - h = psi'``, and psi reaches zero in finite time when ``nu > ||h||_1``
    (Lemma 1). It runs at the controller rate on the *measured* state, integrated by explicit
    Euler, as it would on the robot's computer.

    Default gains (``kd=20, nu=6, eps=5, power=(3, 5)``), chosen for the paper's examples on the
    default robot at a 1 kHz estimator rate:

    * ``nu = 6`` rad/s^2: the sliding condition needs ``nu > sup ||h||_1``. Along the paper's
      closed-loop runs sup ||h||_1 is 1.14 (eq. 35) and 0.56 (eq. 36) rad/s^2; over the whole
      configuration space ``||Jp(q) f(t)||_1`` reaches 2.58 (eq. 35) and 1.45 (eq. 36). 6 keeps
      a margin of 2.3 over the worst configuration (room for model error, which the estimator
      sees as part of h) while the chatter, which grows with ``nu``, stays moderate.
    * ``kd = 20`` 1/s: the linear gain sets the convergence rate (Lemma-1 bound 0.2 s for
      ``|psi0| = 1`` rad/s) and ``kd * dt_c = 0.02`` is far below the explicit-Euler limit 1,
      so the linear term never overshoots.
    * ``eps = 5``, ``p0/q0 = 3/5`` (``c = 0.8``): the fractional term gives the finite time;
      its own discrete limit cycle ``(dt_c eps)^(1/(1 - p0/q0))`` is 1e-7 rad/s at 1 kHz.

    Parameters
    ----------
    kd : float
        Linear gain in 1/s (> 0).
    nu : float
        Switching gain in rad/s^2 (> 0); must exceed sup ||h||_1 for the guarantee.
    eps : float
        Gain of the fractional-power term (> 0).
    power : pair of int
        ``(p0, q0)``, odd positive integers with ``p0 < q0``; the fractional power is
        ``p0 / q0`` (the paper's symbols; one argument so that ``q0`` does not collide with the
        initial joint angles of :func:`rehabgp.simulate`).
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

    # 0.1 spelling: p0=, q0= (``power=(p0, q0)`` since 0.2)
    @renamed_keywords("0.5.0", p0=("power", 0), q0=("power", 1))
    def __init__(self, kd: float = 20.0, nu: float = 6.0, eps: float = 5.0, power=(3, 5),
                 variant: str = "paper", boundary_layer: float | None = None,
                 xi0=None) -> None:
        self.kd = check_real("kd", kd, low=0.0, low_inclusive=False)
        self.nu = check_real("nu", nu, low=0.0, low_inclusive=False)
        self.eps = check_real("eps", eps, low=0.0, low_inclusive=False)
        if not isinstance(power, tuple | list) or len(power) != 2:
            raise TypeError(f"power must be a pair (p0, q0) of odd integers, got {power!r}")
        p0 = check_int("power[0] (p0)", power[0], low=1)
        q0 = check_int("power[1] (q0)", power[1], low=1)
        for name, v in (("power[0] (p0)", p0), ("power[1] (q0)", q0)):
            if v % 2 == 0:
                raise ValueError(f"{name} must be an odd positive integer, got {v}")
        if p0 >= q0:
            raise ValueError(f"power must have p0 < q0, got power=({p0}, {q0})")
        self.power = (p0, q0)
        self.variant = check_choice("variant", variant, VARIANTS)
        if boundary_layer is not None:
            boundary_layer = check_real("boundary_layer", boundary_layer, low=0.0,
                                        low_inclusive=False)
        self.boundary_layer = boundary_layer
        self.xi0 = None if xi0 is None else as_array("xi0", xi0, shape=(2,))

    @classmethod
    def from_dict(cls, data: dict) -> FiniteTimeEstimator:
        """Inverse of :meth:`to_dict` (for example ``result.metadata["estimator"]``)."""
        if not isinstance(data, dict):
            raise TypeError(f"estimator data must be a dict, got {type(data).__name__}")
        data = {k: v for k, v in data.items() if k != "type"}
        if isinstance(data.get("power"), list):
            data["power"] = tuple(data["power"])
        return cls(**data)

    @classmethod
    def of_result(cls, result) -> FiniteTimeEstimator:
        """The estimator that ran in ``result`` (from its metadata)."""
        est = result.estimator
        if not isinstance(est, cls):
            raise ValueError(f"result was not run with a {cls.__name__}, got "
                             f"{type(est).__name__}")
        return est

    # --- component interface ---------------------------------------------------------------
    def kernels(self):
        return {"output": _output_kernel, "update": _update_kernel}

    def params(self, ctx=None) -> FTEParams:
        return FTEParams(self.kd, self.nu, self.eps, self.exponent, self.boundary_layer or 0.0,
                         VARIANT_CODES[self.variant])

    def initial_state(self, ctx) -> FTEState:
        # xi0 defaults to the first (noise-free) velocity, so that psi0 = 0
        xi = ctx.x0[2:] if self.xi0 is None else self.xi0
        return FTEState(xi=np.array([xi[0], xi[1]], dtype=float), drift=np.zeros(2))

    def check_discretisation(self, control_dt: float, *, qd_max: float | None = None,
                             names: dict | None = None) -> None:
        """The explicit-Euler conditions of :func:`rehabgp.core.preflight.check_estimator_step`:
        ``kd dt < 2`` (warned from 1) and a switching step ``nu dt`` below a tenth of the
        joint-rate envelope ``qd_max`` (rad/s; the default joint limits' when None)."""
        names = {"kd": "kd", "nu": "nu", "control_dt": "control_dt", **(names or {})}
        check_estimator_step(self.kd, self.nu, control_dt, names,
                             JointLimits().qd_max[0] if qd_max is None else qd_max)

    def planned_bound(self, control_dt: float, qd0=None) -> float:
        """Lemma-1 bound from the planned initial error ``xi0 - qd0`` (0 when ``xi0`` is the
        first measured rate), s."""
        if self.xi0 is None:
            return self.convergence_time_bound(np.zeros(2))
        qd0 = np.zeros(2) if qd0 is None else as_array("qd0", qd0, shape=(2,))
        return self.convergence_time_bound(self.xi0 - qd0)

    def convergence_bound(self, result) -> float:
        """Lemma-1 bound for a run, from its first logged error ``result.psi[0]``, in s."""
        return self.run_convergence_bound(result)

    def diagnose(self, result, warn: bool = True, stacklevel: int = 2) -> dict:
        """The sliding-condition check of the run (:func:`check_sliding_condition`)."""
        return D.check_sliding_condition(result, self, warn=warn, stacklevel=stacklevel + 1)

    def run_chatter_band(self, result, window: float = D.LOCAL_MEAN_WINDOW) -> float:
        """:func:`rehabgp.estimators.diagnostics.run_chatter_band` of a run of this estimator."""
        return D.run_chatter_band(self, result, window)

    def observed_convergence_time(self, result, band: float | None = None) -> float:
        """:func:`rehabgp.estimators.diagnostics.observed_convergence_time` of a run."""
        return D.observed_convergence_time(self, result, band)

    @property
    def exponent(self) -> float:
        """Fractional power p0 / q0."""
        return self.power[0] / self.power[1]

    @property
    def lyapunov_constants(self) -> tuple[float, float, float]:
        """``(a, b, c)`` of ``V' <= -a V - b V^c`` (eqs. 23-27): a = 2 kd, b = 2^c eps."""
        p0, q0 = self.power
        c = (p0 + q0) / (2.0 * q0)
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

    def run_convergence_bound(self, result) -> float:
        """Lemma-1 bound for a run, from its first logged error ``result.psi[0]``, in s.

        Measured from the start of the run (``result.t[0]``).
        """
        D.require_estimator(result)
        return self.convergence_time_bound(result.psi[0])

    def chatter_band(self, control_dt: float, p_max: float = 0.0, h_max: float = 0.0,
                     noise: float = 0.0) -> float:
        """Half-width of the band in which the discretised estimator keeps |psi_i| after
        convergence.

        Derivation, per channel, for explicit Euler with step ``dt_c`` on a noise-free
        measurement. Write ``G = nu + s |p|`` for the switching gain and ``g = s p + h`` for what
        it has to dominate (``s`` is 1 for the paper's variant, 0 for the compensated one);
        the sliding condition makes ``G - |g| >= nu - |h| > 0``. One step is

        ``psi+ = psi (1 - kd dt_c) - dt_c eps sig(psi)^(p0/q0) - dt_c (G sign(psi) + g)``.

        For ``kd dt_c <= 1`` the first term keeps the sign of psi, the fractional term can
        overshoot zero by at most ``F = (dt_c eps)^(1 / (1 - p0/q0))`` (minimum of
        ``x - dt_c eps x^e`` over x > 0), and the switching term moves psi towards zero by at
        least ``dt_c (G - |g|) > 0`` and overshoots by at most ``dt_c (G + |g|)``. Hence the
        band ``B = dt_c (G + |g|) + F <= dt_c (nu + 2 s p_max + h_max) + F`` is invariant and
        reached from any psi: a step from inside stays inside and a step from outside moves
        towards it. (For ``1 < kd dt_c < 2`` the linear term overshoots by a factor
        ``kd dt_c - 1`` and the band grows by ``1 / (2 - kd dt_c)``; from ``kd dt_c >= 2``
        explicit Euler is unstable and the band is infinite.) The band is attained: on the
        paper's examples the largest post-convergence |psi| reaches it to within 0.2 %, so the
        returned band is ``BAND_MARGIN = 1.1`` times it, to cover what the first-order
        argument leaves out (p, M^-1 tau and h vary within a tick, by ``O(dt_c^2)`` per step,
        and ``h_max`` is itself an estimate when computed from a run).

        With a boundary layer ``delta`` the law is linear inside ``|psi| < delta``, where a
        step cannot take |psi| beyond ``max(delta + dt_c |g|, B)``, so that is the band.

        Measurement noise ``n`` on qd enters psi directly and moves each step by
        ``n_k - n_(k+1)``, so the band widens by ``2 noise`` (``noise`` bounding one sample);
        this is an approximation valid while ``noise`` is small against ``dt_c (nu - |h|)``.
        Noise on q, which perturbs p, is neglected.

        Parameters
        ----------
        control_dt : float
            Estimator step in s (> 0).
        p_max, h_max : float
            Bounds on |p_i| and |h_i| along the run, rad/s^2 (largest over both channels).
        noise : float
            Bound on one sample of the measured-velocity error, rad/s.

        Returns
        -------
        float
            Band half-width in rad/s.
        """
        dtc = check_real("control_dt", control_dt, low=0.0, low_inclusive=False)
        p_max = check_real("p_max", p_max, low=0.0)
        h_max = check_real("h_max", h_max, low=0.0)
        noise = check_real("noise", noise, low=0.0)
        s = 1.0 if self.variant == "paper" else 0.0
        lin = self.kd * dtc
        if lin >= 2.0:
            return math.inf
        frac = (dtc * self.eps) ** (1.0 / (1.0 - self.exponent))
        band = (dtc * (self.nu + 2.0 * s * p_max + h_max) + frac) / min(1.0, 2.0 - lin)
        if self.boundary_layer is not None:
            band = max(band, self.boundary_layer + dtc * (s * p_max + h_max))
        return BAND_MARGIN * band + 2.0 * noise

    @property
    def p0(self) -> int:
        """Deprecated (0.1): ``power[0]``."""
        warn_deprecated("FiniteTimeEstimator.p0", "power[0]", "0.5.0")
        return self.power[0]

    @property
    def q0(self) -> int:
        """Deprecated (0.1): ``power[1]``."""
        warn_deprecated("FiniteTimeEstimator.q0", "power[1]", "0.5.0")
        return self.power[1]

    def to_dict(self) -> dict:
        """JSON-serialisable description for metadata."""
        return {
            "type": "FiniteTimeEstimator",
            "kd": self.kd, "nu": self.nu, "eps": self.eps, "power": list(self.power),
            "variant": self.variant, "boundary_layer": self.boundary_layer,
            "xi0": None if self.xi0 is None else self.xi0.tolist(),
        }

    def __repr__(self) -> str:
        d = self.to_dict()
        return "FiniteTimeEstimator(" + ", ".join(f"{k}={v!r}" for k, v in d.items()) + ")"


# moved to rehabgp.estimators.diagnostics in 0.2
__getattr__ = moved_names(__name__, "0.5.0",
                          SlidingConditionWarning="rehabgp.estimators.diagnostics",
                          check_sliding_condition="rehabgp.estimators.diagnostics")
