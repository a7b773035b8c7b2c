"""Supervisors: the last stage between the controller and the actuator."""

from __future__ import annotations

import numpy as np
from numba import njit

from rehabgp._validation import as_array
from rehabgp.core.components import Supervisor

__all__ = ["FLAG_SATURATED", "TorqueLimit"]

#: intervention code of :class:`TorqueLimit`: the command was clipped
FLAG_SATURATED = 1


@njit(cache=True, error_model="numpy")
def torque_limit_filter(t, y, tc1, tc2, est, c, p, s):  # pragma: no cover - compiled
    """Clip each joint's command to ``[-p[i], p[i]]``."""
    tau1 = min(max(tc1, -p[0]), p[0])
    tau2 = min(max(tc2, -p[1]), p[1])
    flag = FLAG_SATURATED if (tau1 != tc1 or tau2 != tc2) else 0
    return tau1, tau2, flag


class TorqueLimit(Supervisor):
    """Symmetric actuator limits ``|tau_i| <= tau_max_i`` (N m); infinite by default.

    Parameters
    ----------
    tau_max : float or array_like (2,), optional
        Limit per joint in N m (> 0); ``None`` means no limit.
    """

    def __init__(self, tau_max=None) -> None:
        if tau_max is None:
            lim = np.full(2, np.inf)
        else:
            lim = np.broadcast_to(as_array("torque_limit", tau_max, ndim=(0, 1)),
                                  (2,)).astype(float)
            if np.any(lim <= 0):
                raise ValueError(f"torque_limit must be > 0, got {lim.tolist()}")
        self.tau_max = lim

    def kernels(self):
        return {"filter": torque_limit_filter}

    def params(self, ctx):
        return self.tau_max.copy()

    def to_dict(self) -> dict:
        return {"type": "TorqueLimit", "tau_max": self.tau_max.tolist()}
