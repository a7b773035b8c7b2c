"""rehabgp: identification and control of rehabilitation robots with unknown dynamics.

Data flows one way: configuration -> :func:`simulate` (plant, estimator, controller, sensor)
-> :class:`IntegrateAndDump` samples -> :class:`UniversalKriging` -> evaluation -> figures.
"""

from rehabgp._version import __version__
from rehabgp.control import Compensator, FeedbackLinearization
from rehabgp.dynamics import SCENARIOS, Scenario, make_scenario
from rehabgp.estimators import FiniteTimeEstimator, IdentificationSamples, IntegrateAndDump
from rehabgp.gp import UniversalKriging
from rehabgp.robot import KneeRobot, RobotParams
from rehabgp.signals import MultiSine, paper_reference
from rehabgp.sim import (
    AnalyticPlant,
    JointLimits,
    Plant,
    Sensor,
    Simulation,
    SimulationDiverged,
    SimulationInterrupted,
    SimulationResult,
    simulate,
)

__all__ = [
    "SCENARIOS",
    "AnalyticPlant",
    "Compensator",
    "FeedbackLinearization",
    "FiniteTimeEstimator",
    "IdentificationSamples",
    "IntegrateAndDump",
    "JointLimits",
    "KneeRobot",
    "MultiSine",
    "Plant",
    "RobotParams",
    "Scenario",
    "Sensor",
    "Simulation",
    "SimulationDiverged",
    "SimulationInterrupted",
    "SimulationResult",
    "UniversalKriging",
    "__version__",
    "make_scenario",
    "paper_reference",
    "simulate",
]
