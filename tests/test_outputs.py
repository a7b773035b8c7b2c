"""Output folders: a run never destroys what the user had. Outputs appear only when a run has
finished, --force replaces only rehabgp's own files, a failed or interrupted run leaves the
earlier one intact, a second run on the same folder fails fast, and modes follow the umask."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rehabgp._errors import OutputError
from rehabgp._outputs import MANIFEST, check_output, output_transaction, read_manifest
from rehabgp.cli import main

FAST = ["--T", "0.5", "--dt", "1e-3", "--control-dt", "1e-3", "--quiet"]
SRC = str(Path(__file__).parents[1] / "src")
CONFIG = """\
[experiment]
name = "small"
tasks = ["identification", "control"]
[dynamics]
name = "dyn.py:h"
[simulation]
dt = 1e-3
control_dt = 1e-3
[identification]
T = 3.0
[control]
T = 2.0
metric_start = 1.0
compensations = ["none", "gp"]
"""
DYN = """\
import os, time
import numpy as np

def h(t, q, qd):
    if t > 0.5 and os.environ.get("REHABGP_TEST_SLEEP"):
        time.sleep(float(os.environ["REHABGP_TEST_SLEEP"]))
        os.environ.pop("REHABGP_TEST_SLEEP")
    if t > 1.0 and os.environ.get("REHABGP_TEST_INTERRUPT"):
        raise KeyboardInterrupt
    return np.array([0.5 * np.sin(t) + 0.2, 0.3 * np.cos(t)])
