"""Output folders that never lose a run and never delete what rehabgp did not write.

A command writes its outputs into a temporary sibling ``.OUT.tmp-XXXXXXXX`` and moves them into
``OUT`` only when everything has been written; a failure or Ctrl-C removes the temporary folder
and leaves ``OUT`` as it was. ``OUT/.rehabgp-manifest.json`` lists every file (and folder)
rehabgp wrote there: replacing an earlier run (``force``) removes only those, and refuses to
overwrite any other file. An advisory lock (``flock`` on ``.OUT.lock`` next to ``OUT``) makes a
second run on the same folder fail at once instead of interleaving with the first.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from rehabgp import __version__
from rehabgp._errors import OutputError
from rehabgp._io import atomic_write, current_umask

__all__ = ["MANIFEST", "check_output", "output_transaction", "read_manifest"]

MANIFEST = ".rehabgp-manifest.json"


def _staging_pattern(name: str) -> re.Pattern:
    return re.compile(r"^\." + re.escape(name) + r"\.tmp-[A-Za-z0-9_]{8}$")


def read_manifest(out: str | Path) -> dict:
    """``{"files": [...], "dirs": [...]}`` that rehabgp wrote into ``out`` (empty if none).

    An unreadable manifest counts as none: nothing is then treated as rehabgp's.
    """
    path = Path(out) / MANIFEST
    try:
        data = json.loads(path.read_text())
        files = [str(f) for f in data["files"]]
        dirs = [str(d) for d in data.get("dirs", [])]
    except (OSError, ValueError, KeyError, TypeError):
        return {"files": [], "dirs": []}
    return {"files": files, "dirs": dirs}


def _nearest_existing(path: Path) -> Path:
    for candidate in (path, *path.parents):
        if os.path.lexists(candidate):
            return candidate
    return Path("/")


def _is_ours(rel: str, manifest: dict) -> bool:
    return rel in manifest["files"]


def _conflicts(out: Path, planned: Iterable[str], manifest: dict) -> list[Path]:
    """Planned outputs whose place holds something rehabgp did not write."""
    found = []
    for rel in planned:
        target = out / rel
        if os.path.lexists(target) and (target.is_dir() or not _is_ours(rel, manifest)):
            found.append(target)
        for parent in Path(rel).parents:
            p = out / parent
            if parent != Path(".") and os.path.lexists(p) and not p.is_dir():
                found.append(p)
    return found


def check_output(out: str | Path, force: bool, planned: Iterable[str] = ()) -> Path:
    """Check that ``out`` can receive a run, before anything is run or written.

    ``out`` must be a folder or not exist, below a writable folder and no file; if it already
    holds files, ``force`` is needed, and then every ``planned`` output (paths relative to
    ``out``) may only replace a file that rehabgp wrote there (listed in its manifest).

    Raises
    ------
    OutputError
        Naming the path and what to do.
    """
    out = Path(out)
    if os.path.lexists(out) and not out.is_dir():
        raise OutputError(f"--out {out} exists and is not a folder")
    base = _nearest_existing(out.absolute().parent)
    if not base.is_dir():
        raise OutputError(f"--out {out}: {base} is a file, not a folder")
    if not os.access(base, os.W_OK | os.X_OK):
        raise OutputError(f"--out {out}: the folder {base} is not writable")
    if out.is_dir():
        if not os.access(out, os.W_OK | os.X_OK):
            raise OutputError(f"--out {out} is not writable")
        if any(out.iterdir()):
            if not force:
                raise OutputError(f"--out {out} already holds files; pass --force to replace "
                                  f"the outputs of an earlier run")
            bad = _conflicts(out, planned, read_manifest(out))
            if bad:
                raise OutputError(
                    f"--out {out}: {bad[0]} was not written by rehabgp (not in {MANIFEST}); "
                    f"--force replaces only rehabgp's own outputs, so move it away or choose "
                    f"another --out")
    return out


class _Lock:
    """An exclusive ``flock`` on a lock file; the file is removed on release."""

    def __init__(self, path: Path, out: Path) -> None:
        self.path, self.out, self.fd = path, out, None

    def acquire(self) -> None:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise OutputError(
                        f"--out {self.out} is in use by another rehabgp run (lock "
                        f"{self.path}); wait for it to finish or choose another --out") from None
                raise
            # the previous holder may have removed the file after we opened it: lock the
            # file that is there now, or two runs would each hold a lock of their own
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self.fd = fd
                return
            os.close(fd)

    def release(self) -> None:
        if self.fd is not None:
            try:
                os.unlink(self.path)
            except OSError:
                pass
            os.close(self.fd)
            self.fd = None


def _tree(folder: Path) -> tuple[list[str], list[str]]:
    files, dirs = [], []
    for dirpath, dirnames, filenames in os.walk(folder):
        rel = Path(dirpath).relative_to(folder)
        dirs += [str(rel / d) for d in dirnames]
        files += [str(rel / f) for f in filenames if str(rel / f) != MANIFEST]
    return sorted(files), sorted(dirs)


def _write_manifest(folder: Path, files: list[str], dirs: list[str]) -> None:
    text = json.dumps({"written_by": f"rehabgp {__version__}", "files": sorted(set(files)),
                       "dirs": sorted(set(dirs))}, indent=1)
    atomic_write(folder / MANIFEST, lambda tmp: tmp.write_text(text + "\n"))


def _commit(staging: Path, out: Path, scope: set[str] | None) -> None:
    """Move the finished outputs from ``staging`` into ``out``."""
    files, dirs = _tree(staging)
    if not os.path.lexists(out):
        _write_manifest(staging, files, dirs)
        os.rename(staging, out)  # atomic: the folder appears complete or not at all
        return
    old = read_manifest(out)
    bad = _conflicts(out, files, old)
    if bad:
        raise OutputError(f"--out {out}: {bad[0]} appeared during the run and was not written "
                          f"by rehabgp; the run's outputs were not moved in")

    def in_scope(rel: str) -> bool:
        return scope is None or Path(rel).parts[0] in scope

    keep_files = [f for f in old["files"] if not in_scope(f)]
    keep_dirs = [d for d in old["dirs"] if not in_scope(d)]
    for rel in old["files"]:
        if in_scope(rel) and rel not in files:
            (out / rel).unlink(missing_ok=True)
    ours = set(old["dirs"])
    for rel in dirs:
        target = out / rel
        if not target.is_dir():
            target.mkdir()
            ours.add(rel)
    for rel in files:
        os.replace(staging / rel, out / rel)
    for rel in sorted(old["dirs"], key=lambda d: -len(Path(d).parts)):
        if in_scope(rel) and rel not in dirs:
            try:
                (out / rel).rmdir()  # only when empty: a user's files inside stay
            except OSError:
                keep_dirs.append(rel)
    _write_manifest(out, keep_files + files, keep_dirs + [d for d in dirs if d in ours])


@contextmanager
def output_transaction(out: str | Path, force: bool, planned: Iterable[str] = (),
                       scope: Iterable[str] | None = None) -> Iterator[Path]:
    """Lock ``out``, yield a temporary folder to write into, and move its files into ``out``
    when the block finishes without an exception.

    Parameters
    ----------
    out : path
        The output folder (created with its missing parents on success).
    force : bool
        Allow replacing the outputs of an earlier run (checked again under the lock).
    planned : iterable of str
        The outputs the run will write, relative to ``out`` (for the conflict check).
    scope : iterable of str, optional
        Top-level names whose earlier outputs this run replaces (``reproduce example2`` keeps
        ``example1/``); everything when omitted.

    On an exception (Ctrl-C included) the temporary folder is removed and ``out`` is untouched.
    Temporary folders of killed runs on the same ``out`` are removed when the lock is taken.
    """
    out = Path(os.path.abspath(out))  # "--out ." has a name, and a parent to stage in
    planned = list(planned)
    parent = out.parent
    parent.mkdir(parents=True, exist_ok=True)
    lock = _Lock(parent / f".{out.name}.lock", out)
    lock.acquire()
    try:
        check_output(out, force, planned)  # again: another run may have finished meanwhile
        pattern = _staging_pattern(out.name)
        for entry in os.scandir(parent):
            if pattern.match(entry.name) and entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path, ignore_errors=True)  # left by a killed run
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
        try:
            os.chmod(staging, 0o777 & ~current_umask())  # mkdtemp gives 0700
            yield staging
            _commit(staging, out, None if scope is None else set(scope))
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    finally:
        lock.release()
