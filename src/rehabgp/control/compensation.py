"""Compensation sources: where the controller's estimate of h comes from.

Each is a :class:`~rehabgp.sim.components.Compensation` component whose ``value`` kernel fills
``out = [c1, c2, std1, std2]`` at every control tick: nothing, the estimator's raw output, the
learned GP's mean at the measured state (through its allocation-free compiled predictor), or the
true h (an oracle, for reference only).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from rehabgp._validation import check_choice
from rehabgp.gp.fast import predict_mean_point
from rehabgp.sim.components import Compensation

__all__ = [
    "COMPENSATIONS",
    "GP_FEATURES",
    "EstimatorCompensation",
    "GPCompensation",
    "NoCompensation",
    "OracleCompensation",
    "make_compensation",
]

#: inputs a GP compensation can be evaluated on: time and the measured state
GP_FEATURES = ("t", "q1", "q2", "qd1", "qd2")


@njit(cache=True, error_model="numpy")
def _none_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    out[0], out[1], out[2], out[3] = 0.0, 0.0, math.nan, math.nan


@njit(cache=True, error_model="numpy")
def _estimator_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    out[0], out[1], out[2], out[3] = est[0], est[1], math.nan, math.nan


@njit(cache=True, error_model="numpy")
def _oracle_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    out[0], out[1], out[2], out[3] = h[0], h[1], 0.0, 0.0


@njit(cache=True, error_model="numpy")
def _gp_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    feat, Xs, x_shift, x_scale, omega, alpha, beta, trend, y_shift, y_scale = p
    d = feat.shape[0]
    z = s[:d]
    for j in range(d):
        z[j] = t if feat[j] == 0 else y[feat[j] - 1]
    res = s[d:d + 2]
    predict_mean_point(z, Xs, x_shift, x_scale, omega, alpha, beta, trend, y_shift, y_scale,
                       res)
    out[0], out[1], out[2], out[3] = res[0], res[1], math.nan, math.nan


class NoCompensation(Compensation):
    """No compensation: ``c = 0``."""

    name = "none"

    def kernels(self):
        return {"value": _none_value}


class EstimatorCompensation(Compensation):
    """The estimator's raw output ``h_hat`` (needs an estimator in the loop)."""

    name = "fte"
    needs_estimator = True

    def kernels(self):
        return {"value": _estimator_value}


class OracleCompensation(Compensation):
    """The true h at the tick (a reference that no real controller has)."""

    name = "oracle"

    def kernels(self):
        return {"value": _oracle_value}


class GPCompensation(Compensation):
    """The GP mean at the current time and measured state.

    Parameters
    ----------
    gp : UniversalKriging
        Fitted two-output GP whose inputs are ``features``.
    features : sequence of str
        GP inputs from :data:`GP_FEATURES`, in the order the GP was trained on.
    """

    name = "gp"

    def __init__(self, gp, features=("t", "q1", "q2")) -> None:
        features = tuple(features)
        for f in features:
            check_choice("gp_features entry", f, GP_FEATURES)
        if not features or len(set(features)) != len(features):
            raise ValueError(f"gp_features must be distinct names, got {features}")
        if gp is None:
            raise ValueError("compensation='gp' needs a fitted gp")
        arrays = gp.compiled_arrays()
        d, n_out = arrays[0].shape[1], arrays[3].shape[0]
        if d != len(features):
            raise ValueError(f"gp was trained on {d} input(s) but gp_features has "
                             f"{len(features)}: {features}")
        if n_out != 2:
            raise ValueError(f"gp must have 2 outputs, got {n_out}")
        self.gp = gp
        self.features = features
        self._arrays = arrays

    def kernels(self):
        return {"value": _gp_value}

    def params(self, ctx=None):
        feat = np.array([GP_FEATURES.index(f) for f in self.features], dtype=np.int64)
        return (feat, *self._arrays)

    def state_size(self) -> int:
        return len(self.features) + 2  # scratch: the input point and the two means

    def to_dict(self) -> dict:
        return {"type": "GPCompensation", "name": "gp", "features": list(self.features)}


#: registry of the compensation names accepted by FeedbackLinearization and the config
COMPENSATIONS = {"none": NoCompensation, "fte": EstimatorCompensation, "gp": GPCompensation,
                 "oracle": OracleCompensation}


def make_compensation(spec, gp=None, features=("t", "q1", "q2")) -> Compensation:
    """A :class:`Compensation` from a component or a name of :data:`COMPENSATIONS`."""
    if isinstance(spec, Compensation):
        return spec
    name = check_choice("compensation", spec, tuple(COMPENSATIONS))
    if name == "gp":
        return GPCompensation(gp, features)
    return COMPENSATIONS[name]()
