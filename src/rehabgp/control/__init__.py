"""Controllers and the compensation sources they use."""

from rehabgp.control.compensation import (
    COMPENSATIONS,
    GP_COMPENSATIONS,
    ConfidentGPCompensation,
    EstimatorCompensation,
    GPCompensation,
    NoCompensation,
    OnlineGPCompensation,
    OracleCompensation,
    make_compensation,
)
from rehabgp.control.compensator import Compensator, compensator_step
from rehabgp.control.feedback_linearization import FeedbackLinearization, ZeroTorque

__all__ = [
    "COMPENSATIONS",
    "GP_COMPENSATIONS",
    "Compensator",
    "ConfidentGPCompensation",
    "EstimatorCompensation",
    "FeedbackLinearization",
    "GPCompensation",
    "NoCompensation",
    "OnlineGPCompensation",
    "OracleCompensation",
    "ZeroTorque",
    "compensator_step",
    "make_compensation",
]
