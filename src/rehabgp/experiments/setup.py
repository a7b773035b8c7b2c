"""The objects an experiment's configuration builds: what the pipeline runs.

Built by :func:`rehabgp.experiments.preflight.check_experiment` and run by
:mod:`rehabgp.experiments.pipeline`; a module of its own so that neither imports the other
back.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from rehabgp.core.components import Estimator
from rehabgp.core.sensor import Sensor
from rehabgp.emg import EMGReference
from rehabgp.robot import RobotParams
from rehabgp.signals import MultiSine, SampledReference

__all__ = ["Setup"]


@dataclass
class Setup:
    """Objects built from a configuration (what ``simulate`` needs besides T and the controller)."""

    params: RobotParams
    true_params: RobotParams
    plant: object
    dynamics: object
    estimator: Estimator
    sensor: Sensor
    reference: MultiSine | SampledReference
    gp: object  #: the unfitted GP of [gp] (exact or sparse)
    sim_kwargs: dict = field(default_factory=dict)
    excitation: MultiSine | None = None  #: the identification reference
    #: the control exercises by name ([control] exercises; the controller's reference alone)
    exercises: dict = field(default_factory=dict)
    #: the EMG front end's output when [reference] source = "emg"
    emg: EMGReference | None = None
