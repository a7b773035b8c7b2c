"""Invalid experiment configurations: the error names the file, the key and what is allowed;
the CLI reports it as one line with exit code 2 and creates no output folder."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rehabgp.cli import main
from rehabgp.experiments import ConfigError, load_config, validate_config
from rehabgp.experiments.config import DEFAULTS

REHABGP = Path(sys.executable).with_name("rehabgp")

# (TOML text, fragments the message must contain besides the file name)
INVALID = {
    "unknown_section": ("[experimnt]\nname = 'x'\n", ["experimnt", "experiment", "identification",
                                                      "control"]),
    "unknown_key": ("[gp]\nnuget = 1e-6\n", ["nuget", "nugget", "trend", "n_restarts"]),
    "wrong_type_number": ("[simulation]\ndt = 'fast'\n", ["[simulation] dt", "a number",
                                                          "'fast'"]),
    "wrong_type_integer": ("[gp]\nn_restarts = 2.5\n", ["[gp] n_restarts", "an integer"]),
    "wrong_type_bool": ("[gp]\nnormalize = 1\n", ["[gp] normalize", "true or false"]),
    "wrong_type_list": ("[simulation]\nq0 = [0.0]\n", ["[simulation] q0", "a list of 2 numbers"]),
    "not_allowed_choice": ("[gp]\ntrend = 'cubic'\n", ["[gp] trend", "'cubic'", "'constant'",
                                                       "'linear'", "'quadratic'"]),
    "not_allowed_plant": ("[plant]\ntype = 'bullet'\n", ["[plant] type", "'analytic'",
                                                          "'mujoco'"]),
    "not_allowed_list_item": ("[identification]\nfeatures = ['t', 'q3']\n",
                              ["[identification] features", "q3", "'t'", "'qd2'"]),
    "not_allowed_compensation": (
        "[experiment]\ntasks = ['identification', 'control']\n"
        "[control]\ncompensations = ['pid']\n",
        ["[control] compensations", "pid", "'none'", "'estimate'", "'gp'", "'oracle'"]),
    "not_allowed_split": ("[identification]\nsplit = 'kfold'\n",
                          ["[identification] split", "'random'", "'forecast'"]),
    "malformed_toml": ("[gp\ntrend = 'constant'\n", ["not valid TOML"]),
    "gp_without_identification": (
        "[experiment]\ntasks = ['control']\n[control]\ncompensations = ['none', 'gp']\n",
        ["gp", "identification", "tasks"]),
}


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("case", sorted(INVALID))
def test_load_config_error_names_file_key_and_allowed(tmp_path, case):
    text, fragments = INVALID[case]
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert str(path) in msg
    for frag in fragments:
        assert frag in msg, (case, frag, msg)
    assert "\n" not in msg


def test_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="no such configuration file") as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


def test_defaults_and_source_filled_in(tmp_path):
    path = _write(tmp_path, "[gp]\ntrend = 'linear'\n")
    cfg = load_config(path)
    assert cfg.gp.trend == "linear"
    assert cfg.gp.n_restarts == DEFAULTS["gp"]["n_restarts"]
    assert cfg.identification.to_dict() == DEFAULTS["identification"]
    assert Path(cfg.base_dir) == tmp_path.resolve()
    assert cfg.source == str(path)


def test_validate_config_uses_where():
    with pytest.raises(ConfigError, match=r"^my-source: \[gp\] unknown key"):
        validate_config({"gp": {"bogus": 1}}, where="my-source")


def test_control_only_without_gp_is_valid():
    cfg = validate_config({"experiment": {"tasks": ["control"]},
                           "control": {"compensations": ["none", "estimate", "oracle"]}})
    assert cfg.experiment.tasks == ("control",)


@pytest.mark.parametrize("case", sorted(INVALID))
def test_cli_run_invalid_config(tmp_path, capsys, case):
    text, fragments = INVALID[case]
    path = _write(tmp_path, text)
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("rehabgp: error: ")
    assert str(path) in lines[0]
    for frag in fragments:
        assert frag in lines[0]
    assert captured.out == ""
    assert not out.exists()


def test_cli_run_missing_file(tmp_path, capsys):
    path = tmp_path / "missing.toml"
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [f"rehabgp: error: {path}: no such configuration file"]


@pytest.mark.parametrize("case", ["malformed_toml", "not_allowed_choice"])
def test_cli_subprocess_invalid_config(tmp_path, case):
    text, fragments = INVALID[case]
    path = _write(tmp_path, text)
    proc = subprocess.run([str(REHABGP), "run", str(path), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("rehabgp: error: ")
    assert "Traceback" not in proc.stderr
    assert str(path) in lines[0]
    for frag in fragments:
        assert frag in lines[0]
    assert not (tmp_path / "out").exists()
