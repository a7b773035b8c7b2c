"""Atomic file output and versioned npz containers."""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ["FormatError", "atomic_write", "load_container", "save_container"]


class FormatError(ValueError):
    """A file is missing, corrupt, foreign or of an unsupported version."""


def atomic_write(path: str | Path, write: Callable[[Path], None], suffix: str = "") -> Path:
    """Write a file through ``write(tmp_path)`` into a temporary file, then rename it.

    The temporary file lives in the destination folder so that the final ``os.replace`` is
    atomic: readers see either the old file or the complete new one, never a partial file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix,
                               dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_container(path: str | Path, kind: str, version: int, metadata: dict,
                   arrays: dict[str, np.ndarray]) -> Path:
    """Save arrays and JSON metadata in an npz tagged with a format name and version."""
    header = {"format": kind, "format_version": version}
    payload = {f"a_{k}": np.asarray(v) for k, v in arrays.items()}
    payload["header"] = np.array(json.dumps(header))
    payload["metadata"] = np.array(json.dumps(metadata))

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **payload)

    return atomic_write(path, write, suffix=".npz")


def load_container(path: str | Path, kind: str, max_version: int) -> tuple[dict, dict]:
    """Load a container written by :func:`save_container`; returns ``(metadata, arrays)``.

    Raises
    ------
    ValueError
        If the file is missing, truncated, not an npz, of another kind, or of a newer version.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as data:
            if "header" not in data.files:
                raise FormatError(f"{path}: not a rehabgp file (no header)")
            header = json.loads(str(data["header"]))
            if header.get("format") != kind:
                raise FormatError(
                    f"{path}: expected a {kind!r} file, got {header.get('format')!r}"
                )
            version = header.get("format_version")
            if not isinstance(version, int) or version < 1 or version > max_version:
                raise FormatError(
                    f"{path}: unsupported {kind} format version {version!r} "
                    f"(this rehabgp reads 1..{max_version})"
                )
            metadata = json.loads(str(data["metadata"]))
            arrays = {k[2:]: data[k] for k in data.files if k.startswith("a_")}
    except FormatError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        # json.JSONDecodeError is a ValueError; np.load raises ValueError on non-npz data
        raise FormatError(f"{path}: corrupt or unreadable file ({exc})") from None
    return metadata, arrays
