"""The loop core: the component contracts, the compiled closed loop and its cache.

The bottom floor above the utilities (see docs/architecture.md): it imports only
:mod:`rehabgp.robot` (the nominal model the loop integrates) and the base utilities, never the
component packages that implement its contracts nor the composition root
(:mod:`rehabgp.sim`) that assembles them.

- :mod:`~rehabgp.core.components`: the component kinds (:class:`Estimator`,
  :class:`Compensation`, :class:`Controller`, :class:`Supervisor`, :class:`Integrator`,
  :class:`Dynamics`, :class:`FaultInjector`, :class:`Monitor`) and :class:`LoopContext`;
- :mod:`~rehabgp.core.loop` (the loop's template), :mod:`~rehabgp.core.compose` (its
  specialisation per combination of kernels) and :mod:`~rehabgp.core.loop_cache`;
- :mod:`~rehabgp.core.layout` and :mod:`~rehabgp.core.workspace`: the log's columns and the
  loop's arrays; :mod:`~rehabgp.core.integrators`, :mod:`~rehabgp.core.sensor` (the measurement
  the loop computes), :mod:`~rehabgp.core.monitor` (the fault monitor of every tick) and
  :mod:`~rehabgp.core.preflight` (size and discretisation checks).
"""

from rehabgp.core.components import (
    Compensation,
    Component,
    Controller,
    Dynamics,
    Estimator,
    FaultInjector,
    Integrator,
    LoopContext,
    Monitor,
    NoEstimator,
    Supervisor,
    is_kernel,
)

__all__ = [
    "Compensation",
    "Component",
    "Controller",
    "Dynamics",
    "Estimator",
    "FaultInjector",
    "Integrator",
    "LoopContext",
    "Monitor",
    "NoEstimator",
    "Supervisor",
    "is_kernel",
]
