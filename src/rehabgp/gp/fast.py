"""Compatibility module: the point predictors moved to :mod:`rehabgp.gp.point`."""

from .point import predict_mean_point

__all__ = ["predict_mean_point"]
