"""Deprecated point predictors, kept until rehabgp 0.8.0 (see CHANGELOG.md's policy).

:class:`FastPredictor` (a Python wrapper of the compiled point functions) and
:func:`predict_mean_point` (the point mean on the ``compiled_arrays()`` tuple) predate
:class:`~rehabgp.gp.point.PointModel`; both now call :func:`~rehabgp.gp.point.point_mean` /
:func:`~rehabgp.gp.point.point_mean_std`, the one compiled kernel, and warn. New code uses
those on ``model.point_model()``.
"""

from __future__ import annotations

import numpy as np

from .._deprecation import warn_deprecated
from .._validation import as_array
from .point import PointModel, point_mean, point_mean_std, point_workspace

__all__ = ["FastPredictor", "predict_mean_point"]


class FastPredictor:
    """Deprecated (0.6.0): Python wrapper around :func:`~rehabgp.gp.point.point_mean_std`.

    Built by ``fast_predictor()``; holds the model's :class:`PointModel` (latent and noisy) and
    a work buffer, so it is not thread-safe: use one per thread.
    """

    def __init__(self, model: PointModel, noisy: PointModel, single_output: bool,
                 _warn: bool = True) -> None:
        if _warn:
            warn_deprecated("rehabgp.gp.FastPredictor",
                            "rehabgp.gp.point_mean_std on model.point_model()", "0.6.0")
        self.model, self._noisy = model, noisy
        self.n_features = model.centers.shape[1]
        self.n_outputs = model.omega.shape[0]
        self._single = single_output
        self._work = point_workspace(model)
        self._mean = np.empty(self.n_outputs)
        self._std = np.empty(self.n_outputs)

    def __call__(self, z, return_std: bool = False, include_noise: bool = False):
        """Predict at one point ``z`` (d,) in original units; floats for a 1-D-``Y`` model.

        ``return_std`` adds the std (latent, or of a noisy sample with ``include_noise``).
        """
        z = as_array("z", z, shape=(self.n_features,))
        if return_std:
            pm = self._noisy if include_noise else self.model
            point_mean_std(pm, z, self._work, self._mean, self._std)
            if self._single:
                return float(self._mean[0]), float(self._std[0])
            return self._mean.copy(), self._std.copy()
        point_mean(self.model, z, self._work, self._mean)
        return float(self._mean[0]) if self._single else self._mean.copy()


def predict_mean_point(z, Xs, x_shift, x_scale, omega, alpha, beta, trend_code, y_shift,
                       y_scale, out) -> None:
    """Deprecated (0.6.0): :func:`~rehabgp.gp.point.point_mean` on the ``compiled_arrays()``
    tuple, written into ``out``.

    A Python function now (it was compiled, a second copy of the kernel): compiled code calls
    :func:`~rehabgp.gp.point.point_mean` on a :class:`PointModel`. The mean is that of
    ``point_mean`` (the same model, to round-off of the summation order of 0.5's loop).
    """
    warn_deprecated("rehabgp.gp.predict_mean_point",
                    "rehabgp.gp.point_mean on model.point_model()", "0.6.0")
    c = np.ascontiguousarray
    n_out, m = np.shape(alpha)
    p = np.shape(beta)[1]
    none = np.zeros((n_out, 0, 0))
    pm = PointModel(c(Xs, dtype=float), c(x_shift, dtype=float), c(x_scale, dtype=float),
                    c(omega, dtype=float), c(alpha, dtype=float), c(beta, dtype=float),
                    int(trend_code), c(y_shift, dtype=float), c(y_scale, dtype=float),
                    np.zeros((n_out, m, m)), none, np.zeros(n_out), np.zeros((n_out, m, p)),
                    np.zeros((n_out, p, p)), np.zeros(n_out), np.zeros(n_out),
                    c(np.transpose(Xs), dtype=float))
    point_mean(pm, c(z, dtype=float), point_workspace(pm), out)