"""


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(folder.rglob("*"))}


def _siblings(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.parent.iterdir() if p.name.startswith(f".{folder.name}"))


def _one_line(err: str) -> str:
    """The one error line; warnings (each one line, such as the slow-Python-dynamics one for
    the plain Python function these configs name) may precede it."""
    lines = [ln for ln in err.strip("\n").split("\n") if not ln.startswith("rehabgp: warning:")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def experiment(tmp_path):
    (tmp_path / "dyn.py").write_text(DYN)
    path = tmp_path / "small.toml"
    path.write_text(CONFIG)
    return path


def test_a_new_folder_appears_complete_with_a_manifest(tmp_path):
    out = tmp_path / "run"
    assert main(["simulate", *FAST, "--out", str(out)]) == 0
    assert read_manifest(out)["files"] == ["result.csv", "result.npz", "states.png"]
    assert _siblings(out) == []  # neither the temporary folder nor the lock remains


@pytest.mark.slow
def test_run_force_keeps_a_users_folder_named_like_an_output(tmp_path, experiment, capsys):
    out = tmp_path / "out"
    assert main(["run", str(experiment), "--out", str(out), "--quiet"]) == 0
    assert (out / "identification" / "identification.png").is_file()
    (out / "identification" / "my-notes.txt").write_text("mine")
    (out / "mine").mkdir()
    (out / "mine" / "data.csv").write_text("1,2")
    ident_only = experiment.with_name("ident.toml")
    ident_only.write_text(CONFIG.replace('tasks = ["identification", "control"]',
                                         'tasks = ["identification"]'))
    assert main(["run", str(ident_only), "--out", str(out), "--quiet", "--force"]) == 0
    assert (out / "identification" / "my-notes.txt").read_text() == "mine"
    assert (out / "mine" / "data.csv").read_text() == "1,2"
    # the earlier run's own outputs are gone, the folder holding the user's file stays
    assert not (out / "identification" / "identification.png").exists()
    assert not (out / "joint1.png").exists()
    assert (out / "identification.png").is_file()
    assert sorted(os.listdir(out / "identification")) == ["my-notes.txt"]


def test_force_does_not_overwrite_a_file_rehabgp_did_not_write(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "result.csv").write_text("my own table")
    assert main(["simulate", *FAST, "--out", str(out), "--force"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "result.csv was not written by rehabgp" in line
    assert (out / "result.csv").read_text() == "my own table"
    assert sorted(os.listdir(out)) == ["result.csv"]


def test_force_then_divergence_leaves_the_earlier_run_intact(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", *FAST, "--out", str(out)]) == 0
    (out / "user.txt").write_text("mine")
    before = _snapshot(out)
    code = main(["simulate", "--T", "20", "--dt", "0.01", "--control-dt", "0.3", "--quiet",
                 "--no-estimator", "--out", str(out), "--force"])
    assert code == 1
    assert _one_line(capsys.readouterr().err).startswith("rehabgp: run failed: ")
    assert _snapshot(out) == before
    assert _siblings(out) == []


def test_force_then_refused_value_leaves_the_earlier_run_intact(tmp_path, experiment, capsys):
    out = tmp_path / "out"
    assert main(["run", str(experiment), "--out", str(out), "--quiet"]) == 0
    before = _snapshot(out)
    bad = experiment.with_name("bad.toml")
    bad.write_text(CONFIG + "[controller]\nk1 = -30\n")
    assert main(["run", str(bad), "--out", str(out), "--quiet", "--force"]) == 2
    assert "[controller] k1 must be > 0" in _one_line(capsys.readouterr().err)
    assert _snapshot(out) == before


def test_interrupt_mid_run_exits_130_and_leaves_the_earlier_run(tmp_path, experiment, capsys,
                                                                monkeypatch):
    out = tmp_path / "out"
    assert main(["run", str(experiment), "--out", str(out), "--quiet"]) == 0
    before = _snapshot(out)
    monkeypatch.setenv("REHABGP_TEST_INTERRUPT", "1")
    assert main(["run", str(experiment), "--out", str(out), "--quiet", "--force"]) == 130
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("rehabgp: interrupted")
    assert _snapshot(out) == before
    assert _siblings(out) == []


def test_interrupt_of_a_first_run_leaves_no_folder(tmp_path, experiment, monkeypatch):
    monkeypatch.setenv("REHABGP_TEST_INTERRUPT", "1")
    out = tmp_path / "out"
    assert main(["run", str(experiment), "--out", str(out), "--quiet"]) == 130
    assert not out.exists() and _siblings(out) == []


@pytest.mark.slow
def test_two_concurrent_runs_on_one_new_folder(tmp_path, experiment):
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": SRC}
    cmd = [sys.executable, "-m", "rehabgp.cli", "run", str(experiment), "--out", str(out),
           "--quiet"]
    first = subprocess.Popen(cmd, env={**env, "REHABGP_TEST_SLEEP": "4"},
                             stderr=subprocess.PIPE, text=True)
    lock = tmp_path / ".out.lock"
    deadline = time.monotonic() + 60
    while not lock.exists() and time.monotonic() < deadline and first.poll() is None:
        time.sleep(0.05)
    assert lock.exists(), "the first run never took its lock"
    started = time.monotonic()
    second = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
    assert time.monotonic() - started < 30  # it fails fast, it does not wait
    assert second.returncode == 2
    line = _one_line(second.stderr)
    assert "in use by another rehabgp run" in line and str(out) in line
    assert first.wait(timeout=120) == 0, first.stderr.read()
    assert (out / "metrics.json").is_file()
    assert _siblings(out) == []


def test_leftovers_of_a_killed_run_are_removed_by_the_next(tmp_path):
    out = tmp_path / "run"
    stale = tmp_path / ".run.tmp-abcd1234"
    stale.mkdir()
    (stale / "result.npz").write_bytes(b"partial")
    (stale / ".rehabgp-staging").write_text("rehabgp")  # the mark of rehabgp's own
    other = tmp_path / ".run.tmp-notmine"
    other.mkdir()  # not rehabgp's pattern (7 characters): kept
    assert main(["simulate", *FAST, "--out", str(out)]) == 0
    assert not stale.exists() and other.is_dir()


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_outputs_follow_the_umask(tmp_path, experiment, umask):
    old = os.umask(umask)
    try:
        assert main(["run", str(experiment), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    finally:
        os.umask(old)
    for p in (tmp_path / "out").rglob("*"):
        want = (0o777 if p.is_dir() else 0o666) & ~umask
        assert p.stat().st_mode & 0o777 == want, p
    assert (tmp_path / "out").stat().st_mode & 0o777 == 0o777 & ~umask


def test_out_under_a_file_is_refused(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    assert main(["simulate", *FAST, "--out", str(tmp_path / "afile" / "sub")]) == 2
    assert "afile is a file, not a folder" in _one_line(capsys.readouterr().err)
    assert (tmp_path / "afile").read_text() == "x"


def test_out_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OutputError, match="exists and is not a folder"):
        check_output(tmp_path / "afile", force=True)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores permissions: the check cannot fail")
def test_unwritable_parent_is_refused(tmp_path, capsys):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o500)
    try:
        assert main(["simulate", *FAST, "--out", str(parent / "run")]) == 2
        assert "is not writable" in _one_line(capsys.readouterr().err)
    finally:
        parent.chmod(0o700)


def test_missing_parents_are_created_after_validation(tmp_path):
    out = tmp_path / "a" / "b" / "run"
    assert main(["simulate", *FAST, "--out", str(out)]) == 0
    assert (out / "result.npz").is_file()


def test_transaction_scope_keeps_other_top_level_outputs(tmp_path):
    out = tmp_path / "out"
    for name in ("one", "two"):
        with output_transaction(out, force=True, planned=[f"{name}/x.txt"],
                                scope=[name]) as staging:
            (staging / name).mkdir()
            (staging / name / "x.txt").write_text(name)
    assert (out / "one" / "x.txt").read_text() == "one"
    assert read_manifest(out) == {"files": ["one/x.txt", "two/x.txt"], "dirs": ["one", "two"]}
    with output_transaction(out, force=True, planned=["one/y.txt"], scope=["one"]) as staging:
        (staging / "one").mkdir()
        (staging / "one" / "y.txt").write_text("new")
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*.txt")) == ["one/y.txt",
                                                                           "two/x.txt"]


def test_manifest_is_written_last_and_lists_only_our_files(tmp_path):
    out = tmp_path / "run"
    assert main(["simulate", *FAST, "--out", str(out)]) == 0
    (out / "extra.txt").write_text("mine")
    assert main(["simulate", *FAST, "--out", str(out), "--force"]) == 0
    assert "extra.txt" not in read_manifest(out)["files"]
    assert MANIFEST not in read_manifest(out)["files"]
    assert (out / "extra.txt").read_text() == "mine"


@pytest.mark.slow
def test_sigterm_mid_run_cleans_up_like_ctrl_c(tmp_path, experiment):
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": SRC, "REHABGP_TEST_SLEEP": "30"}
    proc = subprocess.Popen([sys.executable, "-m", "rehabgp.cli", "run", str(experiment),
                             "--out", str(out), "--quiet"], env=env, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 60
    while not (tmp_path / ".out.lock").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # inside the sleeping user function
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 130
    assert _one_line(proc.stderr.read()).startswith("rehabgp: interrupted")
    assert not out.exists() and _siblings(out) == []
