"""Exercises from a recorded motion: joint angles from a CSV file as a controller reference.

:func:`read_motion` reads two angle columns (and a time column, or a sample rate), converts the
unit, maps the recording's sign and zero to the robot's ``q`` (``scale``, then ``offset``),
resamples onto a uniform grid, smooths with a zero-phase low-pass filter and, with ``loop``,
repeats the recording to cover the run. The result is a
:class:`~rehabgp.signals.SampledReference` (the EMG front end's reference): a cubic spline
whose first two derivatives the controller tracks, evaluated by the controller's own kernel.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from rehabgp._validation import as_array, check_choice, check_real, describe
from rehabgp.recordings.readers import read_csv_columns
from rehabgp.recordings.spec import ANGLE_UNITS, TIME_UNITS
from rehabgp.signals import SampledReference

__all__ = ["RecordedMotion", "read_motion"]

#: order of the zero-phase Butterworth smoothing filter (applied forwards and backwards)
FILTER_ORDER = 2
#: rows sosfiltfilt pads each end with (its default for this order)
PADDING = 3 * (2 * FILTER_ORDER + 1)


class RecordedMotion(SampledReference):
    """A :class:`~rehabgp.signals.SampledReference` read from a recording, with its source.

    Built by :func:`read_motion`; ``source`` (file, columns, units, processing) is what
    :meth:`to_dict` adds to the run's metadata.
    """

    def __init__(self, t, values, source: dict) -> None:
        super().__init__(t, values)
        self.source = dict(source)

    def to_dict(self) -> dict:
        return {**super().to_dict(), "type": "RecordedMotion", **self.source}

    def __repr__(self) -> str:
        return f"RecordedMotion({self.source.get('file')!r}, n={self.t.size})"


def _pair(name: str, value) -> np.ndarray:
    return as_array(name, np.broadcast_to(np.asarray(value, dtype=float), (2,)), shape=(2,))


def read_motion(file, columns, *, unit: str = "rad", time: str | None = None,
                time_unit: str = "s", sample_rate: float | None = None, scale=(1.0, 1.0),
                offset=(0.0, 0.0), speed: float = 1.0, loop: bool = False,
                duration: float | None = None, cutoff: float | None = 6.0) -> RecordedMotion:
    """A reference (value, rate, acceleration) from joint angles recorded in a CSV file.

    Parameters
    ----------
    file : str or Path
        CSV file with a header row of column names.
    columns : sequence of 2 str
        Columns of the two joints' angles (``q1``, ``q2``).
    unit : {"rad", "deg"}
        Unit of the angle columns.
    time : str, optional
        Column of the time stamps (increasing; resampled linearly onto a uniform grid at their
        mean period when they are not uniform). Give it or ``sample_rate``.
    time_unit : {"s", "ms", "us", "ns"}
        Unit of the ``time`` column.
    sample_rate : float, optional
        Rows per second of a file without a time column, Hz.
    scale, offset : float or pair
        Per joint, ``q = scale * angle + offset`` (after the unit conversion; offset in rad):
        the sign and zero of the recording's convention mapped to the robot's ``q``, for
        example ``scale = [1, -1]`` for a knee flexion recorded positive when ``q2 < 0`` is
        flexion, as in the EMG front end.
    speed : float
        Playback speed (> 0): 0.5 plays the motion at half its recorded speed (twice as long,
        rates halved, accelerations quartered), as a slower rehabilitation exercise would.
    loop : bool
        Repeat the recording: it is one period, its last row followed one sample period later
        by its first; the smoothing is then periodic too. Without it the reference holds the
        last value (zero rate) after the recording ends.
    duration : float, optional
        Time the reference must cover, s (the exercise's duration): a looped recording is
        repeated that long; a recording without ``loop`` shorter than it raises.
    cutoff : float or None
        Cut-off of the zero-phase low-pass smoothing, Hz (below the Nyquist frequency of the
        recording, after ``speed``); 0 or ``None`` leaves the samples as they are (the spline
        interpolates them).
        The filter is a Butterworth of order 2 run forwards and backwards: no delay, gain
        1/2 at ``cutoff``.

    Returns
    -------
    RecordedMotion
        Starts at t = 0 (the first row).

    Raises
    ------
    ValueError
        For a missing file or column (the message lists those the file has), non-numeric or
        non-finite values, fewer than 4 rows, time stamps that do not increase, both or neither
        of ``time`` and ``sample_rate``, a cut-off at or above the Nyquist frequency, or a
        recording too short for ``duration`` without ``loop``.
    """
    path = Path(file)
    if isinstance(columns, str) or len(columns) != 2 or not all(
            isinstance(c, str) for c in columns):
        raise TypeError(f"columns must be 2 column names (q1, q2), got {describe(columns)}")
    unit = check_choice("unit", unit, tuple(ANGLE_UNITS))
    time_unit = check_choice("time_unit", time_unit, tuple(TIME_UNITS))
    if (time is None) == (sample_rate is None):
        raise ValueError(f"give the time column (time) or the sample_rate, not "
                         f"{'both' if time is not None else 'neither'}")
    if not isinstance(loop, bool):
        raise TypeError(f"loop must be true or false, got {describe(loop)}")
    scale, offset = _pair("scale", scale), _pair("offset", offset)
    wanted = {"q1": columns[0], "q2": columns[1]}
    if time is not None:
        wanted["t"] = time
    if not path.is_file():
        raise ValueError(f"{path}: no such motion file")
    data, _ = read_csv_columns(path, wanted)
    n = data["q1"].size
    if n < 4:
        raise ValueError(f"{path}: needs at least 4 rows of angles, got {n}")
    for sig, col in wanted.items():
        bad = np.flatnonzero(~np.isfinite(data[sig]))
        if bad.size:
            raise ValueError(f"{path}: column {col!r} has a missing or non-numeric value in "
                             f"data row {bad[0] + 1}")
    if time is not None:
        t = (data["t"] - data["t"][0]) * TIME_UNITS[time_unit]
        step = np.diff(t)
        if np.any(step <= 0):
            raise ValueError(f"{path}: column {time!r} must increase, it does not after data row "
                             f"{int(np.flatnonzero(step <= 0)[0]) + 1}")
        period = float(t[-1] / (n - 1))
    else:
        period = 1.0 / check_real("sample_rate", sample_rate, low=0.0, low_inclusive=False)
        t = np.arange(n) * period
    speed = check_real("speed", speed, low=0.0, low_inclusive=False)
    t, period = t / speed, period / speed
    q = np.column_stack([data["q1"], data["q2"]]) * ANGLE_UNITS[unit] * scale + offset
    grid = np.arange(n) * period
    if time is not None:
        q = np.column_stack([np.interp(grid, t, q[:, j]) for j in range(2)])
    if cutoff is not None:
        cutoff = check_real("cutoff", cutoff, low=0.0)
        if cutoff >= 0.5 / period:
            raise ValueError(f"cutoff must be below the recording's Nyquist frequency "
                             f"{0.5 / period:g} Hz, got {cutoff:g} Hz")
    if cutoff:
        if n <= PADDING:
            raise ValueError(f"{path}: smoothing needs more than {PADDING} rows, got {n}; "
                             f"set cutoff = 0 to use the samples as they are")
        q = _smooth(q, period, cutoff, loop)
    length = n * period if loop else grid[-1]
    if duration is not None:
        duration = check_real("duration", duration, low=0.0, low_inclusive=False)
        if not loop and duration > length + 1e-9 * length:
            raise ValueError(f"{path}: the recording lasts {length:g} s, less than the "
                             f"exercise's {duration:g} s; set loop = true or shorten the run")
    if loop:
        copies = max(1, math.ceil((duration or 0.0) / length)) + 1
        q = np.tile(q, (copies, 1))
        grid = np.arange(q.shape[0]) * period
    source = {"file": path.name, "columns": list(columns), "unit": unit,
              "time": time, "sample_rate": 1.0 / period, "scale": scale.tolist(),
              "offset": offset.tolist(), "speed": speed, "loop": loop, "cutoff": cutoff,
              "recording_s": float(length)}
    return RecordedMotion(grid, q, source)


def _smooth(q: np.ndarray, period: float, cutoff: float, loop: bool) -> np.ndarray:
    """Zero-phase low-pass of the samples; periodic (three copies, the middle kept) when
    the recording loops."""
    from scipy import signal

    sos = signal.butter(FILTER_ORDER, cutoff, btype="lowpass", fs=1.0 / period, output="sos")
    if not loop:
        return signal.sosfiltfilt(sos, q, axis=0)
    n = q.shape[0]
    return signal.sosfiltfilt(sos, np.tile(q, (3, 1)), axis=0)[n:2 * n]
