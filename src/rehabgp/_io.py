"""Atomic file output and versioned npz containers.

Three guarantees that the rest of rehabgp relies on:

- a file is replaced atomically (readers see the old file or the complete new one) with the
  permissions ``0o666 & ~umask`` of an ordinary file, and a save that was killed leaves only a
  temporary file that the next save into the same folder removes;
- an npz is written deterministically (fixed zip timestamps and attributes), so the same arrays
  give the same bytes and outputs can be compared by hash;
- an npz is checked member by member from its headers before anything is read, so a small file
  that declares a huge array raises :class:`FormatError` instead of exhausting memory.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = [
    "MAX_LOAD_BYTES",
    "FormatError",
    "atomic_write",
    "clean_stale_temporaries",
    "container_format",
    "load_container",
    "save_container",
    "write_npz",
]

#: largest total of declared array bytes that :func:`load_container` reads (4 GiB)
MAX_LOAD_BYTES = 4 * 2**30

#: zip timestamp of every member: the earliest a zip can hold, so that bytes do not depend on
#: when the file was written
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)

_TMP_TAG = "rehabgp-tmp"
# .NAME.rehabgp-tmp-PID-XXXXXXXX.SUFFIX, the names atomic_write gives its temporary files
_TMP_PATTERN = re.compile(r"^\..+\." + _TMP_TAG + r"-(\d+)-[A-Za-z0-9_]{8}(\.[A-Za-z0-9]+)?$")


class FormatError(ValueError):
    """A file is missing, corrupt, foreign or of an unsupported version."""


def current_umask() -> int:
    """The process umask, read without changing it where the platform allows."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # no way to read it without setting it elsewhere
    os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True  # ours: possibly another thread's save in progress
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def clean_stale_temporaries(folder: str | Path) -> list[Path]:
    """Remove temporary files of :func:`atomic_write` whose writing process no longer exists.

    Only names of rehabgp's own pattern (``.NAME.rehabgp-tmp-PID-XXXXXXXX.SUFFIX``) are
    considered, and only if the process ``PID`` is gone, so a save in progress elsewhere is never
    disturbed. Returns the removed paths.
    """
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = _TMP_PATTERN.match(entry.name)
        if m is None or not entry.is_file(follow_symlinks=False):
            continue
        if not _pid_alive(int(m.group(1))):
            try:
                os.unlink(entry.path)
                removed.append(Path(entry.path))
            except OSError:
                pass
    return removed


def _named(exc: OSError, path: Path) -> OSError:
    """The same OS error, naming the destination instead of a temporary file."""
    if exc.errno is not None:
        return type(exc)(exc.errno, exc.strerror, str(path))
    return OSError(f"could not write {path}: {exc}")


