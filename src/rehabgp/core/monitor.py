"""The loop's fault monitor: its alarm codes, the bit layout of the fault and alarm masks, and
the monitor component with its thresholds.

The monitor, a component of kind ``"monitor"`` (:class:`FaultMonitor`, kernel
:func:`monitor_check`), runs in every loop (:mod:`rehabgp.core.loop`, whose guard replaces a
non-finite torque by zero) and flags, per tick, what it detects with its thresholds. Injected
faults (:mod:`rehabgp.faults`) and detections are logged as bit masks of the same layout
(:func:`fault_bit`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from rehabgp._validation import check_int, check_real
from rehabgp.core.components import Monitor
from rehabgp.core.sensor import JointLimits, Sensor

__all__ = ["ALARMS", "CHANNELS", "FaultMonitor", "MonitorParams", "MonitorState", "fault_bit",
           "monitor_check"]

#: bits per code in the fault and alarm masks: one per channel (q1, q2, qd1, qd2 or joint 1, 2)
CHANNELS = 4

#: detections of the loop's monitor and guard; the order defines the codes
ALARMS = (
    "measurement_nonfinite",  # a measured channel is NaN or infinite
    "measurement_jump",  # |y_k - y_{k-1}| beyond FaultMonitor's per-tick bound
    "measurement_frozen",  # a channel repeated exactly for frozen_ticks while the torque moved
    "estimate_nonfinite",  # h_hat (when an estimator runs) is NaN or infinite
    "estimate_huge",  # |h_hat| > FaultMonitor.max_output
    "compensation_nonfinite",  # the compensation c is NaN or infinite
    "compensation_huge",  # |c| > FaultMonitor.max_output
    "torque_late",  # the applied torque is the command of an earlier tick (channel 0)
    "torque_mismatch",  # the applied torque differs from the finite, on-time command
    "torque_nonfinite",  # the guard replaced a non-finite torque by zero
)
(A_Y_NONFINITE, A_Y_JUMP, A_Y_FROZEN, A_EST_NONFINITE, A_EST_HUGE, A_COMP_NONFINITE,
 A_COMP_HUGE, A_TAU_LATE, A_TAU_MISMATCH, A_TAU_NONFINITE) = range(len(ALARMS))


@njit(cache=True, error_model="numpy")
def fault_bit(code, channel):  # pragma: no cover - compiled
    """The bit of ``(code, channel)`` in a fault or alarm mask (an int64)."""
    return np.int64(1) << np.int64(CHANNELS * code + channel)


# --- the monitor component ---------------------------------------------------------------


class MonitorParams(NamedTuple):
    """Parameters of :class:`FaultMonitor`'s kernel."""

    step: np.ndarray  #: (4,) bound of |y_k - y_{k-1}| per channel
    frozen: int  #: ticks of a repeated channel flagged as frozen
    max_output: float  #: bound of |h_hat| and |c|
    check_estimate: bool  #: whether the estimator's output is checked (one runs)


class MonitorState(NamedTuple):
    """Carried state of :class:`FaultMonitor`'s kernel."""

    last: np.ndarray  #: (4,) the measurement of the tick before (NaN before the first)
    repeats: np.ndarray  #: (4,) ticks each channel repeated exactly while its torque moved


@njit(inline="always", error_model="numpy")
def _output_alarms(v, bound, nonfinite, huge):  # pragma: no cover - compiled
    alarm = np.int64(0)
    for j in range(2):
        if not math.isfinite(v[j]):
            alarm |= fault_bit(nonfinite, j)
        elif abs(v[j]) > bound:
            alarm |= fault_bit(huge, j)
    return alarm


@njit(inline="always", error_model="numpy")
def monitor_check(t, y, est, c, ts1, ts2, tau1, tau2, late, tau_last, p, s):  # pragma: no cover
    """Alarms of the tick: implausible measurements and outputs, a late or wrong torque."""
    last, rep = s.last, s.repeats
    alarm = np.int64(0)
    for i in range(4):
        v, prev = y[i], last[i]
        if not math.isfinite(v):
            alarm |= fault_bit(A_Y_NONFINITE, i)
        elif abs(v - prev) > p.step[i]:
            alarm |= fault_bit(A_Y_JUMP, i)
        # a frozen channel repeats exactly while the torque of its joint moves
        if v != prev:
            rep[i] = 0.0
        elif (tau1 if i % 2 == 0 else tau2) != tau_last[i % 2]:
            rep[i] += 1.0
        if rep[i] >= p.frozen:
            alarm |= fault_bit(A_Y_FROZEN, i)
        last[i] = v
    if p.check_estimate:
        alarm |= _output_alarms(est, p.max_output, A_EST_NONFINITE, A_EST_HUGE)
    alarm |= _output_alarms(c, p.max_output, A_COMP_NONFINITE, A_COMP_HUGE)
    if late > 0:
        alarm |= fault_bit(A_TAU_LATE, 0)
    else:
        if math.isfinite(ts1) and tau1 != ts1:
            alarm |= fault_bit(A_TAU_MISMATCH, 0)
        if math.isfinite(ts2) and tau2 != ts2:
            alarm |= fault_bit(A_TAU_MISMATCH, 1)
    return alarm


