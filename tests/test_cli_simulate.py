"""``rehabgp simulate``: outputs, the --out/--force contract, exit codes and one-line errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import rehabgp as rg
from rehabgp._outputs import MANIFEST
from rehabgp.cli import build_parser, main

FAST = ["--T", "0.5", "--dt", "1e-3", "--control-dt", "1e-3"]
OUTPUTS = ("result.npz", "result.csv", "states.png")
CONSOLE_SCRIPT = Path(sys.executable).with_name("rehabgp")


def _simulate(out, *extra):
    return main(["simulate", *FAST, "--out", str(out), *extra])


def _one_line(text: str) -> str:
    lines = text.strip("\n").split("\n")
    assert len(lines) == 1, text
    assert "Traceback" not in text
    return lines[0]


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    assert _simulate(out, "--quiet") == 0
    return out


def test_simulate_writes_result_csv_and_figure(first_run):
    assert sorted(p.name for p in first_run.iterdir()) == sorted([*OUTPUTS, MANIFEST])
    res = rg.SimulationResult.load(first_run / "result.npz")
    assert len(res) == 500
    np.testing.assert_allclose(res.t, np.arange(500) * 1e-3, rtol=0, atol=1e-12)
    meta = res.metadata
    assert meta["T"] == 0.5 and meta["dt"] == 1e-3 and meta["control_dt"] == 1e-3
    assert meta["dynamics"]["name"] == "eq35"  # CLI default
    assert meta["controller"]["type"] == "FeedbackLinearization"
    assert meta["estimator"] is not None
    assert meta["status"] == "ok"
    # the CSV holds the same log: a header and one row per logged tick
    csv = np.genfromtxt(first_run / "result.csv", delimiter=",", names=True)
    assert len(csv) == len(res)
    np.testing.assert_allclose(csv[csv.dtype.names[0]], res.t, rtol=1e-9, atol=1e-12)
    assert (first_run / "states.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_run_equals_the_api_run(first_run):
    res = rg.SimulationResult.load(first_run / "result.npz")
    api = rg.simulate(0.5, 1e-3, dynamics="eq35", controller=rg.FeedbackLinearization(),
                      estimator=rg.FiniteTimeEstimator(), control_dt=1e-3)
    # another process, the same machine: the same compiled loop on the same inputs
    np.testing.assert_array_equal(res.log, api.log)


def test_rerun_into_non_empty_folder_needs_force(first_run, capsys):
    capsys.readouterr()
    before = (first_run / "result.npz").read_bytes()
    assert _simulate(first_run, "--quiet") == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("rehabgp: error: ")
    assert "--force" in line and str(first_run) in line
    assert (first_run / "result.npz").read_bytes() == before  # nothing was touched


def test_force_replaces_the_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    assert _simulate(out, "--quiet") == 0
    assert main(["simulate", "--T", "0.25", "--dt", "1e-3", "--out", str(out), "--quiet",
                 "--force"]) == 0
    assert len(rg.SimulationResult.load(out / "result.npz")) == 250
    assert capsys.readouterr().err == ""


def test_out_that_is_a_file_is_an_error(tmp_path, capsys):
    f = tmp_path / "file.txt"
    f.write_text("x")
    assert _simulate(f, "--quiet") == 2
    assert "is not a folder" in _one_line(capsys.readouterr().err)


def test_summary_goes_to_stdout_unless_quiet(tmp_path, capsys):
    assert _simulate(tmp_path / "loud") == 0
    captured = capsys.readouterr()
    line = _one_line(captured.out)
    assert line.startswith("simulated 0.5 s of 'eq35'")
    assert "result.npz" in line
    assert captured.err == ""  # not a TTY: no progress bar


@pytest.mark.parametrize(("option", "value"), [
    ("--dt", "-1"), ("--T", "0"), ("--T", "inf"), ("--control-dt", "abc"),
    ("--torque-limit", "0"),
])
def test_non_positive_numbers_are_rejected_by_the_parser(tmp_path, capsys, option, value):
    with pytest.raises(SystemExit) as info:
        main(["simulate", "--out", str(tmp_path / "x"), option, value])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().split("\n")[-1]
    assert last.startswith("rehabgp simulate: error: argument ")
    assert option in last and repr(value) in last
    assert not (tmp_path / "x").exists()  # rejected before anything is written


def test_parser_errors_are_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--out", str(tmp_path / "x"), "--dt", "-1"])
    _one_line(capsys.readouterr().err)


@pytest.mark.parametrize("extra", [
    ["--noise-q", "-1"], ["--log-every", "0"], ["--dt", "1e-4", "--control-dt", "1.5e-4"],
])
def test_invalid_values_found_by_the_library_exit_2_with_one_line(tmp_path, capsys, extra):
    code = main(["simulate", "--T", "0.01", "--out", str(tmp_path / "x"), "--quiet", *extra])
    assert code == 2
    assert _one_line(capsys.readouterr().err).startswith("rehabgp: error: ")


def test_diverging_run_exits_1_with_one_line(tmp_path, capsys):
    # a 0.3 s zero-order hold makes the sampled feedback linearisation (k1 = 30, k2 = 10)
    # unstable: the joints leave the default safety envelope within a few seconds (without
    # the estimator, whose kd dt = 6 would be refused up front)
    out = tmp_path / "div"
    code = main(["simulate", "--T", "20", "--dt", "0.01", "--control-dt", "0.3", "--out",
                 str(out), "--quiet", "--no-estimator"])
    assert code == 1
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("rehabgp: run failed: simulation diverged at t = ")
    assert "joint limits" in line
    assert not out.exists() or not any(out.iterdir())  # no outputs of a failed run


def test_simulate_help_mentions_every_option(capsys):
    with pytest.raises(SystemExit) as info:
        main(["simulate", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    expected = {"--out", "--force", "--quiet", "--dynamics", "--T", "--dt", "--control-dt",
                "--method", "--controller", "--compensation", "--no-estimator", "--noise-q",
                "--noise-qd", "--torque-limit", "--log-every", "--seed", "--help", "--debug",
                "--max-steps", "--max-log-bytes"}
    sim = next(a for a in build_parser()._subparsers._group_actions[0].choices.values()
               if a.prog.endswith("simulate"))
    declared = {s for a in sim._actions for s in a.option_strings if s.startswith("--")}
    assert declared == expected
    for option in expected:
        assert option in text, option
    for name in rg.SCENARIOS:
        assert name in text
    for name in ("result.npz", "result.csv", "states.png"):
        assert name in text


def test_console_script_version_and_one_line_error(tmp_path):
    if not CONSOLE_SCRIPT.exists():
        pytest.skip(f"console script not installed at {CONSOLE_SCRIPT}")
    v = subprocess.run([str(CONSOLE_SCRIPT), "--version"], capture_output=True, text=True,
                       timeout=60)
    assert v.returncode == 0
    assert v.stdout.strip() == f"rehabgp {rg.__version__}"
    out = tmp_path / "x"
    bad = subprocess.run([str(CONSOLE_SCRIPT), "simulate", "--T", "0.01", "--noise-q", "-1",
                          "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2
    assert _one_line(bad.stderr) == "rehabgp: error: --noise-q must be >= 0.0, got -1.0"
    assert bad.stdout == ""
