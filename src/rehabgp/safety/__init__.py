"""Supervisors: the last stage between the controller and the actuator.

:class:`TorqueLimit` (:mod:`rehabgp.safety.limits`, the loop's default) clips the command;
:class:`SafetySupervisor` (:mod:`rehabgp.safety.supervisor`) guards a patient's range of
motion, speed and torque and stops softly.
"""

from rehabgp.safety.limits import FLAG_SATURATED, TorqueLimit
from rehabgp.safety.supervisor import (
    FLAG_ROM,
    FLAG_STOP_LIMIT,
    FLAG_STOP_NONFINITE,
    FLAG_STOP_UNCERTAIN,
    FLAG_TORQUE,
    FLAG_TORQUE_RATE,
    FLAG_VELOCITY,
    FLAGS,
    STOP_MODES,
    SafetySupervisor,
    safety_events,
    safety_summary,
)

__all__ = [
    "FLAGS",
    "FLAG_ROM",
    "FLAG_SATURATED",
    "FLAG_STOP_LIMIT",
    "FLAG_STOP_NONFINITE",
    "FLAG_STOP_UNCERTAIN",
    "FLAG_TORQUE",
    "FLAG_TORQUE_RATE",
    "FLAG_VELOCITY",
    "STOP_MODES",
    "SafetySupervisor",
    "TorqueLimit",
    "safety_events",
    "safety_summary",
]
