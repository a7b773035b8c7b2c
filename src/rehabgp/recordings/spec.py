"""What a recording holds and how to read it: the ``[recording]`` table of ``rehabgp identify``.

:class:`RecordingSpec` maps the recording's columns (CSV, Parquet) or topic fields (ROS 2 bags,
MCAP) to the signals the estimator needs, with their units, and sets the cleaning policy. Its
constructor's defaults are the defaults of the ``[recording]`` table (documented in
``docs/recordings.md``); :func:`spec_from_table` builds one from a parsed table and names the
key of a bad value.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, fields

from rehabgp._validation import check_choice, check_int, check_real, describe
from rehabgp.recordings.differentiate import SavitzkyGolay

__all__ = ["ANGLE_UNITS", "FORMATS", "SATURATION_POLICIES", "SIGNALS", "TIME_UNITS",
           "RecordingError", "RecordingSpec", "spec_from_table"]

#: file formats; "auto" picks one from the path (.csv, .parquet, a bag folder or .mcap / .db3)
FORMATS = ("auto", "csv", "parquet", "ros2")
#: seconds per unit of the time stamps
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
#: radians per unit of the angles (rates are in the same unit per second)
ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
#: what to do with torque saturation plateaus
SATURATION_POLICIES = ("split", "keep", "refuse")
#: the signals a recording maps, required first; the rates and the measured torques are optional
SIGNALS = ("t", "q1", "q2", "tau1", "tau2", "qd1", "qd2", "tau_measured1", "tau_measured2")
REQUIRED = SIGNALS[:5]


class RecordingError(ValueError):
    """A recording that cannot be used as it is (the message is one line: what, where, how to
    fix it)."""


@dataclass(frozen=True)
class RecordingSpec:
    """Column mapping, units and cleaning policy of a recording.

    Parameters
    ----------
    format : {"auto", "csv", "parquet", "ros2"}
        File format; ``"auto"`` decides from the path: ``.csv``, ``.parquet``, and a folder
        (a ROS 2 bag with its ``metadata.yaml``) or a ``.mcap`` / ``.db3`` file for ``"ros2"``.
    t, q1, q2, tau1, tau2 : str
        Columns (CSV, Parquet) of the time stamps, the joint angles and the commanded torques
        (N m). In a bag, each is ``"/topic:field[index]"`` (for example
        ``"/joint_states:position[0]"``); ``t`` is ``"header"`` (the messages' header stamps;
        the receive time of a message without a header) or ``"log"`` (the bag's receive
        time). The rows are the messages of the topic of ``q1``; a signal on another topic is
        interpolated linearly onto their times (NaN outside its span).
    qd1, qd2 : str, optional
        Columns of the measured joint rates; estimated from the angles by the differentiator
        when omitted.
    tau_measured1, tau_measured2 : str, optional
        Columns of a measured joint torque (N m); when given, the estimator runs on it instead
        of the commanded torque.
    time_unit : {"s", "ms", "us", "ns"}
        Unit of the time stamps.
    angle_unit : {"rad", "deg"}
        Unit of the angles (and, per second, of the rates).
    period : float, optional
        Estimator period in s; the median time step of the recording by default (made
        exactly ``1 / rate`` when within 1e-6 of a whole rate in Hz).
    max_gap : float, optional
        A step between two time stamps longer than this (s) splits the recording into segments
        that are processed separately; shorter gaps are bridged by the resampling. Five
        estimator periods by default.
    min_segment : float
        Segments shorter than this (s) are dropped (and reported).
    sort : bool
        Sort rows whose time stamps go backwards (reported) instead of refusing the recording.
    saturation : {"split", "keep", "refuse"}
        Torque saturation plateaus (a torque held at the largest magnitude of its joint for
        ``plateau_rows`` rows or more): cut out like a gap, kept, or refused.
    plateau_rows : int
        Shortest run of rows at the torque's extreme counted as a plateau (>= 2).
    savgol_window : float
        Length in s of the Savitzky-Golay differentiator's window (rounded to an odd number
        of periods, at least ``savgol_order + 2``).
    savgol_order : int
        Polynomial order of the Savitzky-Golay differentiator (>= 1).
    """

    format: str = "auto"
    t: str = "t"
    q1: str = "q1"
    q2: str = "q2"
    tau1: str = "tau1"
    tau2: str = "tau2"
    qd1: str | None = None
    qd2: str | None = None
    tau_measured1: str | None = None
    tau_measured2: str | None = None
    time_unit: str = "s"
    angle_unit: str = "rad"
    period: float | None = None
    max_gap: float | None = None
    min_segment: float = 1.0
    sort: bool = False
    saturation: str = "split"
    plateau_rows: int = 5
    savgol_window: float = SavitzkyGolay.window  # the differentiator's own defaults
    savgol_order: int = SavitzkyGolay.order

    def __post_init__(self) -> None:
        check_choice("format", self.format, FORMATS)
        check_choice("time_unit", self.time_unit, tuple(TIME_UNITS))
        check_choice("angle_unit", self.angle_unit, tuple(ANGLE_UNITS))
        check_choice("saturation", self.saturation, SATURATION_POLICIES)
        for name in SIGNALS:
            value = getattr(self, name)
            if value is None and name not in REQUIRED:
                continue
            if not isinstance(value, str) or not value:
                raise TypeError(f"{name} must be a non-empty column name (str), got "
                                f"{describe(value)}")
        for pair in (("qd1", "qd2"), ("tau_measured1", "tau_measured2")):
            if (getattr(self, pair[0]) is None) != (getattr(self, pair[1]) is None):
                raise ValueError(f"{pair[0]} and {pair[1]} must be given together, got "
                                 f"{pair[0]}={getattr(self, pair[0])!r}, "
                                 f"{pair[1]}={getattr(self, pair[1])!r}")
        for name in ("period", "max_gap"):
            if getattr(self, name) is not None:
                check_real(name, getattr(self, name), low=0.0, low_inclusive=False)
        check_real("min_segment", self.min_segment, low=0.0)
        check_real("savgol_window", self.savgol_window, low=0.0, low_inclusive=False)
        if not isinstance(self.sort, bool):
            raise TypeError(f"sort must be true or false, got {describe(self.sort)}")
        check_int("plateau_rows", self.plateau_rows, low=2)
        check_int("savgol_order", self.savgol_order, low=1)

    @property
    def has_rates(self) -> bool:
        """Whether the recording maps measured joint rates."""
        return self.qd1 is not None

    @property
    def has_measured_torque(self) -> bool:
        """Whether the recording maps measured joint torques."""
        return self.tau_measured1 is not None

    def columns(self) -> dict[str, str]:
        """Signal -> column (or topic field) of every mapped signal."""
        return {name: getattr(self, name) for name in SIGNALS if getattr(self, name) is not None}

    def to_dict(self) -> dict:
        """JSON-serialisable description (the ``[recording]`` table with its defaults)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def spec_from_table(table: dict, where: str = "<config>") -> RecordingSpec:
    """A :class:`RecordingSpec` from a parsed ``[recording]`` table.

    Raises :class:`RecordingError` naming ``where``, the ``[recording] key`` and the allowed
    keys or values.
    """
    if not isinstance(table, dict):
        raise RecordingError(f"{where}: [recording] must be a table, got {describe(table)}")
    allowed = tuple(inspect.signature(RecordingSpec).parameters)
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise RecordingError(f"{where}: [recording] unknown key(s) {unknown}; allowed: "
                             f"{', '.join(allowed)}")
    try:
        return RecordingSpec(**table)
    except (TypeError, ValueError) as exc:
        raise RecordingError(f"{where}: [recording] {exc}") from None
