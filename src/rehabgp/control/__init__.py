"""Controllers."""

from rehabgp.control.feedback_linearization import COMPENSATIONS, FeedbackLinearization

__all__ = ["COMPENSATIONS", "FeedbackLinearization"]
