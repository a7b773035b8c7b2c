"""Unknown-dynamics scenarios: the term h that the nominal model does not contain."""

from rehabgp.dynamics.scenarios import (
    SCENARIOS,
    Scenario,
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
    "Scenario",
    "eq35",
    "eq36",
    "friction",
    "human_force",
    "make_scenario",
    "resolve_reference",
    "zero",
]
