"""Supervisors: the last stage between the controller and the actuator.

:class:`TorqueLimit` (:mod:`rehabgp.safety.limits`, the loop's default) clips the command;
:class:`SafetySupervisor` (:mod:`rehabgp.safety.supervisor`) guards a patient's range of
motion, speed and torque and stops softly. :data:`SUPERVISOR_TYPES` names the supervisors a
configuration selects (``[safety] type``, :data:`SAFETY_TYPE` by default; another type's
arguments are its ``[safety.<type>]`` table, derived from its constructor).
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

#: ``[safety] type`` -> supervisor class
SUPERVISOR_TYPES = {
    "safety": SafetySupervisor,
}
#: the default ``[safety] type``, whose arguments are ``[safety]``'s own keys
SAFETY_TYPE = "safety"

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
    "SAFETY_TYPE",
    "STOP_MODES",
    "SUPERVISOR_TYPES",
    "SafetySupervisor",
    "TorqueLimit",
    "safety_events",
    "safety_summary",
]
