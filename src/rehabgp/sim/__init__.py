"""Simulation: components, plants, sensor, the compiled closed loop and its result object.

The submodules are imported on first use (PEP 562), so that the component interfaces
(:mod:`rehabgp.sim.components`) can be imported by every module that defines a component
without importing the simulator that composes them.
"""

import importlib

_EXPORTS = {
    "AnalyticPlant": "rehabgp.sim.plants",
    "Event": "rehabgp.sim.result",
    "Fault": "rehabgp.sim.faults",
    "FaultMonitor": "rehabgp.sim.faults",
    "Faults": "rehabgp.sim.faults",
    "NoFaults": "rehabgp.sim.faults",
    "Plant": "rehabgp.sim.plants",
    "JointLimits": "rehabgp.sim.sensor",
    "Sensor": "rehabgp.sim.sensor",
    "SimulationDiverged": "rehabgp.sim.result",
    "SimulationResult": "rehabgp.sim.result",
    "simulate": "rehabgp.sim.runner",
    "Simulation": "rehabgp.sim.runner",
    "SimulationInterrupted": "rehabgp.sim.runner",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'rehabgp.sim' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
