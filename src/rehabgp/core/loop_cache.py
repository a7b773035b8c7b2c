"""The on-disk cache of the composed loops: where it is, how big it may grow, what is in it.

An *entry* is one generated loop module ``loop_<key>.py`` (:mod:`rehabgp.core.compose`) with
the machine code numba cached for it (``loop_<key>.*.nbi`` / ``*.nbc``, in the folder's
``__pycache__`` or, when ``NUMBA_CACHE_DIR`` is set, in numba's folder for it). Only files of
these names are ever deleted; anything else placed in the folder is left alone.

The cache prunes itself after writing a new entry: entries unused for more than
``REHABGP_CACHE_MAX_AGE_DAYS`` days (default 30) go, then the least recently used ones until the
entries take at most ``REHABGP_CACHE_MAX_MB`` MB (default 256). "Used" is the module's access
time, which :func:`touch` sets explicitly whenever a process loads the entry (the modification
time stays: numba's index is stamped with it). An entry used in the last
:data:`GRACE_SECONDS` is never pruned, so another process that is loading it is not disturbed;
should a file disappear under a process anyway, numba treats missing cache files as a cache miss
and :func:`rehabgp.core.compose.compose_loop` writes a missing module again.

Processes sharing the cache (pytest-xdist's, ``reproduce``'s workers) compile an entry once:
:func:`compile_lock` makes the second process that needs an entry wait for the first one's
compile and then load its machine code, instead of compiling the same loop at the same time.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["GRACE_SECONDS", "CacheInfo", "cache_dir", "cache_info", "clear_cache",
           "compile_lock", "limits", "prune", "touch"]

#: an entry used this recently (s) is never pruned: another process may be loading it
GRACE_SECONDS = 600.0
DEFAULT_MAX_MB = 256.0
DEFAULT_MAX_AGE_DAYS = 30.0
_MODULE = re.compile(r"loop_[0-9a-f]{20}\.py")
_NUMBA_FILE = re.compile(r"(loop_[0-9a-f]{20})\..+\.nb[ic]")


def cache_dir() -> Path:
    """Folder of the generated loop modules (created on first use).

    ``$REHABGP_CACHE_DIR/loops``, else ``$XDG_CACHE_HOME/rehabgp/loops``, else
    ``~/.cache/rehabgp/loops``; a per-user temporary folder when that is not writable.
    """
    env = os.environ.get("REHABGP_CACHE_DIR")
    if env:
        base = Path(env)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = Path(xdg) / "rehabgp" if xdg else Path.home() / ".cache" / "rehabgp"
    path = base / "loops"
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".probe-{os.getpid()}"
        probe.touch()
        probe.unlink()
    except OSError:
        path = Path(tempfile.gettempdir()) / f"rehabgp-loops-{os.getuid()}"
        path.mkdir(parents=True, exist_ok=True)
    return path


def _env_limit(name: str, default: float) -> float:
    text = os.environ.get(name)
    if text is None or text.strip() == "":
        return default
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{name} must be a number, got {text!r}") from None
    if not value > 0:
        raise ValueError(f"{name} must be > 0, got {text!r}")
    return value


def limits() -> tuple[float, float]:
    """The bounds ``(max_bytes, max_age_seconds)`` from ``REHABGP_CACHE_MAX_MB`` and
    ``REHABGP_CACHE_MAX_AGE_DAYS`` (defaults 256 MB and 30 days)."""
    return (_env_limit("REHABGP_CACHE_MAX_MB", DEFAULT_MAX_MB) * 1e6,
            _env_limit("REHABGP_CACHE_MAX_AGE_DAYS", DEFAULT_MAX_AGE_DAYS) * 86400.0)


def _numba_dirs(folder: Path) -> list[Path]:
    """Where numba keeps the machine code of modules in ``folder``."""
    dirs = [folder / "__pycache__"]
    try:
        from numba.core import caching, config

        if config.CACHE_DIR:
            dirs.append(Path(config.CACHE_DIR)
                        / caching._CacheLocator.get_suitable_cache_subpath(str(folder / "x.py")))
    except (ImportError, AttributeError):  # pragma: no cover - another numba's layout
        pass
    return dirs


@dataclass
class _Entry:
    key: str
    module: Path | None
    files: list
    size: int
    used: float


def _entries(folder: Path) -> dict[str, _Entry]:
    out: dict[str, _Entry] = {}

    def entry(key: str) -> _Entry:
        return out.setdefault(key, _Entry(key, None, [], 0, 0.0))

    def scan(directory: Path, pattern: re.Pattern) -> None:
        try:
            names = os.listdir(directory)
        except OSError:
            return
        for name in names:
            match = pattern.fullmatch(name)
            if match is None:
                continue
            path = directory / name
            try:
                st = path.stat()
            except OSError:  # removed meanwhile
                continue
            e = entry(match.group(1) if match.groups() else name[:-3])
            e.files.append(path)
            e.size += st.st_size
            if match.groups():
                e.used = max(e.used, st.st_mtime)
            else:
                e.module = path
                e.used = max(e.used, st.st_atime, st.st_mtime)

    scan(folder, _MODULE)
    for d in _numba_dirs(folder):
        scan(d, _NUMBA_FILE)
    return out


def touch(module: Path) -> None:
    """Mark the entry of ``module`` as used now (its access time; the mtime is kept)."""
    try:
        st = module.stat()
        os.utime(module, ns=(time.time_ns(), st.st_mtime_ns))
    except OSError:  # pragma: no cover - a read-only cache still works
        pass


@contextlib.contextmanager
def compile_lock(module: str | Path):
    """Hold an exclusive lock on the entry ``module`` (its ``loop_<key>.py``) across processes.

    Around the first call of an entry's compiled function: a process that finds the lock held
    waits until the holder has compiled and cached the machine code, then numba loads it from
    the cache instead of compiling it a second time. The lock is the OS's advisory lock on the
    module file itself (no extra file; released when the holder exits, even by a crash).
    Without ``fcntl`` (Windows) or when the file cannot be opened this does nothing: two
    processes may then compile the same entry, which is only slower.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    try:
        fd = os.open(module, os.O_RDONLY)
    except OSError:  # pruned meanwhile: compose_loop writes it again, unlocked this once
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _delete(e: _Entry) -> int:
    freed = 0
    for path in e.files:
        try:
            size = path.stat().st_size
            path.unlink()
            freed += size
        except FileNotFoundError:
            pass
    return freed


