"""Fault injection: the injector components and their fault kinds.

A :class:`~rehabgp.core.components.FaultInjector` component changes the loop's signals at four
slots of every control tick: the measurement (after the sensor model, before the estimator and
the controller), the estimator's output, the compensation's output, and the torque between the
supervisor and the plant. :class:`NoFaults` (the default) changes nothing, so a run without
faults computes exactly what it did before the slots existed; :class:`Faults` injects a list of
:class:`Fault` specs.

Independently of any injector, the loop (:mod:`rehabgp.core.loop`) guards the actuator (a
non-finite torque is replaced by zero) and monitors every tick with the thresholds of a
:class:`~rehabgp.core.monitor.FaultMonitor`. Both what was injected and what was detected are
logged per tick as bit masks (the ``fault`` and ``alarm`` log columns, bit ``CHANNELS * code +
channel`` with ``code`` an index of :data:`FAULT_KINDS` or :data:`rehabgp.core.monitor.ALARMS`);
:meth:`SimulationResult.events <rehabgp.sim.result.SimulationResult.events>` turns them into a
table of events.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from rehabgp._validation import check_choice, check_int, check_real, describe
from rehabgp.core.components import FaultInjector
from rehabgp.core.monitor import fault_bit

__all__ = [
    "FAULT_KINDS",
    "Fault",
    "Faults",
    "NoFaults",
]

#: the signal each fault kind acts on, and its number of channels
TARGETS = {"measurement": 4, "estimate": 2, "compensation": 2, "torque": 2}
_T_MEASUREMENT, _T_ESTIMATE, _T_COMPENSATION, _T_TORQUE = range(4)

#: fault kind -> (target, what ``magnitude`` is); the order defines the codes
KINDS = {
    "dropout": ("measurement", None),  # the channel reads NaN
    "hold": ("measurement", None),  # the channel repeats its last sample (stuck if endless)
    "spike": ("measurement", "offset"),  # the channel reads magnitude more
    "estimate": ("estimate", "value"),  # h_hat of the channel reads magnitude (NaN, huge)
    "compensation": ("compensation", "value"),  # c of the channel reads magnitude (NaN, huge)
    "saturation": ("torque", "limit"),  # |tau| clipped to magnitude >= 0
    "torque_dropout": ("torque", None),  # the actuator applies zero torque
    "torque_spike": ("torque", "offset"),  # the actuator applies magnitude more
    "delay": ("torque", "ticks"),  # the command is applied magnitude ticks late
    "jitter": ("torque", "ticks"),  # ... a seeded random 0..magnitude ticks late
}
FAULT_KINDS = tuple(KINDS)
(F_DROPOUT, F_HOLD, F_SPIKE, F_ESTIMATE, F_COMPENSATION, F_SATURATION, F_TORQUE_DROPOUT,
 F_TORQUE_SPIKE, F_DELAY, F_JITTER) = range(len(FAULT_KINDS))

# --- the specs ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Fault:
    """One injected fault: a kind, a time window, a channel and a magnitude.

    The fault is active at the control ticks whose time ``t`` satisfies ``start <= t < start +
    duration`` (at least the first tick at or after ``start``).

    Parameters
    ----------
    kind : str
        One of :data:`FAULT_KINDS`. On the measurement (channels 0..3 = q1, q2, qd1, qd2):
        ``"dropout"`` (the channel reads NaN), ``"hold"`` (it repeats its last sample before
        ``start``: a dropout that holds the last value, or with the default endless duration
        a stuck sensor), ``"spike"`` (it reads ``magnitude`` more: an encoder jump). On the
        estimator's output and the compensation (channels 0, 1 = joints): ``"estimate"`` and
        ``"compensation"`` (the channel reads ``magnitude``, which may be NaN or huge: an
        estimator blown up, a GP returning garbage). On the torque the actuator applies
        (channels 0, 1): ``"saturation"`` (clipped to ``|tau| <= magnitude``),
        ``"torque_dropout"`` (zero), ``"torque_spike"`` (``magnitude`` N m more), and on the
        whole command (``channel`` None): ``"delay"`` (the command of ``magnitude`` ticks
        earlier is applied: a control-period overrun) and ``"jitter"`` (a seeded random
        0..``magnitude`` ticks earlier, drawn per tick).
    start : float
        Start time, s.
    duration : float
        Length of the window, s (> 0; infinite by default: the fault stays).
    channel : int or None
        Channel of the target (see ``kind``); None means all its channels.
    magnitude : float or None
        Offset (rad, rad/s or N m), value (rad/s^2, NaN allowed), limit (N m, >= 0) or delay
        (whole ticks >= 1) by kind; None for the kinds without one.
    """

    kind: str
    start: float
    duration: float = math.inf
    channel: int | None = None
    magnitude: float | None = None

    def __post_init__(self) -> None:
        check_choice("kind", self.kind, FAULT_KINDS)
        object.__setattr__(self, "start", check_real("start", self.start))
        object.__setattr__(self, "duration", check_real("duration", self.duration, low=0.0,
                                                         low_inclusive=False, allow_inf=True))
        target, meaning = KINDS[self.kind]
        if self.channel is not None:
            if self.kind in ("delay", "jitter"):
                raise ValueError(f"channel must be None for a {self.kind!r} fault (it delays "
                                 f"the whole command), got {self.channel!r}")
            n = TARGETS[target]
            channel = check_int("channel", self.channel, low=0)
            if channel >= n:
                raise ValueError(f"channel must be in 0..{n - 1} for a {self.kind!r} fault "
                                 f"(the {target}), got {channel}")
            object.__setattr__(self, "channel", channel)
        object.__setattr__(self, "magnitude", _magnitude(self.kind, meaning, self.magnitude))

    @property
    def target(self) -> str:
        """The signal the fault acts on: a key of :data:`TARGETS`."""
        return KINDS[self.kind][0]

    def ticks(self, t0: float, control_dt: float) -> tuple[int, int]:
        """The window as control tick indices ``[k0, k1)`` of a run starting at ``t0``."""
        k0 = math.ceil((self.start - t0) / control_dt - 1e-9)
        if math.isinf(self.duration):
            return k0, np.iinfo(np.int64).max
        k1 = math.ceil((self.start + self.duration - t0) / control_dt - 1e-9)
        return k0, max(k0 + 1, k1)

    def to_dict(self) -> dict:
        """JSON-serialisable description for result metadata."""
        return {"kind": self.kind, "start": self.start, "duration": self.duration,
                "channel": self.channel, "magnitude": self.magnitude}


def _magnitude(kind: str, meaning: str | None, value) -> float | None:
    if meaning is None:
        if value is not None:
            raise ValueError(f"magnitude must be None for a {kind!r} fault, got "
                             f"{describe(value)}")
        return None
    if value is None:
        raise ValueError(f"magnitude is required for a {kind!r} fault (the {meaning})")
    if meaning == "ticks":
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        return check_int("magnitude", value, low=1)
    if meaning == "value":
        if isinstance(value, float | np.floating) and math.isnan(value):
            return math.nan  # NaN (like an infinity) is what such a fault is for
        return check_real("magnitude", value, allow_inf=True)
    return check_real("magnitude", value, low=0.0 if meaning == "limit" else None)


class FaultParams(NamedTuple):
    """Parameters of the :class:`Faults` kernels: one entry per spec."""

    target: np.ndarray  #: (n,) int64 index of TARGETS
    kind: np.ndarray  #: (n,) int64 index of FAULT_KINDS
    k0: np.ndarray  #: (n,) int64 first active tick
    k1: np.ndarray  #: (n,) int64 first tick after the window
    channel: np.ndarray  #: (n,) int64, -1 for all channels
    magnitude: np.ndarray  #: (n,) float64 (0 where none)
    seed: int  #: seed of the jitter draws
    ring: int  #: length of the torque ring buffer: 1 + the largest total delay


class FaultState(NamedTuple):
    """Carried state of the :class:`Faults` kernels."""

    hold: np.ndarray  #: (n, 4) per spec, the last sample of each channel before its window
    ring: np.ndarray  #: (ring, 2) the supervisor's outputs of the last ticks, slot k % ring


# --- kernels -----------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _channels(channel, n):  # pragma: no cover - compiled
    return (0, n) if channel < 0 else (channel, channel + 1)


@njit(cache=True, error_model="numpy")
def _faults_measure(t, k, y, p, s):  # pragma: no cover - compiled
    mask = np.int64(0)
    for i in range(p.kind.shape[0]):
        if p.target[i] != _T_MEASUREMENT:
            continue
        kind, on = p.kind[i], p.k0[i] <= k < p.k1[i]
        lo, hi = _channels(p.channel[i], 4)
        for ch in range(lo, hi):
            if not on:
                if kind == F_HOLD:
                    s.hold[i, ch] = y[ch]
                continue
            if kind == F_DROPOUT:
                y[ch] = math.nan
            elif kind == F_HOLD:
                y[ch] = s.hold[i, ch]
            else:
                y[ch] += p.magnitude[i]
            mask |= fault_bit(kind, ch)
    return mask


@njit(cache=True, error_model="numpy")
def _override(k, v, p, target):  # pragma: no cover - compiled
    # the channels of the target's active specs read their magnitude
    mask = np.int64(0)
    for i in range(p.kind.shape[0]):
        if p.target[i] == target and p.k0[i] <= k < p.k1[i]:
            lo, hi = _channels(p.channel[i], 2)
            for ch in range(lo, hi):
                v[ch] = p.magnitude[i]
                mask |= fault_bit(p.kind[i], ch)
    return mask


@njit(cache=True, error_model="numpy")
def _faults_estimate(t, k, est, p, s):  # pragma: no cover - compiled
    return _override(k, est, p, _T_ESTIMATE)


@njit(cache=True, error_model="numpy")
def _faults_compensation(t, k, c, p, s):  # pragma: no cover - compiled
    return _override(k, c, p, _T_COMPENSATION)


_MIX1, _MIX2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


@njit(cache=True, error_model="numpy")
def jitter_draw(seed, i, k, top):  # pragma: no cover - compiled
    """Delay in ticks, uniform on ``0..top``, of spec ``i`` at tick ``k`` (splitmix64 of the
    three: deterministic, and independent of how the run is cut into chunks)."""
    x = (np.uint64(seed) * _GOLDEN) ^ (np.uint64(i) * _MIX1) ^ (np.uint64(k) * _MIX2)
    x += _GOLDEN
    x = (x ^ (x >> np.uint64(30))) * _MIX1
    x = (x ^ (x >> np.uint64(27))) * _MIX2
    x ^= x >> np.uint64(31)
    return np.int64(x % np.uint64(top + 1))


@njit(cache=True, error_model="numpy")
def _faults_torque(t, k, tau1, tau2, p, s):  # pragma: no cover - compiled
    n, ring = p.kind.shape[0], p.ring
    slot = k % ring
    s.ring[slot, 0], s.ring[slot, 1] = tau1, tau2
    mask, late = np.int64(0), np.int64(0)
    for i in range(n):
        if p.k0[i] <= k < p.k1[i] and (p.kind[i] == F_DELAY or p.kind[i] == F_JITTER):
            top = np.int64(p.magnitude[i])
            late += top if p.kind[i] == F_DELAY else jitter_draw(p.seed, i, k, top)
            mask |= fault_bit(p.kind[i], 0) | fault_bit(p.kind[i], 1)
    if late > 0:
        slot = (k - late) % ring
        tau1, tau2 = s.ring[slot, 0], s.ring[slot, 1]
    for i in range(n):
        kind = p.kind[i]
        if p.target[i] != _T_TORQUE or kind == F_DELAY or kind == F_JITTER \
                or not p.k0[i] <= k < p.k1[i]:
            continue
        lo, hi = _channels(p.channel[i], 2)
        for ch in range(lo, hi):
            v = tau1 if ch == 0 else tau2
            m = p.magnitude[i]
            if kind == F_SATURATION:
                v = min(max(v, -m), m)
            elif kind == F_TORQUE_DROPOUT:
                v = 0.0
            else:
                v += m
            if ch == 0:
                tau1 = v
            else:
                tau2 = v
            mask |= fault_bit(kind, ch)
    return tau1, tau2, mask, late


@njit(cache=True, error_model="numpy")
def _no_signal_fault(t, k, v, p, s):  # pragma: no cover - compiled
    return np.int64(0)


@njit(cache=True, error_model="numpy")
def _no_torque_fault(t, k, tau1, tau2, p, s):  # pragma: no cover - compiled
    return tau1, tau2, np.int64(0), np.int64(0)


# --- components --------------------------------------------------------------------------


class NoFaults(FaultInjector):
    """The default: no fault is injected (the kernels pass every signal through)."""

    def kernels(self):
        return {"measure": _no_signal_fault, "estimate": _no_signal_fault,
                "compensation": _no_signal_fault, "torque": _no_torque_fault}


class Faults(FaultInjector):
    """Injects a list of :class:`Fault` specs, applied in list order at each slot.

    Several faults may be combined, also on one channel (a spike on a held channel, a
    saturation after a delay). On the torque, the delays of the active ``"delay"`` and
    ``"jitter"`` specs add up and act first (the command arrives late); the other torque
    faults then act, in list order, on what arrives.

    Parameters
    ----------
    faults : sequence of Fault or dict
        The specs; a dict holds a :class:`Fault`'s fields.
    seed : int
        Seed of the jitter draws (>= 0): same specs and seed give the same delays.

    Examples
    --------
    >>> faults = Faults([Fault("spike", 0.5, 1e-3, channel=0, magnitude=0.2),
    ...                  {"kind": "delay", "start": 1.0, "duration": 0.1, "magnitude": 3}])
    >>> result = rehabgp.simulate(2.0, 1e-4, control_dt=1e-3, faults=faults)
    >>> result.events()  # what was injected, and what the loop detected, with times
    """

    def __init__(self, faults=(), seed: int = 0) -> None:
        specs = []
        for i, f in enumerate(faults):
            try:
                if isinstance(f, dict):
                    unknown = set(f) - set(Fault.__dataclass_fields__)
                    if unknown:
                        raise ValueError(f"unknown field(s) {sorted(unknown)}; expected "
                                         f"{list(Fault.__dataclass_fields__)}")
                    f = Fault(**f)
                elif not isinstance(f, Fault):
                    raise TypeError(f"must be a Fault or a dict, got {describe(f)}")
            except (TypeError, ValueError) as exc:
                raise type(exc)(f"faults[{i}]: {exc}") from None
            specs.append(f)
        self.faults = tuple(specs)
        self.seed = check_int("seed", seed, low=0)

    @property
    def ring(self) -> int:
        """Length of the torque ring buffer: one more than the largest total delay."""
        return 1 + sum(f.magnitude for f in self.faults if f.kind in ("delay", "jitter"))

    def kernels(self):
        return {"measure": _faults_measure, "estimate": _faults_estimate,
                "compensation": _faults_compensation, "torque": _faults_torque}

    def params(self, ctx) -> FaultParams:
        windows = [f.ticks(ctx.t0, ctx.control_dt) for f in self.faults]
        ints = lambda v: np.array(v, dtype=np.int64)  # noqa: E731
        return FaultParams(
            target=ints([list(TARGETS).index(f.target) for f in self.faults]),
            kind=ints([FAULT_KINDS.index(f.kind) for f in self.faults]),
            k0=ints([w[0] for w in windows]), k1=ints([w[1] for w in windows]),
            channel=ints([-1 if f.channel is None else f.channel for f in self.faults]),
            magnitude=np.array([0.0 if f.magnitude is None else f.magnitude
                                for f in self.faults], dtype=float),
            seed=self.seed, ring=self.ring)

    def initial_state(self, ctx) -> FaultState:
        # a hold from the first tick repeats the initial state; the ring starts at zero torque
        return FaultState(hold=np.tile(np.asarray(ctx.x0, dtype=float), (len(self.faults), 1)),
                          ring=np.zeros((self.ring, 2)))

    def to_dict(self) -> dict:
        return {"type": "Faults", "seed": self.seed,
                "faults": [f.to_dict() for f in self.faults]}

    def __repr__(self) -> str:
        return f"Faults({list(self.faults)!r}, seed={self.seed})"
