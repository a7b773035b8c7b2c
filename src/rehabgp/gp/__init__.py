"""Gaussian-process regression: universal kriging with maximum-likelihood hyperparameters.

:class:`UniversalKriging` implements paper eqs. 7-12 (SPEC section 5) exactly;
:class:`SparseUniversalKriging` approximates it with inducing points for large n; :func:`make_gp`
builds either from configuration keys. :mod:`rehabgp.gp.point` holds the allocation-free
compiled point predictors (:class:`PointModel`, :func:`point_mean`, :func:`point_mean_std`)
callable from numba-compiled loops; :class:`ConformalScale` keeps a predictive std's intervals
calibrated online.
"""

from .base import MEMORY_LIMIT
from .calibration import ConformalScale
from .fast import FastPredictor, predict_mean_point  # deprecated (0.6.0), until 0.8.0
from .kriging import UniversalKriging
from .point import PointModel, point_mean, point_mean_std, point_workspace
from .sparse import SparseUniversalKriging, load_gp, make_gp
from .trend import polynomial_basis

__all__ = [
    "MEMORY_LIMIT",
    "ConformalScale",
    "FastPredictor",
    "PointModel",
    "SparseUniversalKriging",
    "UniversalKriging",
    "load_gp",
    "make_gp",
    "point_mean",
    "point_mean_std",
    "point_workspace",
    "polynomial_basis",
    "predict_mean_point",
]
