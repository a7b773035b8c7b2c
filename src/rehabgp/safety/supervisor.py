"""Safety supervisor for a patient on the robot: range of motion, speed, torque, soft stops.

:class:`SafetySupervisor` is the loop's last stage (a
:class:`~rehabgp.core.components.Supervisor`); at each control tick, on the measured state:

1. **Soft stop** (latched): triggered when the estimator's or the compensation's output or the
   command is non-finite, when the compensation's std (``c[2:4]``, where the source has one)
   exceeds ``std_max``, or when a limit is about to be crossed: the stopping point under
   full braking, ``q + qd |qd| / (2 brake_accel)``, lies beyond ``q_min`` / ``q_max``. From then
   on the command is ignored and the torque ramps linearly, over ``stop_time`` s, from the last
   applied torque to the holding torque (``stop_mode = "hold"``: the nominal gravity torque
   ``Q(q)`` minus ``hold_damping * qd``) or to zero (``"zero"``).
2. **Range-of-motion and speed guard** (acts before the limit): per joint, the speed allowed
   towards a limit is ``sqrt(2 brake_accel d)`` with ``d`` the distance to the soft limit
   (``q_max - margin`` or ``q_min + margin``; negative past it, which pushes back), capped at
   ``qd_max``. A faster joint gets the acceleration ``-brake_gain (qd - allowed)`` (only if that
   brakes harder than the command), turned into torque with the nominal model,
   ``tau = M a + C qd + Q``.
3. **Torque-rate limit** ``|tau - tau_prev| <= tau_rate_max * control_dt`` (not on the first
   tick), then the **torque limit** ``|tau| <= tau_max``.

With the defaults the joint stays inside ``[q_min, q_max]``: the guard stops it by the soft
limit, the margin absorbing what the nominal model does not know (the patient, a mass
mismatch) and the braking lag.

Flag codes (bits of the logged ``flag``; several can be set in one tick):

=====================  =====  ===========================================================
name                   value  meaning
=====================  =====  ===========================================================
FLAG_TORQUE            1      torque clipped to ``tau_max`` (as :class:`TorqueLimit`)
FLAG_TORQUE_RATE       2      torque change limited to ``tau_rate_max``
FLAG_ROM[0], [1]       4, 8   range-of-motion brake on joint 1, joint 2
FLAG_VELOCITY[0], [1]  16, 32 speed limit on joint 1, joint 2
FLAG_STOP_NONFINITE    64     soft stop: non-finite estimate, compensation or command
FLAG_STOP_UNCERTAIN    128    soft stop: compensation std above ``std_max``
FLAG_STOP_LIMIT        256    soft stop: a range-of-motion limit about to be crossed
=====================  =====  ===========================================================

A soft-stop bit stays set on every tick after the stop. :func:`safety_events` turns the logged
flags into a table of interventions.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from rehabgp._validation import as_array, check_choice, check_real, describe
from rehabgp.core.components import Supervisor
from rehabgp.robot import kernels as K
from rehabgp.safety.limits import FLAG_SATURATED

__all__ = [
    "FLAGS",
    "FLAG_ROM",
    "FLAG_STOP_LIMIT",
    "FLAG_STOP_NONFINITE",
    "FLAG_STOP_UNCERTAIN",
    "FLAG_TORQUE",
    "FLAG_TORQUE_RATE",
    "FLAG_VELOCITY",
    "STOP_MODES",
    "SafetyParams",
    "SafetySupervisor",
    "safety_events",
    "safety_summary",
]

FLAG_TORQUE = FLAG_SATURATED
FLAG_TORQUE_RATE = 2
FLAG_ROM = (4, 8)
FLAG_VELOCITY = (16, 32)
FLAG_STOP_NONFINITE = 64
FLAG_STOP_UNCERTAIN = 128
FLAG_STOP_LIMIT = 256
#: code -> (cause, joint or None)
FLAGS = {FLAG_TORQUE: ("torque", None), FLAG_TORQUE_RATE: ("torque_rate", None),
         FLAG_ROM[0]: ("range_of_motion", 1), FLAG_ROM[1]: ("range_of_motion", 2),
         FLAG_VELOCITY[0]: ("velocity", 1), FLAG_VELOCITY[1]: ("velocity", 2),
         FLAG_STOP_NONFINITE: ("stop_nonfinite", None),
         FLAG_STOP_UNCERTAIN: ("stop_uncertain", None), FLAG_STOP_LIMIT: ("stop_limit", None)}
STOP_MODES = ("hold", "zero")


class SafetyParams(NamedTuple):
    """Parameters of :func:`safety_filter` (:meth:`SafetySupervisor.params`)."""

    mv: np.ndarray  #: the nominal model, packed (:meth:`RobotParams.packed`)
    q_min: np.ndarray  #: (2,) range of motion, lower bounds [rad]
    q_max: np.ndarray  #: (2,) upper bounds [rad]
    margin: np.ndarray  #: (2,) the guard's distance inside the limits [rad]
    qd_max: np.ndarray  #: (2,) speed limits [rad/s]
    tau_max: np.ndarray  #: (2,) torque limits [N m]
    rate_step: np.ndarray  #: (2,) torque change allowed per control tick [N m]
    brake_accel: float  #: deceleration of the stopping distance [rad/s^2]
    brake_gain: float  #: gain of the braking speed loop [1/s]
    std_max: float  #: soft stop above this compensation std (inf: off)
    stop_time: float  #: the soft stop's ramp [s]
    hold: bool  #: ramp to the holding torque (else to zero)
    hold_damping: float  #: damping of the holding torque [N m s/rad]
    watch_estimator: bool  #: also stop on a non-finite estimator output


# state layout
_STOPPED, _TSTOPPED, _TAUS, _CAUSE, _PREV, _STARTED = 0, 1, 2, 4, 5, 7


@njit(cache=True, error_model="numpy")
def _finite(a, b):  # pragma: no cover - compiled
    return math.isfinite(a) and math.isfinite(b)


@njit(cache=True, error_model="numpy")
def _stop_cause(y, tc1, tc2, est, c, p):  # pragma: no cover - compiled
    cause = 0
    if (p.watch_estimator and not _finite(est[0], est[1])) or not _finite(c[0], c[1]) \
            or not _finite(tc1, tc2):
        cause |= FLAG_STOP_NONFINITE
    if (math.isfinite(c[2]) and c[2] > p.std_max) or (math.isfinite(c[3])
                                                     and c[3] > p.std_max):
        cause |= FLAG_STOP_UNCERTAIN
    for i in range(2):
        qd = y[2 + i]
        stop_at = y[i] + qd * abs(qd) / (2.0 * p.brake_accel)
        if stop_at > p.q_max[i] or stop_at < p.q_min[i]:
            cause |= FLAG_STOP_LIMIT
    return cause


@njit(cache=True, error_model="numpy")
def _guard(i, q, qd, a, p):  # pragma: no cover - compiled
    """Acceleration of joint ``i`` after the range-of-motion and speed guard, and its flag."""
    ab, kb, vmax = p.brake_accel, p.brake_gain, p.qd_max[i]
    d_up = p.q_max[i] - p.margin[i] - q
    d_lo = q - p.q_min[i] - p.margin[i]
    v_up = math.copysign(math.sqrt(2.0 * ab * abs(d_up)), d_up)
    v_lo = -math.copysign(math.sqrt(2.0 * ab * abs(d_lo)), d_lo)
    flag = 0
    if qd > min(v_up, vmax):
        brake = -kb * (qd - min(v_up, vmax))
        if brake < a:
            a = brake
            flag = FLAG_ROM[i] if v_up < vmax else FLAG_VELOCITY[i]
    elif qd < max(v_lo, -vmax):
        brake = -kb * (qd - max(v_lo, -vmax))
        if brake > a:
            a = brake
            flag = FLAG_ROM[i] if v_lo > -vmax else FLAG_VELOCITY[i]
    return a, flag


@njit(cache=True, error_model="numpy")
def safety_filter(t, y, tc1, tc2, est, c, p, s):  # pragma: no cover - compiled
    """Supervisor kernel of :class:`SafetySupervisor` (see the module docstring)."""
    mv = p.mv
    q1, q2, qd1, qd2 = y[0], y[1], y[2], y[3]
    if s[_STOPPED] == 0.0:
        cause = _stop_cause(y, tc1, tc2, est, c, p)
        if cause != 0:
            s[_STOPPED], s[_TSTOPPED], s[_CAUSE] = 1.0, t, float(cause)
            started = s[_STARTED] != 0.0
            s[_TAUS] = s[_PREV] if started else 0.0
            s[_TAUS + 1] = s[_PREV + 1] if started else 0.0
    flag = 0
    if s[_STOPPED] != 0.0:
        flag |= int(s[_CAUSE])
        r = min(1.0, (t - s[_TSTOPPED]) / p.stop_time) if p.stop_time > 0.0 else 1.0
        h1, h2 = 0.0, 0.0
        if p.hold:
            g1, g2 = K.gravity(mv, q1, q2)
            h1, h2 = g1 - p.hold_damping * qd1, g2 - p.hold_damping * qd2
        tau1 = (1.0 - r) * s[_TAUS] + r * h1
        tau2 = (1.0 - r) * s[_TAUS + 1] + r * h2
    else:
        tau1, tau2 = tc1, tc2
    # range-of-motion and speed guard, at acceleration level on the nominal model
    b1, b2 = K.bias(mv, q1, q2, qd1, qd2)
    a1, a2 = K.solve_mass(mv, q2, tau1 - b1, tau2 - b2)
    g1, f1 = _guard(0, q1, qd1, a1, p)
    g2, f2 = _guard(1, q2, qd2, a2, p)
    if f1 != 0 or f2 != 0:
        m1, m2 = K.mass_times(mv, q2, g1, g2)
        tau1, tau2 = m1 + b1, m2 + b2
        flag |= f1 | f2
    # torque rate, then torque
    if s[_STARTED] != 0.0:
        for i in range(2):
            lo, hi = s[_PREV + i] - p.rate_step[i], s[_PREV + i] + p.rate_step[i]
            v = tau1 if i == 0 else tau2
            w = min(max(v, lo), hi)
            if w != v:
                flag |= FLAG_TORQUE_RATE
                if i == 0:
                    tau1 = w
                else:
                    tau2 = w
    c1 = min(max(tau1, -p.tau_max[0]), p.tau_max[0])
    c2 = min(max(tau2, -p.tau_max[1]), p.tau_max[1])
    if c1 != tau1 or c2 != tau2:
        flag |= FLAG_TORQUE
    s[_PREV], s[_PREV + 1], s[_STARTED] = c1, c2, 1.0
    return c1, c2, flag


def _pair(name, value, low=None, allow_inf=False) -> np.ndarray:
    arr = np.broadcast_to(as_array(name, value, ndim=(0, 1), allow_nonfinite=allow_inf),
                          (2,)).astype(float) if np.ndim(value) == 0 else \
        as_array(name, value, shape=(2,), allow_nonfinite=allow_inf)
    if np.any(np.isnan(arr)):
        raise ValueError(f"{name} must not be NaN, got {arr.tolist()}")
    if low is not None and np.any(arr <= low):
        raise ValueError(f"{name} must be > {low}, got {arr.tolist()}")
    return arr


class SafetySupervisor(Supervisor):
    """Range of motion, speed, torque and torque-rate limits with a soft stop (module docstring).

    Parameters
    ----------
    q_min, q_max : float or (2,)
        Range of motion per joint in rad (hip q1, knee q2). Defaults: hip [-1.0, 1.0]; knee
        [-2.0, 0.0], i.e. knee flexion 0-115 deg with no hyperextension.
    qd_max : float or (2,)
        Speed limits in rad/s (> 0).
    tau_max : float or (2,)
        Torque limits in N m (> 0); hip 120, knee 40.
    tau_rate_max : float or (2,)
        Torque-rate limits in N m/s (> 0).
    margin : float or (2,)
        Distance inside each range-of-motion limit where the guard stops the joint, rad (>= 0).
    brake_accel : float
        Deceleration assumed for the stopping distance, rad/s^2 (> 0).
    brake_gain : float
        Gain of the braking speed loop, 1/s (> 0).
    std_max : float, optional
        Soft stop when the compensation's std exceeds this, rad/s^2 (> 0); ``None``: off.
    stop_time : float
        Duration of the soft stop's torque ramp in s (>= 0).
    stop_mode : {"hold", "zero"}
        Ramp to the holding torque (nominal gravity minus damping) or to zero.
    hold_damping : float
        Damping of the holding torque, N m s/rad (>= 0).
    watch_estimator : bool
        Also stop on a non-finite estimator output (leave it on when an estimator runs; a run
        without one has NaN there by design).
    """

    def __init__(self, q_min=(-1.0, -2.0), q_max=(1.0, 0.0), qd_max=(3.0, 5.0),
                 tau_max=(120.0, 40.0), tau_rate_max=(20000.0, 10000.0), margin=(0.1, 0.1),
                 brake_accel: float = 20.0, brake_gain: float = 40.0,
                 std_max: float | None = None, stop_time: float = 0.5,
                 stop_mode: str = "hold", hold_damping: float = 5.0,
                 watch_estimator: bool = True) -> None:
        self.q_min = _pair("q_min", q_min)
        self.q_max = _pair("q_max", q_max)
        self.margin = _pair("margin", margin, low=-1e-300)
        if np.any(self.q_max - self.q_min <= 2 * self.margin):
            raise ValueError(f"q_max - q_min must exceed 2 * margin, got q_min = "
                             f"{self.q_min.tolist()}, q_max = {self.q_max.tolist()}, margin = "
                             f"{self.margin.tolist()}")
        self.qd_max = _pair("qd_max", qd_max, low=0.0)
        self.tau_max = _pair("tau_max", tau_max, low=0.0)
        self.tau_rate_max = _pair("tau_rate_max", tau_rate_max, low=0.0)
        self.brake_accel = check_real("brake_accel", brake_accel, low=0.0, low_inclusive=False)
        self.brake_gain = check_real("brake_gain", brake_gain, low=0.0, low_inclusive=False)
        self.std_max = None if std_max is None else check_real(
            "std_max", std_max, low=0.0, low_inclusive=False)
        self.stop_time = check_real("stop_time", stop_time, low=0.0)
        self.stop_mode = check_choice("stop_mode", stop_mode, STOP_MODES)
        self.hold_damping = check_real("hold_damping", hold_damping, low=0.0)
        if not isinstance(watch_estimator, bool):
            raise TypeError(f"watch_estimator must be true or false, got "
                            f"{describe(watch_estimator)}")
        self.watch_estimator = watch_estimator

    def kernels(self):
        return {"filter": safety_filter}

    def params(self, ctx) -> SafetyParams:
        return SafetyParams(
            ctx.params.packed(), self.q_min.copy(), self.q_max.copy(), self.margin.copy(),
            self.qd_max.copy(), self.tau_max.copy(), self.tau_rate_max * ctx.control_dt,
            self.brake_accel, self.brake_gain,
            math.inf if self.std_max is None else self.std_max, self.stop_time,
            self.stop_mode == "hold", self.hold_damping, self.watch_estimator)

    def state_size(self) -> int:
        return 8

    def to_dict(self) -> dict:
        out = {"type": "SafetySupervisor"}
        for k in ("q_min", "q_max", "qd_max", "tau_max", "tau_rate_max", "margin"):
            out[k] = getattr(self, k).tolist()
        out.update(brake_accel=self.brake_accel, brake_gain=self.brake_gain,
                   std_max=self.std_max, stop_time=self.stop_time, stop_mode=self.stop_mode,
                   hold_damping=self.hold_damping, watch_estimator=self.watch_estimator)
        return out

    def __repr__(self) -> str:
        return (f"SafetySupervisor(q_min={self.q_min.tolist()}, q_max={self.q_max.tolist()}, "
                f"tau_max={self.tau_max.tolist()})")


def safety_events(result, merge_gap: float = 0.02) -> list[dict]:
    """Interventions of a run as a table: one row per run of logged ticks with the same flag
    bit, runs less than ``merge_gap`` s apart (a guard switching on and off at a limit) being
    one event.

    Each row: ``cause`` (see :data:`FLAGS`), ``joint`` (1, 2 or None), ``code``, ``start`` and
    ``end`` (s), ``n_ticks`` (logged ticks with the bit set) and ``value``: the extreme joint
    angle (rad) for a range-of-motion brake, the peak speed (rad/s) for a speed limit, the peak
    commanded torque magnitude (N m) for a torque clip, the peak command change rate (N m/s)
    for a rate limit, and the stop time (s) for a soft stop. With ``log_every > 1`` only logged
    ticks are seen.
    """
    merge_gap = check_real("merge_gap", merge_gap, low=0.0)
    flag = np.asarray(result.flag).astype(np.int64)
    t, q, qd, cmd = result.t, result.q, result.qd, result.tau_cmd
    dt = result.control_dt * result.log_every
    rate = np.abs(np.diff(cmd, axis=0, prepend=cmd[:1])) / dt
    rows = []
    for code, (cause, joint) in FLAGS.items():
        on = (flag & code) != 0
        if not on.any():
            continue
        edges = np.flatnonzero(np.diff(np.r_[0, on.astype(np.int8), 0]))
        starts, ends = list(edges[::2]), list(edges[1::2])
        runs = [[starts[0], ends[0]]]
        for a, b in zip(starts[1:], ends[1:]):
            if t[a] - t[runs[-1][1] - 1] < merge_gap:
                runs[-1][1] = b
            else:
                runs.append([a, b])
        for a, b in runs:
            sl = slice(a, b)
            j = None if joint is None else joint - 1
            if cause == "range_of_motion":
                seg = q[sl, j]
                value = float(seg[np.argmax(np.abs(seg))])
            elif cause == "velocity":
                value = float(np.max(np.abs(qd[sl, j])))
            elif cause == "torque":
                value = float(np.max(np.abs(cmd[sl])))
            elif cause == "torque_rate":
                value = float(np.max(rate[sl]))
            else:
                value = float(t[a])
            rows.append({"cause": cause, "joint": joint, "code": code, "start": float(t[a]),
                         "end": float(t[b - 1]), "n_ticks": int(on[sl].sum()),
                         "value": value})
    rows.sort(key=lambda r: (r["start"], r["code"]))
    return rows


def safety_summary(result) -> dict:
    """Counts for ``metrics.json``: events and logged ticks per cause, and the total number of
    interventions (events)."""
    events = safety_events(result)
    out = {"n_interventions": len(events), "events": {}, "ticks": {}}
    for e in events:
        key = e["cause"] if e["joint"] is None else f"{e['cause']}_joint{e['joint']}"
        out["events"][key] = out["events"].get(key, 0) + 1
        out["ticks"][key] = out["ticks"].get(key, 0) + e["n_ticks"]
    out["stopped"] = any(e["cause"].startswith("stop_") for e in events)
    return out
