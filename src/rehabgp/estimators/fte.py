"""Finite-time estimator of the unknown dynamics (paper eqs. 18-27, SPEC section 3).

Besides the estimator itself this module answers the questions a user of a run has to ask
before trusting its output: when did psi converge (:meth:`FiniteTimeEstimator.observed_
convergence_time`, against the Lemma-1 bound :meth:`FiniteTimeEstimator.convergence_time_bound`),
how far does the discretised estimator chatter (:meth:`FiniteTimeEstimator.chatter_band`), and
does the run satisfy the sliding condition ``nu > ||h||_1`` on which the guarantee rests
(:func:`check_sliding_condition`). None of them looks at the true h: they use only what the
robot's computer has, the measured state, the nominal model and the estimator output.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from numba import njit

from rehabgp._validation import as_array, check_choice, check_int, check_real
from rehabgp.estimators.sampling import moving_average
from rehabgp.robot import kernels as K

__all__ = ["FiniteTimeEstimator", "SlidingConditionWarning", "check_sliding_condition"]

VARIANTS = ("paper", "compensated")
VARIANT_CODES = {"paper": 0, "compensated": 1}

#: default length in s of the local mean of h_hat used to estimate h from a run (see
#: :func:`check_sliding_condition`)
LOCAL_MEAN_WINDOW = 0.2

#: number of noise standard deviations taken as the bound on one noise sample
NOISE_SIGMAS = 4.0

#: relative allowance of the chatter band for the second-order effects its first-order
#: derivation leaves out (variation of p, M^-1 tau and h within one tick, and the error of an
#: h_max estimated from local means); the first-order band alone is attained to 0.2 %
BAND_MARGIN = 1.1


class SlidingConditionWarning(RuntimeWarning):
    """The run does not satisfy ``nu > ||h||_1`` or psi did not converge: no guarantee."""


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


@njit(cache=True)
def _drift_rows(mv, y):
    out = np.empty((y.shape[0], 2))
    for k in range(y.shape[0]):
        out[k, 0], out[k, 1] = K.drift(mv, y[k, 0], y[k, 1], y[k, 2], y[k, 3])
    return out


def nominal_drift(result) -> np.ndarray:
    """Nominal drift ``p = M^-1 (-C qd - Q)`` along the *measured* state of a run, shape (n, 2).

    This is the ``p`` the estimator used at each logged tick (the nominal model of
    ``result.metadata["params"]``), in rad/s^2.
    """
    from rehabgp.robot.params import RobotParams

    mv = RobotParams.from_dict(result.metadata["params"]).packed()
    return _drift_rows(mv, np.ascontiguousarray(result.y))


def _require_estimator(result) -> dict:
    meta = getattr(result, "metadata", None)
    if not isinstance(meta, dict) or not meta.get("estimator"):
        raise ValueError("result has no estimator output: run simulate(..., estimator=...)")
    if len(result) == 0:
        raise ValueError("result has no logged ticks")
    return meta


def _noise_bound(meta: dict) -> float:
    """Bound on one sample of the velocity measurement error: 4 sigma plus half a step."""
    sensor = meta.get("sensor") or {}
    std = np.asarray(sensor.get("noise_qd", (0.0, 0.0)), dtype=float)
    res = np.asarray(sensor.get("resolution_qd", (0.0, 0.0)), dtype=float)
    return float(np.max(NOISE_SIGMAS * std + 0.5 * res))


class FiniteTimeEstimator:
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
        return cls(**data)

    @classmethod
    def of_result(cls, result) -> FiniteTimeEstimator:
        """The estimator that ran in ``result`` (from its metadata)."""
        return cls.from_dict(_require_estimator(result)["estimator"])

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
        _require_estimator(result)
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

    def run_chatter_band(self, result, window: float = LOCAL_MEAN_WINDOW) -> float:
        """The :meth:`chatter_band` of a run, from what the robot's computer knows.

        ``p_max`` is the largest |p_i| of the nominal model along the logged *measured* state;
        ``h_max`` the largest |local mean of h_hat_i| over ``window`` s after the Lemma-1
        bound (``nu`` when there is no such mean, a valid bound under the sliding condition;
        see :func:`check_sliding_condition`); ``noise`` is 4 standard deviations plus half a
        quantisation step of the velocity sensor. The true h is not used.
        """
        meta = _require_estimator(result)
        p_max = float(np.max(np.abs(nominal_drift(result))))
        hbar = _local_mean(result, self.run_convergence_bound(result), window)
        h_max = float(np.max(np.abs(hbar))) if hbar.shape[0] else self.nu
        return self.chatter_band(meta["control_dt"], p_max, h_max, _noise_bound(meta))

    def observed_convergence_time(self, result, band: float | None = None) -> float:
        """Time from the start of the run after which ``max_i |psi_i|`` stays inside the band.

        Parameters
        ----------
        result : SimulationResult
            A run of this estimator (psi logged; with ``log_every > 1`` only logged ticks
            are seen).
        band : float, optional
            Band half-width in rad/s; :meth:`run_chatter_band` by default.

        Returns
        -------
        float
            ``t_k - t_0`` for the first logged tick ``k`` from which every logged ``|psi_i|`` is
            ``<= band`` (0 if that holds from the start), directly comparable with
            :meth:`convergence_time_bound`; ``inf`` if psi is outside the band at the last
            logged tick (never converged, or left the band again).
        """
        _require_estimator(result)
        band = self.run_chatter_band(result) if band is None else check_real(
            "band", band, low=0.0, allow_inf=True)
        outside = np.flatnonzero(np.max(np.abs(result.psi), axis=1) > band)
        t = result.t
        if outside.size == 0:
            return 0.0
        last = int(outside[-1])
        if last == t.shape[0] - 1:
            return math.inf
        return float(t[last + 1] - t[0])

    def to_dict(self) -> dict:
        """JSON-serialisable description for metadata."""
        return {
            "kd": self.kd, "nu": self.nu, "eps": self.eps, "power": list(self.power),
            "variant": self.variant, "boundary_layer": self.boundary_layer,
            "xi0": None if self.xi0 is None else self.xi0.tolist(),
        }

    def __repr__(self) -> str:
        d = self.to_dict()
        return "FiniteTimeEstimator(" + ", ".join(f"{k}={v!r}" for k, v in d.items()) + ")"

    def _initial_state(self, qd_measured: np.ndarray) -> np.ndarray:
        return np.array(qd_measured if self.xi0 is None else self.xi0, dtype=float)


def _local_mean(result, after: float, window: float) -> np.ndarray:
    """Sliding means of h_hat over ``window`` s, for windows starting ``after`` s into the run.

    Uses the full-rate log when every tick was logged, otherwise the sampler's window averages;
    with neither it returns nothing, since the mean of a decimated switching signal aliases.
    Returns shape (m, 2), possibly m = 0.
    """
    meta = result.metadata
    t = result.t - result.t[0]
    step = meta["control_dt"]
    values = result.h_hat
    if meta.get("log_every", 1) > 1:
        if result.samples is None or not len(result.samples):
            return np.zeros((0, 2))
        rate = meta["sampler"]["rate"]
        step = 1.0 / rate
        t = result.samples[:, 0] - result.t[0] - 0.5 * (1.0 / rate - meta["control_dt"])
        values = result.samples[:, 5:7]
    n_win = max(1, round(window / step))
    keep = t >= after - 1e-9 * step
    values = values[keep]
    if values.shape[0] < n_win:
        return np.zeros((0, 2))
    return moving_average(values, n_win)


def check_sliding_condition(result, estimator: FiniteTimeEstimator | None = None,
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
        The estimator that ran; rebuilt from ``result.metadata`` when omitted.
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
    meta = _require_estimator(result)
    est = FiniteTimeEstimator.of_result(result) if estimator is None else estimator
    if not isinstance(est, FiniteTimeEstimator):
        raise TypeError(f"estimator must be a FiniteTimeEstimator, got {type(est).__name__}")
    window = check_real("window", window, low=0.0, low_inclusive=False)
    bound = est.run_convergence_bound(result)
    hbar = _local_mean(result, bound, window)
    out = {"checked": hbar.shape[0] > 0, "nu": est.nu, "window": window, "bound": bound}
    p_max = float(np.max(np.abs(nominal_drift(result))))
    if not out["checked"]:
        out.update(satisfied=True, converged=math.nan, h_l1_max=math.nan,
                   h_abs_max=[math.nan, math.nan], resolution=math.nan,
                   band=est.chatter_band(meta["control_dt"], p_max, est.nu, _noise_bound(meta)),
                   observed_time=math.nan)
        return out
    h_abs = np.max(np.abs(hbar), axis=0)
    h_l1 = float(np.max(np.sum(np.abs(hbar), axis=1)))
    band = est.chatter_band(meta["control_dt"], p_max, float(np.max(h_abs)), _noise_bound(meta))
    t_obs = est.observed_convergence_time(result, band)
    tick = meta["control_dt"] * meta.get("log_every", 1)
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
