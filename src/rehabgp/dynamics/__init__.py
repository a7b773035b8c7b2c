"""Unknown dynamics: the term h that the nominal model does not contain."""

from rehabgp.dynamics.patient import (
    Fatigue,
    JointFriction,
    PassiveMoment,
    PatientDynamics,
    StretchReflex,
    VoluntaryEffort,
    patient,
)
from rehabgp.dynamics.scenarios import (
    SCENARIOS,
    PythonDynamicsWarning,
    Scenario,
    UserDynamics,
    eq35,
    eq36,
    friction,
    human_force,
    make_scenario,
    resolve_reference,
    zero,
)

__all__ = [
    "SCENARIOS",
    "Fatigue",
    "JointFriction",
    "PassiveMoment",
    "PatientDynamics",
    "PythonDynamicsWarning",
    "Scenario",
    "StretchReflex",
    "UserDynamics",
    "VoluntaryEffort",
    "eq35",
    "eq36",
    "friction",
    "human_force",
    "make_scenario",
    "patient",
    "resolve_reference",
    "zero",
]
