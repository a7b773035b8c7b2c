"""Controllers and the compensation sources they use."""

from rehabgp.control.compensation import (
    COMPENSATIONS,
    EstimatorCompensation,
    GPCompensation,
    NoCompensation,
    OracleCompensation,
    make_compensation,
)
from rehabgp.control.feedback_linearization import FeedbackLinearization, ZeroTorque

__all__ = [
    "COMPENSATIONS",
    "EstimatorCompensation",
    "FeedbackLinearization",
    "GPCompensation",
    "NoCompensation",
    "OracleCompensation",
    "ZeroTorque",
    "make_compensation",
]
