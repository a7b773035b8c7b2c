"""Compensation sources: where the controller's estimate of h comes from.

Each is a :class:`~rehabgp.sim.components.Compensation` component whose ``value`` kernel fills
``out = [c1, c2, std1, std2]`` at every control tick: nothing, the estimator's raw output, the
learned GP's mean at the measured state (through its allocation-free compiled predictor), or the
true h (an oracle, for reference only).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from rehabgp._validation import check_choice, describe
from rehabgp.gp.point import PointModel, point_mean, point_mean_std, point_workspace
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
def gp_point(t, y, p, s):  # pragma: no cover - compiled
    """GP mean (and std when ``p.with_std``) at the tick's input; returns (mean, std) views.

    ``s`` is the scratch laid out by :meth:`GPCompensation.state_size`: the input point, the
    predictor's workspace, the two means and the two stds.
    """
    feat, model = p.features, p.model
    d, nw = feat.shape[0], p.n_work
    z, work = s[:d], s[d:d + nw]
    mean, std = s[d + nw:d + nw + 2], s[d + nw + 2:d + nw + 4]
    for j in range(d):
        z[j] = t if feat[j] == 0 else y[feat[j] - 1]
    if p.with_std:
        point_mean_std(model, z, work, mean, std)
    else:
        point_mean(model, z, work, mean)
        std[0], std[1] = math.nan, math.nan
    return mean, std


@njit(cache=True, error_model="numpy")
def _gp_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    mean, std = gp_point(t, y, p, s)
    out[0], out[1], out[2], out[3] = mean[0], mean[1], std[0], std[1]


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


class GPParams(NamedTuple):
    """Parameters of a GP compensation kernel."""

    features: np.ndarray  #: (d,) int64: 0 for t, 1..4 for the measured q1, q2, qd1, qd2
    model: PointModel
    n_work: int  #: size of the predictor's workspace
    with_std: bool  #: also evaluate the predictive std (O(n^2) exact, O(m^2) sparse)


class GPCompensation(Compensation):
    """The GP mean at the current time and measured state, through the compiled predictor.

    Parameters
    ----------
    gp : UniversalKriging or SparseUniversalKriging
        Fitted two-output GP whose inputs are ``features``.
    features : sequence of str
        GP inputs from :data:`GP_FEATURES`, in the order the GP was trained on.
    with_std : bool
        Evaluate the predictive std at every tick too (``out[2:4]``; NaN otherwise). The mean
        alone is what the "gp" compensation needs; the std costs O(n^2) per tick for the exact
        model and O(m^2) for the sparse one.
    """

    name = "gp"

    def __init__(self, gp, features=("t", "q1", "q2"), with_std: bool = False) -> None:
        features = tuple(features)
        for f in features:
            check_choice("gp_features entry", f, GP_FEATURES)
        if not features or len(set(features)) != len(features):
            raise ValueError(f"gp_features must be distinct names, got {features}")
        if gp is None:
            raise ValueError("compensation='gp' needs a fitted gp")
        if not isinstance(with_std, bool | np.bool_):
            raise TypeError(f"with_std must be a bool, got {describe(with_std)}")
        model = gp.point_model()
        d, n_out = model.centers.shape[1], model.alpha.shape[0]
        if d != len(features):
            raise ValueError(f"gp was trained on {d} input(s) but gp_features has "
                             f"{len(features)}: {features}")
        if n_out != 2:
            raise ValueError(f"gp must have 2 outputs, got {n_out}")
        self.gp = gp
        self.features = features
        self.with_std = bool(with_std)
        self._model = model
        self._n_work = point_workspace(model).shape[0]

    def kernels(self):
        return {"value": _gp_value}

    def params(self, ctx=None) -> GPParams:
        feat = np.array([GP_FEATURES.index(f) for f in self.features], dtype=np.int64)
        return GPParams(feat, self._model, self._n_work, self.with_std)

    def state_size(self) -> int:
        # scratch: the input point, the predictor's workspace, two means, two stds
        return len(self.features) + self._n_work + 4

    def to_dict(self) -> dict:
        return {"type": type(self).__name__, "name": self.name,
                "features": list(self.features), "with_std": self.with_std}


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
