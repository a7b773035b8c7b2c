"""From a recording as read to uniform segments the estimator can run on, with a report.

:func:`prepare` applies the documented policy (``docs/recordings.md``), in this order:

1. units: time stamps to s (``time_unit``), angles and rates to rad and rad/s (``angle_unit``);
2. rows with an empty, non-numeric or non-finite mapped cell are dropped (the gap they leave is
   handled by step 6 like any other);
3. time stamps that go backwards are refused, or sorted with ``sort = true``; rows repeating
   the previous time stamp are dropped (the first is kept);
4. angles beyond 2 pi rad, rates beyond 50 rad/s (the simulator's joint envelope) and a median
   time step outside 1 us .. 0.1 s are refused as wrong units;
5. torque saturation plateaus (a torque at its joint's largest magnitude, unchanged over
   ``plateau_rows`` rows or more) are cut out like a gap (``saturation = "split"``), kept or
   refused;
6. a step between time stamps longer than ``max_gap`` splits the recording into segments,
   processed separately and never interpolated across; segments shorter than ``min_segment``
   are dropped;
7. each segment is put on the estimator's grid ``t0 + k * period`` (``period`` is
   ``[recording] period``, or the median time step, made ``1 / rate`` when within 1e-6 of a
   whole rate in Hz): a segment already on it
   (every stamp within 1e-6 periods) is used as it is, any other is resampled, angles and
   rates by linear interpolation and torques by zero-order hold (the last sample at or before
   the instant, as a digital controller holds its command);
8. joint rates, when the recording has none, are estimated from the angles by the
   Savitzky-Golay differentiator (:mod:`rehabgp.recordings.differentiate`).

Every problem is reported with the rows it concerns (:class:`Issue`); a refusal raises
:class:`~rehabgp.recordings.spec.RecordingError` with one line naming the rows and the fix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rehabgp.core.sensor import JointLimits
from rehabgp.recordings.differentiate import SavitzkyGolay, angle_noise
from rehabgp.recordings.readers import Table
from rehabgp.recordings.spec import ANGLE_UNITS, TIME_UNITS, RecordingError, RecordingSpec

__all__ = ["GRID_TOLERANCE", "MAX_GAP_PERIODS", "Issue", "PreparedRecording", "Segment",
           "prepare"]

#: default ``max_gap`` in estimator periods
MAX_GAP_PERIODS = 5
#: a segment whose stamps are all within this many periods of the grid is not resampled
GRID_TOLERANCE = 1e-6
#: plausible median time steps, s (outside: the time unit is wrong)
PERIOD_RANGE = (1e-6, 0.1)
#: rows listed in a message (all are in the report)
SHOWN_ROWS = 5


@dataclass
class Issue:
    """One kind of problem found in a recording, the rows it concerns and what was done."""

    kind: str  #: "nan", "backwards", "duplicate", "saturation", "gap" or "short_segment"
    rows: np.ndarray  #: row numbers in the file
    action: str  #: "dropped", "sorted", "split" or "kept"
    detail: str  #: one line of explanation

    def to_dict(self) -> dict:
        """JSON-serialisable form (every row listed)."""
        return {"kind": self.kind, "n_rows": int(self.rows.size),
                "rows": [int(r) for r in self.rows], "action": self.action,
                "detail": self.detail}


@dataclass
class Segment:
    """A stretch of the recording on the estimator's uniform grid.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Grid instants, s.
    y : ndarray, shape (n, 4)
        Measured state ``[q1, q2, qd1, qd2]`` (rad, rad/s), the rates estimated when the
        recording has none.
    tau : ndarray, shape (n, 2)
        Torque the estimator runs on (the measured one when given, else the commanded), N m.
    tau_cmd : ndarray, shape (n, 2)
        Commanded torque, N m.
    rows : tuple of int
        First and last row of the file in the segment.
    resampled : bool
        Whether the segment was interpolated onto the grid.
    """

    t: np.ndarray
    y: np.ndarray
    tau: np.ndarray
    tau_cmd: np.ndarray
    rows: tuple
    resampled: bool

    @property
    def duration(self) -> float:
        """Length of the segment, s."""
        return float(self.t[-1] - self.t[0])

    def to_dict(self) -> dict:
        """Summary for the report."""
        return {"t_start": float(self.t[0]), "t_end": float(self.t[-1]),
                "n_ticks": int(self.t.size), "rows": [int(r) for r in self.rows],
                "resampled": self.resampled}


@dataclass
class PreparedRecording:
    """The segments of a cleaned recording and the report of what was found and done."""

    segments: list
    period: float  #: estimator period, s
    issues: list
    spec: RecordingSpec
    source: str
    n_rows: int  #: data rows read
    rates: dict = field(default_factory=dict)  #: where the rates come from, and its figures

    def report(self) -> dict:
        """JSON-serialisable report (``recording.json`` of ``rehabgp identify``)."""
        return {
            "source": self.source, "n_rows": self.n_rows, "period": self.period,
            "interpolation": ("none: every segment on the estimator grid" if not any(
                s.resampled for s in self.segments) else
                "angles and rates linear, torques zero-order hold"),
            "rates": self.rates,
            "torque": "measured" if self.spec.has_measured_torque else "commanded",
            "segments": [s.to_dict() for s in self.segments],
            "issues": [i.to_dict() for i in self.issues],
            "recording": self.spec.to_dict(),
        }


def _rows_text(rows: np.ndarray) -> str:
    shown = ", ".join(str(int(r)) for r in rows[:SHOWN_ROWS])
    more = f" and {rows.size - SHOWN_ROWS} more" if rows.size > SHOWN_ROWS else ""
    return f"row{'s' if rows.size > 1 else ''} {shown}{more}"


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``(start, stop)`` index ranges of the runs of True in ``mask``."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def _plateaus(tau: np.ndarray, min_rows: int) -> np.ndarray:
    """Rows of a torque held unchanged at its largest magnitude for ``min_rows`` rows or more."""
    out = np.zeros(tau.size, dtype=bool)
    peak = np.max(np.abs(tau)) if tau.size else 0.0
    if peak == 0.0:
        return out
    at = np.abs(tau) >= peak * (1.0 - 1e-9)
    for a, b in _runs(at):
        # a run at the extreme may switch sign (+peak to -peak): split it where it changes
        vals = tau[a:b]
        cuts = np.flatnonzero(np.diff(vals) != 0) + 1
        for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, vals.size]):
            if hi - lo >= min_rows:
                out[a + lo:a + hi] = True
    return out


def _round_period(step: float) -> float:
    """The median time step, made exactly ``1 / rate`` when within 1e-6 of a whole rate in Hz
    (so that a 1 kHz logger's stamps, k * 0.001 with rounding errors, give 0.001 s)."""
    rate = round(1.0 / step)
    return 1.0 / rate if rate >= 1 and abs(1.0 / step - rate) <= 1e-6 * rate else step


def prepare(table: Table, spec: RecordingSpec) -> PreparedRecording:
    """Clean ``table`` by the policy of the module docstring; see :class:`PreparedRecording`.

    Raises :class:`RecordingError` (one line) for what the policy refuses.
    """
    src = table.source
    if len(table) < 2:
        raise RecordingError(f"{src}: {len(table)} data row(s), need at least 2")
    data, col = _converted(table, spec)  # step 1
    rows = np.asarray(table.rows)
    issues: list[Issue] = []
    data, rows = _drop_nonfinite(data, rows, col, spec, issues, src)  # step 2
    data, rows = _ordered(data, rows, spec, issues, src)  # step 3
    period, max_gap = _check_units(data, rows, col, spec, src)  # step 4
    data, rows, brk = _cut_saturation(data, rows, col, spec, issues, src)  # step 5
    diff = SavitzkyGolay(spec.savgol_window, spec.savgol_order)
    segments = _segments(data, rows, brk, col, spec, period, max_gap, diff, issues,
                         src)  # steps 6 and 7
    if spec.has_rates:  # step 8
        rates = {"source": "measured"}
    else:
        longest = max(segments, key=lambda s: s.t.size)
        rates = {"source": "estimated",
                 **diff.properties(period, angle_noise(longest.y[:, :2]))}
    return PreparedRecording(segments, period, issues, spec, src, len(table), rates)


def _converted(table: Table, spec: RecordingSpec) -> tuple[np.ndarray, dict]:
    """The mapped columns as one float array in s, rad and rad/s, and each name's column."""
    c = table.columns
    scale_t = 1.0 if table.format == "ros2" else TIME_UNITS[spec.time_unit]
    ang = ANGLE_UNITS[spec.angle_unit]
    names = ["t", "q1", "q2", "tau1", "tau2"]
    if spec.has_rates:
        names += ["qd1", "qd2"]
    if spec.has_measured_torque:
        names += ["tau_measured1", "tau_measured2"]
    data = np.column_stack([np.asarray(c[n], float) for n in names])
    data[:, 0] *= scale_t
    data[:, 1:3] *= ang
    if spec.has_rates:
        data[:, 5:7] *= ang
    return data, {n: i for i, n in enumerate(names)}


def _drop_nonfinite(data, rows, col: dict, spec: RecordingSpec, issues: list, src: str):
    """Rows with an empty, non-numeric or non-finite mapped cell dropped."""
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        which = [f"{n} ({getattr(spec, n)!r})" for n in col
                 if not np.isfinite(data[:, col[n]]).all()]
        issues.append(Issue("nan", rows[bad], "dropped",
                            f"empty, non-numeric or non-finite cells in {', '.join(which)}"))
        data, rows = data[~bad], rows[~bad]
    if data.shape[0] < 2:
        raise RecordingError(f"{src}: fewer than 2 rows with every mapped column a number")
    return data, rows


def _ordered(data, rows, spec: RecordingSpec, issues: list, src: str):
    """Backward time stamps refused (or sorted with ``sort``), repeated ones dropped."""
    back = np.flatnonzero(np.diff(data[:, 0]) < 0) + 1
    if back.size:
        if not spec.sort:
            raise RecordingError(f"{src}: time stamps go backwards at {_rows_text(rows[back])}; "
                                 f"fix the recording or set [recording] sort = true to sort "
                                 f"its rows by time")
        issues.append(Issue("backwards", rows[back], "sorted",
                            "time stamps earlier than the previous row's; rows sorted by time"))
        order = np.argsort(data[:, 0], kind="stable")
        data, rows = data[order], rows[order]
    dup = np.flatnonzero(np.diff(data[:, 0]) == 0) + 1
    if dup.size:
        issues.append(Issue("duplicate", rows[dup], "dropped",
                            "time stamp equal to the previous row's; the first row is kept"))
        keep = np.ones(data.shape[0], dtype=bool)
        keep[dup] = False
        data, rows = data[keep], rows[keep]
    return data, rows


def _check_units(data, rows, col: dict, spec: RecordingSpec, src: str) -> tuple[float, float]:
    """Angles, rates and the median time step refused when implausible (wrong units); returns
    the estimator period and ``max_gap``, s."""
    limits = JointLimits()
    unit_hint = ("are they in degrees? set [recording] angle_unit = 'deg'"
                 if spec.angle_unit == "rad" else "check [recording] angle_unit")
    for sig, bound, what in (("q", limits.q_max[0], "joint angles"),
                             ("qd", limits.qd_max[0], "joint rates")):
        if sig == "qd" and not spec.has_rates:
            continue
        vals = data[:, [col[f"{sig}1"], col[f"{sig}2"]]]
        over = np.flatnonzero((np.abs(vals) > bound).any(axis=1))
        if over.size:
            unit = "rad" if sig == "q" else "rad/s"
            raise RecordingError(f"{src}: {what} up to {np.abs(vals).max():.4g} {unit} at "
                                 f"{_rows_text(rows[over])} exceed {bound:.4g} {unit}; "
                                 f"{unit_hint}")
    if data.shape[0] < 2:
        raise RecordingError(f"{src}: fewer than 2 distinct time stamps")
    median = float(np.median(np.diff(data[:, 0])))
    if not PERIOD_RANGE[0] <= median <= PERIOD_RANGE[1]:
        raise RecordingError(f"{src}: median time step {median:.4g} s after conversion from "
                             f"[recording] time_unit = {spec.time_unit!r} is outside "
                             f"{PERIOD_RANGE[0]:g} .. {PERIOD_RANGE[1]:g} s; check time_unit")
    period = _round_period(median) if spec.period is None else spec.period
    max_gap = MAX_GAP_PERIODS * period if spec.max_gap is None else spec.max_gap
    if max_gap < period:
        raise RecordingError(f"{src}: [recording] max_gap = {max_gap!r} s is shorter than the "
                             f"estimator period {period:.4g} s")
    return period, max_gap


def _cut_saturation(data, rows, col: dict, spec: RecordingSpec, issues: list, src: str):
    """Torque saturation plateaus refused, kept or cut out (``saturation``); returns the data,
    its rows and the mask of the rows where a segment starts after a cut."""
    tau_names = ["tau1", "tau2"] + (["tau_measured1", "tau_measured2"]
                                    if spec.has_measured_torque else [])
    sat = np.zeros(data.shape[0], dtype=bool)
    for n in tau_names:
        sat |= _plateaus(data[:, col[n]], spec.plateau_rows)
    brk = np.zeros(data.shape[0], dtype=bool)  # a segment starts at this row
    if sat.any():
        detail = (f"torque held at its largest magnitude for >= {spec.plateau_rows} rows "
                  f"(saturation)")
        if spec.saturation == "refuse":
            raise RecordingError(f"{src}: torque saturation plateaus at {_rows_text(rows[sat])}"
                                 f"; set [recording] saturation = 'split' to cut them out or "
                                 f"'keep' to use them")
        issues.append(Issue("saturation", rows[sat],
                            "kept" if spec.saturation == "keep" else "split", detail))
        if spec.saturation == "split":
            after = np.r_[False, sat[:-1]] & ~sat  # first row after a plateau
            brk |= after
            data, rows, brk = data[~sat], rows[~sat], brk[~sat]
    if data.shape[0] < 2:
        raise RecordingError(f"{src}: nothing left after cutting out the saturation plateaus")
    return data, rows, brk


def _segments(data, rows, brk, col: dict, spec: RecordingSpec, period: float, max_gap: float,
              diff: SavitzkyGolay, issues: list, src: str) -> list[Segment]:
    """The recording split at gaps longer than ``max_gap`` (and at the cuts ``brk``), short
    segments dropped, each of the others on the estimator's grid (:func:`_segment`)."""
    steps = np.diff(data[:, 0])
    gap = np.r_[False, steps > max_gap]
    if gap.any():
        lengths = ", ".join(f"{s:.4g}" for s in steps[gap[1:]][:SHOWN_ROWS])
        issues.append(Issue("gap", rows[gap], "split",
                            f"time steps of {lengths} s longer than max_gap = {max_gap:.4g} s "
                            f"before these rows; segments processed separately"))
    brk = brk | gap
    starts = np.flatnonzero(np.r_[True, brk[1:]])
    stops = np.r_[starts[1:], data.shape[0]]
    segments, short = [], []
    for a, b in zip(starts, stops):
        part = data[a:b]
        if b - a < 2 or part[-1, 0] - part[0, 0] < spec.min_segment:
            short.append((a, b))
            continue
        segments.append(_segment(part, rows[a:b], col, spec, period, diff))
    if short:
        dropped = np.concatenate([rows[a:b] for a, b in short])
        issues.append(Issue("short_segment", dropped, "dropped",
                            f"{len(short)} segment(s) shorter than min_segment = "
                            f"{spec.min_segment:g} s"))
    if not segments:
        raise RecordingError(f"{src}: no segment of at least min_segment = "
                             f"{spec.min_segment:g} s remains after the cleaning "
                             f"({len(issues)} kind(s) of problem; see the rows reported)")
    return segments


def _segment(part: np.ndarray, rows: np.ndarray, col: dict, spec: RecordingSpec,
             period: float, diff: SavitzkyGolay) -> Segment:
    t = part[:, 0]
    m = math.floor((t[-1] - t[0]) / period + 1e-9) + 1
    grid = t[0] + period * np.arange(m)
    on_grid = m == t.size and np.max(np.abs(t - grid)) <= GRID_TOLERANCE * period
    take = [col["q1"], col["q2"]] + ([col["qd1"], col["qd2"]] if spec.has_rates else [])
    cmd = part[:, [col["tau1"], col["tau2"]]]
    meas = (part[:, [col["tau_measured1"], col["tau_measured2"]]]
            if spec.has_measured_torque else cmd)
    if on_grid:
        grid, states = t.copy(), part[:, take]
    else:
        states = np.column_stack([np.interp(grid, t, part[:, i]) for i in take])
        hold = np.searchsorted(t, grid + GRID_TOLERANCE * period, side="right") - 1
        cmd, meas = cmd[hold], meas[hold]
    if not spec.has_rates:
        states = np.column_stack([states, diff.differentiate(states, period)])
    return Segment(grid, np.ascontiguousarray(states), np.ascontiguousarray(meas),
                   np.ascontiguousarray(cmd), (int(rows[0]), int(rows[-1])), not on_grid)
