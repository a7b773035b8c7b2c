"""The CLI's error contract: 0 ok, 1 a physical failure, 2 invalid input, 3 internal or
environment error, 130 interrupted; one line on stderr, the traceback only with --debug or
REHABGP_DEBUG=1; size caps refused before anything is written."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import rehabgp as rg
from rehabgp.cli import main

SRC = str(Path(__file__).parents[1] / "src")
FAST = ["--T", "0.2", "--dt", "1e-3", "--quiet"]


def _one_line(err: str) -> str:
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize(("args", "fragments"), [
    (["--T", "0.01", "--dt", "1e-12"],
     ["--T 0.01 at --dt 1e-12 is 1e+10 integration steps", "cap of 2e+09", "--max-steps"]),
    (["--T", "1e8"], ["--T 100000000.0 at --dt 0.0001 is 1e+12 integration steps",
                      "cap of 2e+09"]),
    (["--dt", "1e-320"], ["--dt must be a normal float", "1e-320"]),
    (["--T", "10", "--dt", "1e-4", "--log-every", "1", "--max-log-bytes", "1e6"],
     ["0.0179 GiB", "cap of 0.000931 GiB", "--max-log-bytes"]),
    (["--dt", "1e-3", "--control-dt", "0.15"],
     ["the estimator's kd x --control-dt = 20.0 x 0.15 = 3", "< 1"]),
    (["--dt", "1e-4", "--control-dt", "1.5e-4"], ["--control-dt must be a whole multiple of "
                                                  "--dt = 0.0001", "0.00015"]),
    (["--no-estimator", "--compensation", "estimate"],
     ["--compensation estimate needs the estimator"]),
    (["--seed", "-3"], ["--seed must be >= 0, got -3"]),
])
def test_simulate_refuses_at_once(tmp_path, capsys, args, fragments):
    out = tmp_path / "x"
    assert main(["simulate", "--out", str(out), "--quiet", *args]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("rehabgp: error: ")
    for frag in fragments:
        assert frag in line, (frag, line)
    assert list(tmp_path.iterdir()) == []


def test_step_cap_can_be_raised(tmp_path, capsys):
    assert main(["simulate", "--out", str(tmp_path / "x"), "--T", "0.5", "--dt", "1e-4",
                 "--max-steps", "100", "--quiet"]) == 2
    assert "cap of 100" in capsys.readouterr().err
    assert main(["simulate", "--out", str(tmp_path / "x"), "--T", "0.05", "--dt", "1e-4",
                 "--max-steps", "1000", "--quiet"]) == 0


def test_an_unexpected_exception_is_exit_3_with_one_line(tmp_path, capsys, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("something inside broke")

    monkeypatch.setattr(rg, "simulate", broken)
    assert main(["simulate", *FAST, "--out", str(tmp_path / "x")]) == 3
    line = _one_line(capsys.readouterr().err)
    assert line == ("rehabgp: internal error: RuntimeError: something inside broke (rerun with "
                    "--debug for the traceback, and please report it)")
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(("exc", "start"), [
    (MemoryError(), "rehabgp: out of memory"),
    (PermissionError(13, "Permission denied", "/x/result.npz"),
     "rehabgp: system error: [Errno 13] Permission denied: '/x/result.npz'"),
    (OverflowError("int too large"), "rehabgp: numerical overflow: int too large"),
    (ValueError("late"), "rehabgp: internal error: ValueError: late"),
    (KeyboardInterrupt(), "rehabgp: interrupted"),
])
def test_environment_errors_in_the_run_phase(tmp_path, capsys, monkeypatch, exc, start):
    def broken(*args, **kwargs):
        raise exc

    monkeypatch.setattr(rg, "simulate", broken)
    code = main(["simulate", *FAST, "--out", str(tmp_path / "x")])
    assert code == (130 if isinstance(exc, KeyboardInterrupt) else 3)
    assert _one_line(capsys.readouterr().err).startswith(start)
    assert list(tmp_path.iterdir()) == []


def test_debug_prints_the_traceback(tmp_path, capsys, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(rg, "simulate", broken)
    assert main(["simulate", *FAST, "--out", str(tmp_path / "x"), "--debug"]) == 3
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "RuntimeError: boom" in err
    assert err.strip().splitlines()[-1].startswith("rehabgp: internal error: RuntimeError")


def test_rehabgp_debug_environment_variable(tmp_path):
    env = {**os.environ, "PYTHONPATH": SRC, "REHABGP_DEBUG": "1"}
    proc = subprocess.run([sys.executable, "-m", "rehabgp.cli", "simulate", "--T", "0.01",
                           "--dt", "1e-12", "--out", str(tmp_path / "x")],
                          capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2
    assert "Traceback" in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("rehabgp: error: --T 0.01")


def test_subprocess_refusal_is_immediate(tmp_path):
    env = {**os.environ, "PYTHONPATH": SRC}
    proc = subprocess.run([sys.executable, "-m", "rehabgp.cli", "simulate", "--T", "0.01",
                           "--dt", "1e-12", "--out", str(tmp_path / "x")],
                          capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2
    assert "1e+10 integration steps" in _one_line(proc.stderr)
    assert not (tmp_path / "x").exists()
