"""Feedback-linearisation tracking control with a compensation term (paper eqs. 28-34)."""

from __future__ import annotations

from numba import njit

from rehabgp._validation import check_choice, check_real
from rehabgp.robot import kernels as K
from rehabgp.signals import MultiSine, paper_reference

__all__ = ["COMPENSATIONS", "FeedbackLinearization"]

COMPENSATIONS = ("none", "fte", "gp", "oracle")
COMPENSATION_CODES = {name: i for i, name in enumerate(COMPENSATIONS)}
GP_FEATURES = ("t", "q1", "q2", "qd1", "qd2")


@njit(cache=True)
def fl_torque(mv, ref, k1, k2, t, q1, q2, qd1, qd2, comp1, comp2):
    """``tau = M (u - p - hhat)`` with ``u = qdd_d - k1 (q - q_d) - k2 (qd - qd_d)``.

    Since ``-M p = C qd + Q`` this is ``M (u - hhat) + C qd + Q``, evaluated on the nominal model
    ``mv`` at the measured state.
    """
    r1, rd1, rdd1 = K.multisine(ref, 0, t)
    r2, rd2, rdd2 = K.multisine(ref, 1, t)
    u1 = rdd1 - k1 * (q1 - r1) - k2 * (qd1 - rd1)
    u2 = rdd2 - k1 * (q2 - r2) - k2 * (qd2 - rd2)
    m1, m2 = K.mass_times(mv, q2, u1 - comp1, u2 - comp2)
    b1, b2 = K.bias(mv, q1, q2, qd1, qd2)
    return m1 + b1, m2 + b2


class FeedbackLinearization:
    """Tracking controller ``tau = M(q) (u - p(x) - hhat)`` on the nominal model (SPEC section 6).

    With a perfect ``hhat`` the closed loop is ``e'' + k2 e' + k1 e = 0`` for the tracking error
    ``e = q - q_d``.

    Parameters
    ----------
    k1, k2 : float
        Position and velocity gains in 1/s^2 and 1/s (> 0); the paper uses 30 and 10.
    reference : MultiSine, optional
        Desired trajectory q_d(t) in rad; the paper's eq. 37 by default.
    compensation : {"none", "fte", "gp", "oracle"}
        Source of ``hhat``: none (0), the finite-time estimator's raw output (needs an
        estimator in the simulation), the GP mean at the current time and measured state (needs
        ``gp``), or the true h (an oracle, for reference only).
    gp : UniversalKriging, optional
        Fitted two-output GP whose inputs are ``gp_features``; used when compensation is "gp".
    gp_features : sequence of str
        GP inputs, a subset of ``("t", "q1", "q2", "qd1", "qd2")`` in the order the GP was
        trained on; ``("t", "q1", "q2")`` by default (SPEC section 4).
    """

    def __init__(self, k1: float = 30.0, k2: float = 10.0, reference: MultiSine | None = None,
                 compensation: str = "none", gp=None, gp_features=("t", "q1", "q2")) -> None:
        self.k1 = check_real("k1", k1, low=0.0, low_inclusive=False)
        self.k2 = check_real("k2", k2, low=0.0, low_inclusive=False)
        if reference is None:
            reference = paper_reference()
        if not isinstance(reference, MultiSine):
            raise TypeError(f"reference must be a MultiSine, got {type(reference).__name__}")
        self.reference = reference
        self.compensation = check_choice("compensation", compensation, COMPENSATIONS)
        features = tuple(gp_features)
        for f in features:
            check_choice("gp_features entry", f, GP_FEATURES)
        if not features or len(set(features)) != len(features):
            raise ValueError(f"gp_features must be distinct names, got {features}")
        self.gp_features = features
        if self.compensation == "gp":
            if gp is None:
                raise ValueError("compensation='gp' needs a fitted gp")
            arrays = gp.compiled_arrays()
            d = arrays[0].shape[1]
            if d != len(features):
                raise ValueError(
                    f"gp was trained on {d} input(s) but gp_features has {len(features)}: "
                    f"{features}"
                )
            if arrays[3].shape[0] != 2:
                raise ValueError(f"gp must have 2 outputs, got {arrays[3].shape[0]}")
        self.gp = gp

    def to_dict(self) -> dict:
        """JSON-serialisable description for metadata."""
        return {
            "type": "FeedbackLinearization", "k1": self.k1, "k2": self.k2,
            "reference": self.reference.to_dict(), "compensation": self.compensation,
            "gp_features": list(self.gp_features),
        }

    def __repr__(self) -> str:
        return (f"FeedbackLinearization(k1={self.k1}, k2={self.k2}, "
                f"compensation={self.compensation!r})")
