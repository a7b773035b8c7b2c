"""Estimators of the unknown dynamics and the sampler that turns their output into data."""

from rehabgp.estimators.fte import FiniteTimeEstimator
from rehabgp.estimators.sampling import IdentificationSamples, IntegrateAndDump, integrate_and_dump

__all__ = ["FiniteTimeEstimator", "IdentificationSamples", "IntegrateAndDump", "integrate_and_dump"]
