"""Readers of robot recordings: CSV, Parquet (pyarrow) and ROS 2 bags / MCAP (rosbags).

Each reader returns a :class:`Table`: the mapped signals as float arrays in the file's units
(one row per time stamp, in file order, unparsable or empty cells as NaN) and the number of
each row in the file, so that the cleaning can report problems by row. Rows are counted from
0, the first data row (in a CSV file, line ``row + 2``; in a bag, the index of the message on
the topic of ``q1``).
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rehabgp._io import require_file
from rehabgp.recordings.spec import RecordingError, RecordingSpec

__all__ = ["Table", "read_csv_columns", "read_table", "resolve_format"]


@dataclass
class Table:
    """Signals of a recording as read, before any cleaning.

    Attributes
    ----------
    columns : dict of str -> ndarray, shape (n,)
        Signal name (``"t"``, ``"q1"``, ...; see :data:`~rehabgp.recordings.spec.SIGNALS`)
        to its values in the recording's units, NaN where a cell was empty or not a number.
    rows : ndarray of int, shape (n,)
        Row number of each entry in the file.
    source : str
        The path read.
    format : str
        ``"csv"``, ``"parquet"`` or ``"ros2"``.
    """

    columns: dict
    rows: np.ndarray
    source: str
    format: str

    def __len__(self) -> int:
        return self.rows.shape[0]


#: a recording file larger than this is refused before it is read (parsing a CSV takes several
#: times its size in memory)
MAX_RECORDING_BYTES = 2 * 2**30


def resolve_format(path: Path, fmt: str) -> str:
    """The format of ``path``: ``fmt`` itself, or for ``"auto"`` the one its name implies."""
    if fmt != "auto":
        return fmt
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix in (".parquet", ".pq"):
        return "parquet"
    if path.is_dir() or suffix in (".mcap", ".db3"):
        return "ros2"
    raise RecordingError(f"{path}: cannot tell the format from the name; set [recording] "
                         f"format to 'csv', 'parquet' or 'ros2'")


def read_table(path, spec: RecordingSpec) -> Table:
    """Read the signals ``spec`` maps from the recording at ``path``.

    Raises :class:`RecordingError` for a missing file, a missing column or topic (naming the
    ones available) or a format whose optional package is not installed.
    """
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such recording")
    fmt = resolve_format(path, spec.format)
    if fmt != "ros2" or not path.is_dir():
        # a folder is read as a ROS 2 bag only with format 'ros2' or 'auto'; the size bound
        # is about 10^7 rows, hours at 1 kHz
        require_file(path, f"{fmt} file", RecordingError,
                     "; give the path of the recording's file, or split a longer one",
                     MAX_RECORDING_BYTES)
    elif not ((path / "metadata.yaml").is_file() or any(path.glob("*.mcap"))
              or any(path.glob("*.db3"))):
        raise RecordingError(f"{path} is a folder but not a ROS 2 bag (no metadata.yaml, "
                             f".mcap or .db3 file in it); give the path of a .csv, .parquet, "
                             f".mcap or .db3 file, or of a bag's folder")
    reader = {"csv": read_csv_columns, "parquet": _read_parquet, "ros2": _read_ros2}[fmt]
    columns, rows = reader(path, spec.columns())
    return Table(columns, rows, str(path), fmt)


def _missing(path: Path, wanted: dict, available) -> None:
    absent = {sig: col for sig, col in wanted.items() if col not in available}
    if absent:
        listed = ", ".join(f"{sig} = {col!r}" for sig, col in absent.items())
        raise RecordingError(f"{path}: column(s) not found: {listed}; the file has "
                             f"{', '.join(map(repr, available))}")


def read_csv_columns(path: Path, wanted: dict) -> tuple[dict, np.ndarray]:
    """Columns ``wanted`` (signal -> column name) of a CSV file with a header row, as float
    arrays (NaN for an empty or non-numeric cell), and the row indices.

    Raises :class:`RecordingError` for an empty file, a header that is not a CSV row, or a
    missing column (naming those the file has).
    """
    # utf-8-sig: a byte-order mark (written by spreadsheet programs) is not part of the first
    # column's name
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            header = next(csv.reader(fh), None)
    except (csv.Error, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}: row 0 (the header) is not a CSV row of column names "
                             f"({exc})") from None
    if not header:
        raise RecordingError(f"{path}: empty file, expected a header row of column names")
    header = [h.strip() for h in header]
    _missing(path, wanted, header)
    index = {sig: header.index(col) for sig, col in wanted.items()}
    usecols = sorted(set(index.values()))
    try:  # the fast path: every cell a number
        data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=usecols, ndmin=2,
                          dtype=np.float64)
    except ValueError:  # empty or non-numeric cells: read them as NaN, row by row
        data = _read_csv_lenient(path, usecols)
    where = {c: i for i, c in enumerate(usecols)}
    columns = {sig: np.ascontiguousarray(data[:, where[i]]) for sig, i in index.items()}
    return columns, np.arange(data.shape[0])


def _number(cell: str) -> float:
    try:
        return float(cell)
    except ValueError:
        return np.nan


def _read_csv_lenient(path: Path, usecols: list[int]) -> np.ndarray:
    out = []
    with open(path, newline="", encoding="utf-8-sig", errors="replace") as fh:
        reader = csv.reader(fh)
        try:
            next(reader)
            for line in reader:
                out.append([_number(line[c]) if c < len(line) else np.nan for c in usecols])
        except csv.Error as exc:  # a cell over the csv module's limit (128 kB), a stray NUL
            raise RecordingError(f"{path}: data row {len(out)} (line {reader.line_num}) is "
                                 f"not a CSV row of numbers ({exc})") from None
    return np.array(out, dtype=np.float64).reshape(-1, len(usecols))


def _read_parquet(path: Path, wanted: dict) -> tuple[dict, np.ndarray]:
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise RecordingError(f"{path}: reading Parquet needs pyarrow "
                             f"(pip install 'rehabgp[parquet]')") from None
    try:
        names = pq.read_schema(path).names
    except Exception as exc:  # pyarrow raises its own ArrowInvalid for a foreign file
        raise RecordingError(f"{path}: not a readable Parquet file ({exc})") from None
    _missing(path, wanted, names)
    table = pq.read_table(path, columns=sorted(set(wanted.values())))
    columns = {}
    for sig, col in wanted.items():
        arr = table.column(col).to_numpy(zero_copy_only=False)
        try:
            columns[sig] = np.asarray(arr, dtype=np.float64)
        except (TypeError, ValueError):
            raise RecordingError(f"{path}: column {col!r} ({sig}) is not numeric "
                                 f"({table.schema.field(col).type})") from None
    return columns, np.arange(table.num_rows)


_FIELD = re.compile(r"^(?P<topic>/[^:]+):(?P<field>[A-Za-z_][\w.]*)(\[(?P<index>\d+)\])?$")


def _parse_field(sig: str, spec: str) -> tuple[str, str, int | None]:
    m = _FIELD.match(spec)
    if m is None:
        raise RecordingError(f"[recording] {sig} = {spec!r}: a bag field must be written "
                             f"'/topic:field' or '/topic:field[index]', for example "
                             f"'/joint_states:position[0]'")
    index = m.group("index")
    return m.group("topic"), m.group("field"), None if index is None else int(index)


def _value(msg, field: str, index: int | None) -> float:
    obj = msg
    for part in field.split("."):
        obj = getattr(obj, part)
    if index is not None:
        obj = obj[index] if index < len(obj) else np.nan
    return float(obj)


def _read_ros2(path: Path, wanted: dict) -> tuple[dict, np.ndarray]:
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise RecordingError(f"{path}: reading ROS 2 bags needs rosbags "
                             f"(pip install 'rehabgp[ros]')") from None
    stamp = wanted["t"]
    if stamp not in ("header", "log"):
        raise RecordingError(f"[recording] t = {stamp!r}: in a bag the time is 'header' (the "
                             f"messages' header stamps, the receive time of messages without "
                             f"a header) or 'log' (the bag's receive time)")
    fields = {sig: _parse_field(sig, spec) for sig, spec in wanted.items() if sig != "t"}
    # topic -> its signals, and per topic the message times and the signals' values
    per_topic: dict[str, list[str]] = {}
    for sig, (topic, _, _) in fields.items():
        per_topic.setdefault(topic, []).append(sig)
    series: dict[str, tuple[list, list]] = {topic: ([], []) for topic in per_topic}
    try:
        with AnyReader([path]) as reader:
            available = sorted({c.topic for c in reader.connections})
            absent = sorted(set(per_topic) - set(available))
            if absent:
                raise RecordingError(f"{path}: topic(s) not found: {', '.join(absent)}; the "
                                     f"bag has {', '.join(available)}")
            conns = [c for c in reader.connections if c.topic in per_topic]
            for conn, log_ns, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                if stamp == "header" and hasattr(msg, "header"):
                    s = msg.header.stamp
                    log_ns = s.sec * 10**9 + s.nanosec
                t = 1e-9 * log_ns  # header and log stamps alike: integer ns to s
                times, values = series[conn.topic]
                times.append(t)
                try:
                    values.append([_value(msg, fields[sig][1], fields[sig][2])
                                   for sig in per_topic[conn.topic]])
                except AttributeError as exc:
                    raise RecordingError(f"{path}: {conn.topic} ({conn.msgtype}) has no field "
                                         f"{exc.name!r}") from None
    except RecordingError:
        raise
    except Exception as exc:  # rosbags raises its own errors for a broken bag
        raise RecordingError(f"{path}: not a readable ROS 2 bag ({type(exc).__name__}: "
                             f"{exc})") from None
    base = fields["q1"][0]
    t_rows = np.array(series[base][0], dtype=np.float64)
    columns = {"t": t_rows}
    for topic, sigs in per_topic.items():
        times = np.array(series[topic][0], dtype=np.float64)
        vals = np.array(series[topic][1], dtype=np.float64).reshape(times.size, len(sigs))
        order = np.argsort(times, kind="stable")
        for k, sig in enumerate(sigs):
            if topic == base:
                columns[sig] = vals[:, k]
            elif times.size:  # another topic: linear interpolation onto the rows, NaN outside
                columns[sig] = np.interp(t_rows, times[order], vals[order, k], left=np.nan,
                                         right=np.nan)
            else:
                columns[sig] = np.full(t_rows.size, np.nan)
    return columns, np.arange(t_rows.size)
