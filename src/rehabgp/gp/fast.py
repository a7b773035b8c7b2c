"""Compatibility module: the point predictors moved to :mod:`rehabgp.gp.point`."""

from .._deprecation import moved_names
from .point import predict_mean_point

__all__ = ["predict_mean_point"]

# FastPredictor moved to rehabgp.gp.base in 0.2 (also rehabgp.gp.FastPredictor)
__getattr__ = moved_names(__name__, "0.5.0", FastPredictor="rehabgp.gp.base")
