"""Feedback-linearisation tracking control with a compensation term (paper eqs. 28-34)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from rehabgp._deprecation import moved_names
from rehabgp._validation import check_real, describe
from rehabgp.control.compensation import (
    GP_FEATURES,
    ConfidentGPCompensation,
    GPCompensation,
    NoCompensation,
    compensation_name,
    make_compensation,
)
from rehabgp.core.components import Controller
from rehabgp.robot import kernels as K
from rehabgp.signals import MultiSine, SampledReference, paper_reference

__all__ = ["GP_FEATURES", "FLParams", "FLSampledParams", "FeedbackLinearization", "ZeroTorque"]


@njit(cache=True, error_model="numpy")
def fl_torque(mv, ref, k1, k2, t, q1, q2, qd1, qd2, comp1, comp2):  # pragma: no cover
    """``tau = M (u - p - hhat)`` with ``u = qdd_d - k1 (q - q_d) - k2 (qd - qd_d)``.

    Since ``-M p = C qd + Q`` this is ``M (u - hhat) + C qd + Q``, evaluated on the nominal model
    ``mv`` at the measured state; ``ref`` is a multi-sine's coefficients.
    """
    r1, rd1, rdd1 = K.multisine(ref, 0, t)
    r2, rd2, rdd2 = K.multisine(ref, 1, t)
    return fl_law(mv, k1, k2, r1, rd1, rdd1, r2, rd2, rdd2, q1, q2, qd1, qd2, comp1, comp2)


@njit(cache=True, error_model="numpy")
def fl_law(mv, k1, k2, r1, rd1, rdd1, r2, rd2, rdd2, q1, q2, qd1, qd2, comp1,
           comp2):  # pragma: no cover - compiled
    """The feedback-linearising torque of :func:`fl_torque` for a given reference sample."""
    u1 = rdd1 - k1 * (q1 - r1) - k2 * (qd1 - rd1)
    u2 = rdd2 - k1 * (q2 - r2) - k2 * (qd2 - rd2)
    m1, m2 = K.mass_times(mv, q2, u1 - comp1, u2 - comp2)
    b1, b2 = K.bias(mv, q1, q2, qd1, qd2)
    return m1 + b1, m2 + b2


class FLParams(NamedTuple):
    """Parameters of :class:`FeedbackLinearization`'s kernel on a :class:`MultiSine`."""

    k1: float  #: position gain [1/s^2]
    k2: float  #: rate gain [1/s]
    reference: np.ndarray  #: the multi-sine's coefficients (:meth:`MultiSine.coeffs`)


class FLSampledParams(NamedTuple):
    """Parameters of :class:`FeedbackLinearization`'s kernel on a :class:`SampledReference`."""

    k1: float  #: position gain [1/s^2]
    k2: float  #: rate gain [1/s]
    grid: np.ndarray  #: ``[t0, step, n_intervals]`` of the reference's pieces
    pieces: np.ndarray  #: the cubic pieces (:meth:`SampledReference.coeffs`)


@njit(cache=True, error_model="numpy")
def _fl_kernel(t, y, c, mv, p, s):  # pragma: no cover - compiled
    return fl_torque(mv, p.reference, p.k1, p.k2, t, y[0], y[1], y[2], y[3], c[0], c[1])


@njit(cache=True, error_model="numpy")
def _cubic(c, i, j, dx, inside):  # pragma: no cover - compiled
    a, b, cc, d = c[i, 0, j], c[i, 1, j], c[i, 2, j], c[i, 3, j]
    y = ((a * dx + b) * dx + cc) * dx + d
    if not inside:
        return y, 0.0, 0.0
    return y, (3.0 * a * dx + 2.0 * b) * dx + cc, 6.0 * a * dx + 2.0 * b


@njit(cache=True, error_model="numpy")
def sampled_reference(grid, c, t):  # pragma: no cover - compiled
    """Value, rate and acceleration of both channels of a :class:`SampledReference` at ``t``:
    its cubic pieces ``c`` on the uniform ``grid = [t0, step, n_intervals]``, held outside."""
    t0, step, n = grid[0], grid[1], int(grid[2])
    u = (t - t0) / step
    inside = 0.0 <= u <= n
    i = min(max(math.floor(u), 0), n - 1)
    dx = min(max(t, t0), t0 + n * step) - (t0 + i * step)
    r1, rd1, rdd1 = _cubic(c, i, 0, dx, inside)
    r2, rd2, rdd2 = _cubic(c, i, 1, dx, inside)
    return r1, rd1, rdd1, r2, rd2, rdd2


@njit(cache=True, error_model="numpy")
def _fl_sampled_kernel(t, y, c, mv, p, s):  # pragma: no cover - compiled
    r1, rd1, rdd1, r2, rd2, rdd2 = sampled_reference(p.grid, p.pieces, t)
    return fl_law(mv, p.k1, p.k2, r1, rd1, rdd1, r2, rd2, rdd2, y[0], y[1], y[2], y[3],
                  c[0], c[1])


