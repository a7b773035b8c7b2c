"""Simulation: plants, sensor, the compiled closed loop and its result object."""

from rehabgp.sim.plants import AnalyticPlant, Plant
from rehabgp.sim.result import SimulationDiverged, SimulationResult
from rehabgp.sim.runner import simulate
from rehabgp.sim.sensor import JointLimits, Sensor

__all__ = [
    "AnalyticPlant",
    "JointLimits",
    "Plant",
    "Sensor",
    "SimulationDiverged",
    "SimulationResult",
    "simulate",
]