def atomic_write(path: str | Path, write: Callable[[Path], None], suffix: str = "") -> Path:
    """Write a file through ``write(tmp_path)`` into a temporary file, then rename it.

    The temporary file lives in the destination folder (created if missing) so that the final
    ``os.replace`` is atomic: readers see either the old file or the complete new one, never a
    partial file. The file gets the mode ``0o666 & ~umask`` (``mkstemp`` alone would leave
    0600). Leftover temporary files of killed saves in that folder are removed first. An
    ``OSError`` names ``path``, not the temporary file.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        clean_stale_temporaries(path.parent)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{_TMP_TAG}-{os.getpid()}-",
                                   suffix=suffix or path.suffix, dir=path.parent)
    except OSError as exc:
        raise _named(exc, path) from exc
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise _named(exc, path) from exc
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _zipinfo(name: str, compress: bool = True) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=ZIP_EPOCH)
    info.compress_type = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    info.external_attr = 0o644 << 16
    info.create_system = 3  # "unix", whatever the platform, for identical bytes
    return info


def write_npz(fh, arrays: dict[str, np.ndarray], compress: bool = True) -> None:
    """Write ``arrays`` as an npz (readable by ``np.load``) deterministically.

    Unlike ``np.savez_compressed``, every member has the same fixed timestamp and attributes,
    and members are written in the order given, so equal arrays give equal bytes.
    ``compress=False`` stores the members as they are: about 50 times faster to write, for
    saving a large partial result on the way out of an interrupted run.
    """
    mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(fh, mode="w", compression=mode) as zf:
        for name, value in arrays.items():
            with zf.open(_zipinfo(f"{name}.npy", compress), mode="w",
                         force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def save_container(path: str | Path, kind: str, version: int, metadata: dict,
                   arrays: dict[str, np.ndarray], compress: bool = True) -> Path:
    """Save arrays and JSON metadata in an npz tagged with a format name and version.

    The file is written atomically and deterministically (see :func:`write_npz`, also for
    ``compress``); a missing destination folder is created.
    """
    header = {"format": kind, "format_version": version}
    payload = {"header": np.array(json.dumps(header)),
               "metadata": np.array(json.dumps(metadata))}
    payload.update({f"a_{k}": np.asarray(v) for k, v in arrays.items()})

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            write_npz(fh, payload, compress)

    return atomic_write(path, write, suffix=".npz")


def check_npz_members(path: str | Path, max_bytes: int = MAX_LOAD_BYTES) -> dict[str, tuple]:
    """Read the npy header of every member of an npz and check it before any data is read.

    Returns ``{member: (shape, dtype)}``. Raises :class:`FormatError` naming the file and the
    member if a header is malformed, declares an object array, declares more data than the
    member holds, or if the members (any name) together inflate to more than ``max_bytes``.
    """
    path = Path(path)
    found, total = {}, 0
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            # every member counts by its declared uncompressed size, whatever its name: np.load
            # inflates a member not named .npy whole when it is read
            total += info.file_size
            if total > max_bytes:
                raise FormatError(
                    f"{path}: member {info.filename!r} inflates to {_size(info.file_size)}; "
                    f"the members of this file exceed the limit of {_size(max_bytes)}")
            if not info.filename.endswith(".npy"):
                continue
            with zf.open(info) as fh:
                try:
                    major, _ = np.lib.format.read_magic(fh)
                    reader = (np.lib.format.read_array_header_1_0 if major == 1
                              else np.lib.format.read_array_header_2_0)
                    shape, _, dtype = reader(fh)
                    header_len = fh.tell()
                except (ValueError, OSError, EOFError, SyntaxError) as exc:
                    raise FormatError(f"{path}: member {info.filename!r} has no valid npy "
                                      f"header ({exc})") from None
            if dtype.hasobject:
                raise FormatError(f"{path}: member {info.filename!r} holds Python objects, "
                                  f"which rehabgp never writes")
            nbytes = math.prod(shape) * dtype.itemsize
            if nbytes > info.file_size - header_len:
                raise FormatError(
                    f"{path}: member {info.filename!r} declares shape {shape} of {dtype} "
                    f"({_size(nbytes)}) but holds only {_size(info.file_size)}: truncated or "
                    f"forged")
            found[info.filename[:-4]] = (shape, dtype)
    return found


def _size(n: int) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n} B"


def require_file(path: Path, what: str = "file", error: type[Exception] = FormatError,
                 hint: str = "", max_bytes: int | None = None) -> int:
    """The size of ``path`` in bytes if it is a regular file of at most ``max_bytes``; else an
    ``error`` naming what it is (missing, a folder, a device, a FIFO, a broken link, too large),
    the expected ``what`` and the ``hint``. Checked before anything is read."""
    if path.is_dir():
        raise error(f"{path} is a folder, not a {what}{hint}")
    if not path.is_file():
        if os.path.lexists(path):
            raise error(f"{path} is not a regular file (a device, a FIFO or a broken link?)"
                        f"{hint}")
        raise error(f"{path}: no such {what}")
    size = path.stat().st_size
    if max_bytes is not None and size > max_bytes:
        raise error(f"{path}: {_size(size)}, more than rehabgp reads as a {what} "
                    f"({_size(max_bytes)}){hint}")
    return size


def load_container(path: str | Path, kind: str, max_version: int,
                   max_bytes: int = MAX_LOAD_BYTES, with_version: bool = False) -> tuple:
    """Load a container written by :func:`save_container`; returns ``(metadata, arrays)``, or
    ``(metadata, arrays, version)`` with ``with_version`` (for a reader of several versions).

    Every member's declared shape and dtype are checked against ``max_bytes`` before it is read.

    Raises
    ------
    FormatError
        If the file is missing, truncated, not an npz, of another kind, of a newer or malformed
        version, or declares more data than ``max_bytes``.
    """
    path = Path(path)
    require_file(path)
    try:
        check_npz_members(path, max_bytes)
        with np.load(path, allow_pickle=False) as data:
            if "header" not in data.files:
                raise FormatError(f"{path}: not a rehabgp file (no member header.npy)")
            header = json.loads(str(data["header"]))
            if not isinstance(header, dict):
                raise FormatError(f"{path}: not a rehabgp file (header is not a table)")
            if header.get("format") != kind:
                raise FormatError(
                    f"{path}: expected a {kind!r} file, got {header.get('format')!r}"
                )
            version = header.get("format_version")
            if isinstance(version, bool) or not isinstance(version, int) or version < 1 \
                    or version > max_version:
                raise FormatError(
                    f"{path}: unsupported {kind} format version {version!r} "
                    f"(this rehabgp reads 1..{max_version})"
                )
            if "metadata" not in data.files:
                raise FormatError(f"{path}: damaged rehabgp file: its member metadata.npy is "
                                  f"missing")
            metadata = json.loads(str(data["metadata"]))
            arrays = {k[2:]: data[k] for k in data.files if k.startswith("a_")}
    except FormatError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        # json.JSONDecodeError is a ValueError; np.load raises ValueError on non-npz data
        raise FormatError(f"{path}: corrupt or unreadable file ({exc})") from None
    return (metadata, arrays, version) if with_version else (metadata, arrays)



def container_format(path: str | Path) -> str | None:
    """The format name in the header of a :func:`save_container` file, or None if it has no
    header (another npz, for example a legacy format); checked as :func:`load_container`.

    Raises
    ------
    FormatError
        If the file is missing, not an npz, or its header is not a table.
    """
    path = Path(path)
    require_file(path)
    try:
        check_npz_members(path)
        with np.load(path, allow_pickle=False) as data:
            if "header" not in data.files:
                return None
            header = json.loads(str(data["header"]))
    except FormatError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise FormatError(f"{path}: corrupt or unreadable file ({exc})") from None
    if not isinstance(header, dict):
        raise FormatError(f"{path}: not a rehabgp file (header is not a table)")
    return header.get("format")