@njit(cache=True, error_model="numpy")
def _zero_kernel(t, y, c, mv, p, s):  # pragma: no cover - compiled
    return 0.0, 0.0


class FeedbackLinearization(Controller):
    """Tracking controller ``tau = M(q) (u - p(x) - hhat)`` on the nominal model (SPEC section 6).

    With a perfect ``hhat`` the closed loop is ``e'' + k2 e' + k1 e = 0`` for the tracking error
    ``e = q - q_d``.

    Parameters
    ----------
    k1, k2 : float
        Position and velocity gains in 1/s^2 and 1/s (> 0); the paper uses 30 and 10.
    reference : MultiSine or SampledReference, optional
        Desired trajectory q_d(t) in rad; the paper's eq. 37 by default. A
        :class:`SampledReference` (for example the EMG-derived one) runs its own kernel, which
        evaluates the reference's cubic pieces.
    compensation : {"none", "estimate", "gp", "gp_confident", "gp_online", "oracle"} or Compensation
        Source of ``hhat``: none (0), the estimator's raw output (``"estimate"``, whichever
        estimator runs; needs one in the simulation; ``"fte"``, its name before 0.7.0, is
        deprecated), the GP mean at the current time and measured state (needs ``gp``), that
        mean weighted by the GP's confidence (``gp_confident``, and ``gp_online`` whose model
        learns between segments of a run; see :mod:`rehabgp.control.compensation`), the true
        h (an oracle, for reference only), or any :class:`Compensation` component.
    gp : UniversalKriging, optional
        Fitted two-output GP whose inputs are ``gp_features``; used by the GP compensations.
    gp_features : sequence of str
        GP inputs, a subset of ``("t", "q1", "q2", "qd1", "qd2")`` in the order the GP was
        trained on; ``("t", "q1", "q2")`` by default (SPEC section 4).
    """

    def __init__(self, k1: float = 30.0, k2: float = 10.0,
                 reference: MultiSine | SampledReference | None = None,
                 compensation="none", gp=None, gp_features=("t", "q1", "q2")) -> None:
        self.k1 = check_real("k1", k1, low=0.0, low_inclusive=False)
        self.k2 = check_real("k2", k2, low=0.0, low_inclusive=False)
        if reference is None:
            reference = paper_reference()
        if not isinstance(reference, MultiSine | SampledReference):
            raise TypeError(f"reference must be a MultiSine or a SampledReference, got "
                            f"{describe(reference)}")
        self.reference = reference
        compensation = compensation_name(compensation)
        guarded = isinstance(compensation, str) and compensation in ("gp_confident",
                                                                      "gp_online")
        self.compensation = make_compensation(compensation, gp, gp_features,
                                              **({"gains": (self.k1, self.k2)} if guarded
                                                 else {}))
        if isinstance(self.compensation, ConfidentGPCompensation) and \
                self.compensation.gains != (self.k1, self.k2):
            # the guard's slope margin is a share of the loop's own gains
            raise ValueError(f"compensation {self.compensation.name!r} was built for gains "
                             f"{self.compensation.gains}, the controller has "
                             f"(k1, k2) = {(self.k1, self.k2)}")
        self.gp_features = (self.compensation.features
                            if isinstance(self.compensation, GPCompensation)
                            else tuple(gp_features))

    @property
    def gp(self):
        """The GP of a "gp" compensation, else None."""
        return getattr(self.compensation, "gp", None)

    def kernels(self):
        if isinstance(self.reference, SampledReference):
            return {"torque": _fl_sampled_kernel}
        return {"torque": _fl_kernel}

    def params(self, ctx=None) -> FLParams | FLSampledParams:
        if isinstance(self.reference, SampledReference):
            return FLSampledParams(self.k1, self.k2, *self.reference.coeffs())
        return FLParams(self.k1, self.k2, self.reference.coeffs())

    def to_dict(self) -> dict:
        """JSON-serialisable description for metadata."""
        return {
            "type": "FeedbackLinearization", "k1": self.k1, "k2": self.k2,
            "reference": self.reference.to_dict(), "compensation": self.compensation.name,
            "gp_features": list(self.gp_features),
        }

    def __repr__(self) -> str:
        return (f"FeedbackLinearization(k1={self.k1}, k2={self.k2}, "
                f"compensation={self.compensation.name!r})")


class ZeroTorque(Controller):
    """No control: ``tau = 0`` (the default of :func:`rehabgp.simulate`)."""

    def __init__(self) -> None:
        self.compensation = NoCompensation()

    def kernels(self):
        return {"torque": _zero_kernel}


# moved to rehabgp.control.compensation in 0.2
__getattr__ = moved_names(__name__, "0.5.0", COMPENSATIONS="rehabgp.control.compensation")
