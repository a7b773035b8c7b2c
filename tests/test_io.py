"""``rehabgp._io``: atomic writes with umask permissions and temp cleanup, deterministic npz,
containers checked from their headers before reading."""

from __future__ import annotations

import hashlib
import io
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from rehabgp._io import (
    FormatError,
    atomic_write,
    clean_stale_temporaries,
    load_container,
    save_container,
)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_atomic_write_respects_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        save_container(tmp_path / "c.npz", "k", 1, {}, {"x": np.zeros(3)})
        atomic_write(tmp_path / "t.txt", lambda tmp: tmp.write_text("x"))
    finally:
        os.umask(old)
    for name in ("c.npz", "t.txt"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o666 & ~umask, name


def test_save_into_a_missing_folder_creates_it(tmp_path):
    path = tmp_path / "a" / "b" / "c.npz"
    save_container(path, "k", 1, {"m": 1}, {"x": np.arange(3)})
    meta, arrays = load_container(path, "k", 1)
    assert meta == {"m": 1} and arrays["x"].tolist() == [0, 1, 2]


def test_write_error_names_the_destination_not_the_temporary(tmp_path):
    dest = tmp_path / "out.txt"

    def fail(tmp: Path) -> None:
        raise PermissionError(13, "Permission denied", str(tmp))

    with pytest.raises(PermissionError) as info:
        atomic_write(dest, fail)
    assert info.value.filename == str(dest)
    assert "rehabgp-tmp" not in str(info.value)
    assert list(tmp_path.iterdir()) == []  # the temporary file is gone


def test_folder_that_is_a_file_names_the_destination(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OSError) as info:
        save_container(tmp_path / "afile" / "c.npz", "k", 1, {}, {})
    assert "afile" in str(info.value)


def test_leftover_temporaries_of_dead_processes_are_removed(tmp_path):
    pid = _dead_pid()
    stale = tmp_path / f".data.npz.rehabgp-tmp-{pid}-abcd1234.npz"
    stale.write_bytes(b"partial")
    alive = tmp_path / f".data.npz.rehabgp-tmp-{os.getppid()}-abcd1234.npz"
    alive.write_bytes(b"in progress")
    users = [tmp_path / ".data.npz.abcd1234.npz", tmp_path / "notes.txt",
             tmp_path / f".x.rehabgp-tmp-{pid}-short.npz"]
    for p in users:
        p.write_text("mine")
    save_container(tmp_path / "data.npz", "k", 1, {}, {"x": np.zeros(2)})
    assert not stale.exists()
    assert alive.exists()  # its process still runs: never touched
    for p in users:
        assert p.read_text() == "mine"  # not rehabgp's pattern
    assert clean_stale_temporaries(tmp_path) == []


def test_a_killed_save_leaves_a_temporary_that_the_next_save_removes(tmp_path):
    code = ("import os, numpy as np\n"
            "from rehabgp._io import atomic_write\n"
            f"atomic_write({str(tmp_path / 'r.npz')!r}, lambda tmp: os._exit(9))\n")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src")}
    assert subprocess.run([sys.executable, "-c", code], env=env).returncode == 9
    leftovers = [p.name for p in tmp_path.iterdir()]
    assert len(leftovers) == 1 and leftovers[0].startswith(".r.npz.rehabgp-tmp-")
    save_container(tmp_path / "r.npz", "k", 1, {}, {})
    assert [p.name for p in tmp_path.iterdir()] == ["r.npz"]


def test_same_arrays_give_identical_bytes(tmp_path):
    arrays = {"x": np.linspace(0, 1, 1000), "i": np.arange(7)}
    a = save_container(tmp_path / "a.npz", "k", 1, {"m": [1, 2]}, arrays)
    os.utime(a, (0, 0))
    b = save_container(tmp_path / "b.npz", "k", 1, {"m": [1, 2]}, arrays)
    assert _sha(a) == _sha(b)
    with zipfile.ZipFile(a) as zf:
        assert {i.date_time for i in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}


def _forged_npz(path: Path, shape, dtype="<f8", payload=b"") -> Path:
    """An npz whose one member declares ``shape`` but holds only ``payload``."""
    header = {"descr": dtype, "fortran_order": False, "shape": shape}
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("header.npy", _npy(np.array('{"format": "k", "format_version": 1}')))
        zf.writestr("metadata.npy", _npy(np.array("{}")))
        zf.writestr("a_big.npy", buf.getvalue() + payload)
    return path


def _npy(arr) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr)
    return buf.getvalue()


def test_huge_declared_array_is_a_format_error_not_memory_error(tmp_path):
    path = _forged_npz(tmp_path / "huge.npz", (10**11, 20))
    assert path.stat().st_size < 2000
    with pytest.raises(FormatError) as info:
        load_container(path, "k", 1)
    msg = str(info.value)
    assert str(path) in msg and "a_big.npy" in msg and "(100000000000, 20)" in msg
    assert "TiB" in msg or "GiB" in msg


def test_array_over_the_limit_is_refused_before_reading(tmp_path):
    n = 1000
    path = _forged_npz(tmp_path / "big.npz", (n,), payload=np.zeros(n).tobytes())
    assert load_container(path, "k", 1)[1]["big"].shape == (n,)
    with pytest.raises(FormatError, match="exceed the limit of 4 KiB"):
        load_container(path, "k", 1, max_bytes=4096)


@pytest.mark.parametrize("version", ['"x"', "true", "null", "1.5", "[1]"])
def test_malformed_format_version_is_a_format_error(tmp_path, version):
    path = tmp_path / "v.npz"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("header.npy", _npy(np.array('{"format": "k", "format_version": '
                                                + version + "}")))
        zf.writestr("metadata.npy", _npy(np.array("{}")))
    with pytest.raises(FormatError, match="unsupported k format version"):
        load_container(path, "k", 1)


def test_header_that_is_not_a_table(tmp_path):
    path = tmp_path / "h.npz"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("header.npy", _npy(np.array("[1, 2]")))
    with pytest.raises(FormatError, match="header is not a table"):
        load_container(path, "k", 1)
