"""The composition root: :func:`simulate` and :class:`Simulation` assemble the components
(:mod:`rehabgp.core` contracts, implemented by the component packages) around a plant, and
return a :class:`SimulationResult`.

The loop core moved to :mod:`rehabgp.core` in 0.6.0 (the fault injectors to
:mod:`rehabgp.faults`, :class:`TorqueLimit` to :mod:`rehabgp.safety`); the old module paths
(``rehabgp.sim.components``, ``rehabgp.sim.loop``, ...) keep working, with a warning, until
0.8.0.
"""

import sys as _sys

from rehabgp._deprecation import moved_module as _moved_module
from rehabgp.core.monitor import FaultMonitor
from rehabgp.core.sensor import JointLimits, Sensor
from rehabgp.faults import Fault, Faults, NoFaults
from rehabgp.sim.plants import AnalyticPlant, Plant
from rehabgp.sim.result import Event, SimulationDiverged, SimulationResult
from rehabgp.sim.runner import Simulation, SimulationInterrupted, simulate

__all__ = [
    "AnalyticPlant",
    "Event",
    "Fault",
    "FaultMonitor",
    "Faults",
    "JointLimits",
    "NoFaults",
    "Plant",
    "Sensor",
    "Simulation",
    "SimulationDiverged",
    "SimulationInterrupted",
    "SimulationResult",
    "simulate",
]

#: module paths of 0.5 -> the modules that hold their contents now
_MOVED = {
    "components": ("rehabgp.core.components", "rehabgp.sim.result"),  # estimator_from_dict
    "compose": ("rehabgp.core.compose",),
    "faults": ("rehabgp.faults", "rehabgp.core.monitor"),
    "integrators": ("rehabgp.core.integrators",),
    "layout": ("rehabgp.core.layout",),
    "loop": ("rehabgp.core.loop",),
    "loop_cache": ("rehabgp.core.loop_cache",),
    "sensor": ("rehabgp.core.sensor",),
    "supervisors": ("rehabgp.safety.limits",),
    "workspace": ("rehabgp.core.workspace",),
}
for _name, _targets in _MOVED.items():
    setattr(_sys.modules[__name__], _name,
            _moved_module(f"{__name__}.{_name}", "0.6.0", *_targets))
del _name, _targets
