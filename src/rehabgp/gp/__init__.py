"""Gaussian-process regression: universal kriging with maximum-likelihood hyperparameters.

:class:`UniversalKriging` implements paper eqs. 7-12 (SPEC section 5); :mod:`rehabgp.gp.fast`
holds allocation-free single-point predictors callable from numba-compiled loops.
"""

from ._core import polynomial_basis
from .fast import FastPredictor, predict_mean_point, predict_point
from .kriging import UniversalKriging

__all__ = [
    "FastPredictor",
    "UniversalKriging",
    "polynomial_basis",
    "predict_mean_point",
    "predict_point",
]