@dataclass(frozen=True)
class FaultMonitor(Monitor):
    """The fault monitor that runs in every loop, a :class:`~rehabgp.core.components.Monitor`
    component with its thresholds (detection only: it changes nothing; the loop's guard, not
    the monitor, never lets a non-finite torque reach the plant).

    At every tick the monitor flags (see :data:`ALARMS`): a non-finite measured channel; a jump
    ``|y_k - y_{k-1}|`` beyond the per-tick bound of its channel; a channel that repeated its
    value exactly while the torque of its joint changed, for ``frozen_ticks`` ticks in a row
    (detected ``frozen_ticks`` ticks after the freeze; a coarse quantiser on a slow joint can
    trip it too); a non-finite or huge (``> max_output``) estimator output (when an estimator
    runs) or compensation; a torque applied late; and an applied torque that differs from the
    finite command sent on time (the actuator's measured torque against its command: a
    saturated, dropped-out or disturbed actuator).

    Parameters
    ----------
    max_step_q : float or None
        Bound of ``|Delta q|`` per control tick, rad (> 0). None: the physical bound ``qd_max
        control_dt`` of the joint limits, widened by the sensor's noise (``6 sqrt(2) std``)
        and resolution.
    max_step_qd : float
        Bound of ``|Delta qd|`` per tick, rad/s (> 0); infinite (unchecked) by default.
    frozen_ticks : int
        Ticks of an exactly repeated channel before it is flagged frozen (>= 1).
    max_output : float
        Bound of ``|h_hat|`` and ``|c|``, rad/s^2 (> 0).
    """

    max_step_q: float | None = None
    max_step_qd: float = math.inf
    frozen_ticks: int = 100
    max_output: float = 1e4

    def __post_init__(self) -> None:
        if self.max_step_q is not None:
            object.__setattr__(self, "max_step_q", check_real(
                "max_step_q", self.max_step_q, low=0.0, low_inclusive=False, allow_inf=True))
        object.__setattr__(self, "max_step_qd", check_real(
            "max_step_qd", self.max_step_qd, low=0.0, low_inclusive=False, allow_inf=True))
        object.__setattr__(self, "frozen_ticks", check_int("frozen_ticks", self.frozen_ticks,
                                                           low=1))
        object.__setattr__(self, "max_output", check_real(
            "max_output", self.max_output, low=0.0, low_inclusive=False, allow_inf=True))

    def kernels(self):
        return {"check": monitor_check}

    def params(self, ctx) -> MonitorParams:
        limits = JointLimits() if ctx.joint_limits is None else ctx.joint_limits
        sensor = Sensor() if ctx.sensor is None else ctx.sensor
        return MonitorParams(self.step_bounds(ctx.control_dt, limits, sensor),
                             self.frozen_ticks, self.max_output, bool(ctx.estimator))

    def initial_state(self, ctx) -> MonitorState:
        return MonitorState(last=np.full(4, np.nan), repeats=np.zeros(4))

    def step_bounds(self, control_dt: float, joint_limits, sensor) -> np.ndarray:
        """Per-tick jump bounds of ``[q1, q2, qd1, qd2]`` for a run."""
        if self.max_step_q is None:
            q = (np.array(joint_limits.qd_max) * control_dt
                 + 6.0 * math.sqrt(2.0) * np.array(sensor.noise_q)
                 + np.array(sensor.resolution_q))
        else:
            q = np.full(2, self.max_step_q)
        return np.concatenate([q, np.full(2, self.max_step_qd)])

    def to_dict(self) -> dict:
        """JSON-serialisable description for metadata."""
        return {"max_step_q": self.max_step_q, "max_step_qd": self.max_step_qd,
                "frozen_ticks": self.frozen_ticks, "max_output": self.max_output}
