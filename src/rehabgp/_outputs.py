"""Output folders that never lose a run and never delete what rehabgp did not write.

A command writes its outputs into a temporary sibling ``.OUT.tmp-XXXXXXXX`` (marked as
rehabgp's by a ``.rehabgp-staging`` file inside) and moves them into ``OUT`` only when
everything has been written; a failure or Ctrl-C removes the temporary folder and leaves ``OUT``
as it was. ``OUT/.rehabgp-manifest.json`` lists every file (and folder) rehabgp wrote there:
replacing an earlier run (``force``) removes only those, refuses to overwrite any other file,
and ignores an entry that would lead out of ``OUT`` (a damaged or hostile manifest). An
advisory lock (``flock`` on ``.OUT.lock`` next to ``OUT``) makes a second run on the same folder
fail at once instead of interleaving with the first.

Replacing an earlier run moves several files; that swap is made atomic as a whole by a journal:
the list of moves is written into the temporary folder before the first one, Ctrl-C and SIGTERM
are held back until the last, and a run killed in between (``kill -9``, a power cut) is
completed by the next command that takes the lock on ``OUT``. ``OUT`` therefore holds either
the earlier run or the new one, never a mix.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from rehabgp._errors import Interrupted, OutputError
from rehabgp._io import FormatError, atomic_write, container_format, current_umask
from rehabgp._version import __version__

__all__ = ["MANIFEST", "check_output", "output_transaction", "read_manifest", "sibling_path"]

MANIFEST = ".rehabgp-manifest.json"
#: marks a temporary folder as rehabgp's (a user's folder of the same name is never removed)
STAGING_MARK = ".rehabgp-staging"
#: the moves of a commit into an existing ``OUT``, written before the first (see the module)
JOURNAL = ".rehabgp-commit.json"
#: first line of a lock file rehabgp wrote (a user's file of the same name is not taken)
_LOCK_TAG = b"rehabgp lock\n"
_OWN = {MANIFEST, STAGING_MARK, JOURNAL}


def _staging_pattern(name: str) -> re.Pattern:
    return re.compile(r"^\." + re.escape(name) + r"\.tmp-[A-Za-z0-9_]{8}$")


def _inside(out: Path, rel) -> bool:
    """Whether ``rel`` names a place strictly inside ``out``: relative, without ``..``, and
    without a symlink on the way (a manifest entry ``"link/x"`` must not reach through
    ``out/link`` to somewhere else)."""
    if not isinstance(rel, str) or not rel or "\0" in rel or rel.startswith(("/", "\\")):
        return False
    parts = Path(rel).parts
    if Path(rel).is_absolute() or any(p in ("..", ".", "") for p in parts) \
            or rel != str(Path(rel)) or parts[0] in _OWN:
        return False
    return not any(os.path.islink(out.joinpath(*parts[:k])) for k in range(1, len(parts)))


def read_manifest(out: str | Path) -> dict:
    """``{"files": [...], "dirs": [...]}`` that rehabgp wrote into ``out`` (empty if none).

    An unreadable manifest counts as none: nothing is then treated as rehabgp's. An entry
    that is not a plain path inside ``out`` (absolute, with ``..``, through a symlink) is
    dropped, so that nothing outside ``out`` is ever treated as an output to replace.
    """
    out = Path(out)
    try:
        data = json.loads((out / MANIFEST).read_text())
        files = [f for f in data["files"] if _inside(out, f)]
        dirs = [d for d in data.get("dirs", []) if _inside(out, d)]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {"files": [], "dirs": []}
    return {"files": files, "dirs": dirs}


def sibling_path(out: str | Path, suffix: str, kind: str) -> Path:
    """Where to put a file next to ``out`` (``OUT`` + ``suffix``) without replacing a user's.

    ``OUT<suffix>`` if it is free or holds a rehabgp container of format ``kind`` (an earlier
    run's), else the first free ``OUT-2<suffix>``, ``OUT-3<suffix>``, ...
    """
    out = Path(out)
    for k in range(1, 10_000):
        path = out.with_name(out.name + (f"-{k}" if k > 1 else "") + suffix)
        if not os.path.lexists(path):
            return path
        try:
            if path.is_file() and not path.is_symlink() and container_format(path) == kind:
                return path
        except FormatError:
            pass
    raise OutputError(f"--out {out}: no free name for {out.name}{suffix} next to it")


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
                head = os.pread(fd, len(_LOCK_TAG), 0)
                if head and head != _LOCK_TAG:
                    os.close(fd)
                    raise OutputError(
                        f"--out {self.out}: {self.path} exists and was not written by rehabgp "
                        f"(it is the name of rehabgp's lock file); move it away")
                os.pwrite(fd, _LOCK_TAG, 0)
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
        files += [str(rel / f) for f in filenames if str(rel / f) not in _OWN]
    return sorted(files), sorted(dirs)


def _write_manifest(folder: Path, files: list[str], dirs: list[str]) -> None:
    text = json.dumps({"written_by": f"rehabgp {__version__}", "files": sorted(set(files)),
                       "dirs": sorted(set(dirs))}, indent=1)
    atomic_write(folder / MANIFEST, lambda tmp: tmp.write_text(text + "\n"))


@contextmanager
def _signals_held():
    """Hold Ctrl-C and SIGTERM back until the block has finished (in the main thread; other
    threads do not receive signals). One that arrived is raised afterwards as
    :class:`Interrupted`: the block finished, so ``out`` holds the new run."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = {s: signal.signal(s, lambda signum, frame: caught.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if caught:
        raise Interrupted("the run had already finished: --out holds its outputs")


def _replay(staging: Path, out: Path) -> None:
    """Carry out the journal of ``staging`` into ``out``; every step may run again (a killed
    commit is completed by replaying it from the start)."""
    plan = json.loads((staging / JOURNAL).read_text())
    for rel in plan["mkdirs"]:
        (out / rel).mkdir(exist_ok=True)
    for rel in plan["remove"]:
        if _inside(out, rel):
            (out / rel).unlink(missing_ok=True)
    for rel in plan["files"]:
        if os.path.lexists(staging / rel):
            os.replace(staging / rel, out / rel)
    keep_dirs = list(plan["keep_dirs"])
    for rel in plan["rmdirs"]:
        try:
            (out / rel).rmdir()  # only when empty: a user's files inside stay
        except FileNotFoundError:
            pass
        except OSError:
            keep_dirs.append(rel)
    _write_manifest(out, plan["keep_files"] + plan["files"], keep_dirs + plan["new_dirs"])
    os.unlink(staging / JOURNAL)


def _commit(staging: Path, out: Path, scope: set[str] | None) -> None:
    """Move the finished outputs from ``staging`` into ``out``."""
    files, dirs = _tree(staging)
    if not os.path.lexists(out):
        _write_manifest(staging, files, dirs)
        os.unlink(staging / STAGING_MARK)
        os.rename(staging, out)  # atomic: the folder appears complete or not at all
        return
    old = read_manifest(out)
    bad = _conflicts(out, files, old)
    if bad:
        raise OutputError(f"--out {out}: {bad[0]} appeared during the run and was not written "
                          f"by rehabgp; the run's outputs were not moved in")

    def in_scope(rel: str) -> bool:
        return scope is None or Path(rel).parts[0] in scope

    mkdirs = [rel for rel in dirs if not (out / rel).is_dir()]
    ours = set(old["dirs"]) | set(mkdirs)
    plan = {"keep_files": [f for f in old["files"] if not in_scope(f)],
            "keep_dirs": [d for d in old["dirs"] if not in_scope(d)],
            "remove": [f for f in old["files"] if in_scope(f) and f not in files],
            "mkdirs": mkdirs, "files": files,
            "rmdirs": sorted((d for d in old["dirs"] if in_scope(d) and d not in dirs),
                             key=lambda d: -len(Path(d).parts)),
            "new_dirs": [d for d in dirs if d in ours]}
    text = json.dumps(plan)
    with _signals_held():
        atomic_write(staging / JOURNAL, lambda tmp: tmp.write_text(text))
        _replay(staging, out)


def _clean_staging(parent: Path, out: Path) -> None:
    """Complete the commit of a killed run (a temporary folder holding a journal), then
    remove the temporary folders of killed runs on ``out`` (only those rehabgp marked)."""
    pattern = _staging_pattern(out.name)
    for entry in os.scandir(parent):
        if not (pattern.match(entry.name) and entry.is_dir(follow_symlinks=False)):
            continue
        folder = Path(entry.path)
        if not (folder / STAGING_MARK).is_file():
            continue  # not rehabgp's
        if (folder / JOURNAL).is_file() and out.is_dir():
            with _signals_held():
                _replay(folder, out)
        shutil.rmtree(folder, ignore_errors=True)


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
    When the lock is taken, the commit of a run killed while moving its outputs in is
    completed, and the temporary folders of killed runs on the same ``out`` are removed.
    """
    # "--out ." has a name, and a parent to stage in; a symlinked --out is the folder it leads
    # to (one lock per folder, not per path)
    out = Path(os.path.realpath(out))
    planned = list(planned)
    parent = out.parent
    parent.mkdir(parents=True, exist_ok=True)
    lock = _Lock(parent / f".{out.name}.lock", out)
    lock.acquire()
    try:
        _clean_staging(parent, out)
        check_output(out, force, planned)  # again: another run may have finished meanwhile
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
        try:
            os.chmod(staging, 0o777 & ~current_umask())  # mkdtemp gives 0700
            (staging / STAGING_MARK).write_text(f"rehabgp {__version__}\n")
            yield staging
            _commit(staging, out, None if scope is None else set(scope))
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    finally:
        lock.release()
