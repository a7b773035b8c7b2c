"""Simulation: plants, sensor, the compiled closed loop and its result object."""

from rehabgp.sim.plants import AnalyticPlant, Plant
from rehabgp.sim.result import SimulationDiverged, SimulationResult
from rehabgp.sim.sensor import JointLimits, Sensor
from rehabgp.sim.simulate import simulate

__all__ = [
    "AnalyticPlant",
    "JointLimits",
    "Plant",
    "Sensor",
    "SimulationDiverged",
    "SimulationResult",
    "simulate",
]
