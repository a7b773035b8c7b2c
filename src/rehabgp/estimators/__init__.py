"""Estimators of the unknown dynamics and the sampler that turns their output into data.

:data:`ESTIMATOR_TYPES` names every built-in estimator as the configuration's
``[estimator] type`` spells it: the paper's finite-time estimator and the comparison
estimators of SPEC section 8.
"""

from rehabgp.estimators._common import DiscreteStabilityWarning, EstimatorConditionWarning
from rehabgp.estimators.diagnostics import SlidingConditionWarning, check_sliding_condition
from rehabgp.estimators.eso import ExtendedStateObserver
from rehabgp.estimators.fte import FiniteTimeEstimator
from rehabgp.estimators.gmo import MomentumObserver
from rehabgp.estimators.kalman import KalmanFilter
from rehabgp.estimators.ndob import DisturbanceObserver
from rehabgp.estimators.sampling import (
    IdentificationSamples,
    IntegrateAndDump,
    integrate_and_dump,
    moving_average,
)
from rehabgp.estimators.stsmo import SuperTwistingGainWarning, SuperTwistingObserver

#: ``[estimator] type`` -> estimator class
ESTIMATOR_TYPES = {
    "fte": FiniteTimeEstimator,
    "stsmo": SuperTwistingObserver,
    "ndob": DisturbanceObserver,
    "eso": ExtendedStateObserver,
    "gmo": MomentumObserver,
    "kalman": KalmanFilter,
}

__all__ = [
    "ESTIMATOR_TYPES",
    "DiscreteStabilityWarning",
    "DisturbanceObserver",
    "EstimatorConditionWarning",
    "ExtendedStateObserver",
    "FiniteTimeEstimator",
    "IdentificationSamples",
    "IntegrateAndDump",
    "KalmanFilter",
    "MomentumObserver",
    "SlidingConditionWarning",
    "SuperTwistingGainWarning",
    "SuperTwistingObserver",
    "check_sliding_condition",
    "integrate_and_dump",
    "moving_average",
]