def prune(folder: Path | None = None, *, max_bytes: float | None = None,
          max_age: float | None = None, now: float | None = None) -> list[str]:
    """Delete the entries over the bounds, oldest use first; returns their keys.

    Entries unused for more than ``max_age`` seconds go, then the least recently used until the
    rest take at most ``max_bytes``; an entry used in the last :data:`GRACE_SECONDS` always
    stays. The bounds default to :func:`limits`.
    """
    folder = cache_dir() if folder is None else Path(folder)
    default_bytes, default_age = limits()
    max_bytes = default_bytes if max_bytes is None else max_bytes
    max_age = default_age if max_age is None else max_age
    now = time.time() if now is None else now
    entries = sorted(_entries(folder).values(), key=lambda e: e.used)
    total = sum(e.size for e in entries)
    removed = []
    for e in entries:
        if now - e.used < GRACE_SECONDS:
            break  # sorted: every later entry is more recent still
        if now - e.used > max_age or total > max_bytes:
            total -= e.size
            _delete(e)
            removed.append(e.key)
    return removed


@dataclass(frozen=True)
class CacheInfo:
    """What :func:`cache_info` reports."""

    folder: Path  #: the cache folder
    entries: int  #: composed loops in it
    size: int  #: bytes they take, machine code included
    max_bytes: float  #: size bound
    max_age: float  #: age bound, s

    def __str__(self) -> str:
        return (f"location: {self.folder}\nentries: {self.entries}\n"
                f"size: {self.size / 1e6:.1f} MB\n"
                f"bound: {self.max_bytes / 1e6:g} MB (REHABGP_CACHE_MAX_MB), unused for "
                f"{self.max_age / 86400:g} days (REHABGP_CACHE_MAX_AGE_DAYS)")


def cache_info(folder: Path | None = None) -> CacheInfo:
    """Location, number of entries, their size and the bounds of the loop cache."""
    folder = cache_dir() if folder is None else Path(folder)
    entries = _entries(folder)
    return CacheInfo(folder, len(entries), sum(e.size for e in entries.values()), *limits())


def clear_cache(folder: Path | None = None) -> tuple[int, int]:
    """Delete every entry of the loop cache (only files rehabgp wrote); returns
    ``(entries, bytes)`` deleted."""
    folder = cache_dir() if folder is None else Path(folder)
    entries = _entries(folder)
    return len(entries), sum(_delete(e) for e in entries.values())
