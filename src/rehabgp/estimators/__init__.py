"""Estimators of the unknown dynamics and the sampler that turns their output into data."""

from rehabgp.estimators.diagnostics import SlidingConditionWarning, check_sliding_condition
from rehabgp.estimators.fte import FiniteTimeEstimator
from rehabgp.estimators.sampling import (
    IdentificationSamples,
    IntegrateAndDump,
    integrate_and_dump,
    moving_average,
)

__all__ = [
    "FiniteTimeEstimator",
    "IdentificationSamples",
    "IntegrateAndDump",
    "SlidingConditionWarning",
    "check_sliding_condition",
    "integrate_and_dump",
    "moving_average",
]
