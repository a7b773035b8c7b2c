"""Own experiments through ``rehabgp run CONFIG.toml``: user dynamics resolved next to the
config file, the forecast split, control-only runs, and rerunning into a used folder."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rehabgp._io import load_container
from rehabgp._outputs import MANIFEST
from rehabgp.cli import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

MYDYN = """\
import numpy as np


def h(t, q, qd):
    return np.array([0.5 * np.sin(t) + 0.2, 0.3 * np.cos(t)])
"""

# coarse steps keep these runs fast (the user's h is a Python callable)
FAST = "[simulation]\ndt = 1e-3\ncontrol_dt = 1e-3\n"

OWN = """\
[experiment]
name = "own"
seed = 3
tasks = ["identification", "control"]
[dynamics]
name = "mydyn.py:h"
""" + FAST + """\
[identification]
T = 6.0
split = "forecast"
test_fraction = 0.25
[control]
T = 3.0
metric_start = 1.0
compensations = ["none", "gp"]
"""

CONTROL_ONLY = """\
[experiment]
name = "control-only"
tasks = ["control"]
""" + FAST + """\
[control]
T = 3.0
metric_start = 1.0
compensations = ["none", "estimate", "oracle"]
"""

IDENT_ONLY = """\
[experiment]
name = "ident-only"
""" + FAST + """\
[identification]
T = 6.0
"""


def _h(t):
    return np.stack([0.5 * np.sin(t) + 0.2, 0.3 * np.cos(t)], axis=-1)


def _files(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def _config(folder: Path, name: str, text: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def own_run(tmp_path_factory):
    """``rehabgp run`` of a config using ``mydyn.py:h`` from another working directory."""
    base = tmp_path_factory.mktemp("own")
    cfg = _config(base / "configs", "own.toml", OWN)
    (base / "configs" / "mydyn.py").write_text(MYDYN)
    elsewhere = base / "elsewhere"
    elsewhere.mkdir()
    out = base / "out"
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(elsewhere)
        code = main(["run", str(cfg), "--out", str(out), "--quiet"])
    return code, out


@pytest.fixture(scope="module")
def control_only_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("control_only")
    cfg = _config(base, "ctl.toml", CONTROL_ONLY)
    out = base / "out"
    code = main(["run", str(cfg), "--out", str(out), "--quiet"])
    return code, out


def test_own_dynamics_resolved_next_to_config(own_run):
    code, out = own_run
    assert code == 0
    _, arrays = load_container(out / "data.npz", "rehabgp.experiment", 1)
    # the true h of the samples is the window average of the user's h (not eq. 35)
    assert np.allclose(arrays["samples_H"], _h(arrays["samples_t"]), atol=2e-3)
    assert np.allclose(arrays["ident_h"], _h(arrays["ident_t"]), atol=1e-9)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["experiment"] == "own"
    assert metrics["seed"] == 3
    assert set(metrics["control"]["rms_error"]) == {"none", "gp"}
    config = json.loads((out / "config.json").read_text())
    assert config["dynamics"]["name"] == "mydyn.py:h"


def test_own_run_outputs(own_run):
    _, out = own_run
    assert _files(out) >= {"metrics.json", "data.npz", "config.json", "gp.npz", "joint1.png",
                           "joint2.png", "torques.png", "identification/identification.png",
                           "identification/torques.png"}
    for png in out.rglob("*.png"):
        assert png.read_bytes()[:8] == PNG_MAGIC


def test_gp_npz_loads_as_a_compensator(own_run):
    import rehabgp as rg
    from rehabgp.gp import load_gp

    _, out = own_run
    config = json.loads((out / "config.json").read_text())
    comp = rg.Compensator.load(out / "gp.npz")
    assert list(comp.features) == config["identification"]["features"]
    assert comp.params == rg.RobotParams.default()  # the nominal model: [robot] preset
    assert comp.guard == {"beta": config["control"]["guard_beta"],
                          "slope_margin": config["control"]["guard_slope_margin"],
                          "gains": [config["controller"]["k1"], config["controller"]["k2"]]}
    gp, _ = load_gp(out / "gp.npz")
    comp.step(1.0, (0.05, -0.02), (0.1, 0.0))
    values = dict(zip(("t", "q1", "q2", "qd1", "qd2"), (1.0, 0.05, -0.02, 0.1, 0.0)))
    X = np.array([[values[f] for f in comp.features]])
    mean, std = gp.predict(X, return_std=True)
    np.testing.assert_allclose(comp.out[4:6], mean[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(comp.out[2:4], std[0], rtol=1e-7, atol=1e-12)


def test_forecast_split_tests_on_the_last_windows(own_run):
    _, out = own_run
    meta, arrays = load_container(out / "data.npz", "rehabgp.experiment", 1)
    n = arrays["samples_t"].size
    n_test = round(0.25 * n)
    assert arrays["test"].tolist() == list(range(n - n_test, n))
    assert arrays["train"].tolist() == list(range(n - n_test))
    t = arrays["samples_t"]
    assert t[arrays["train"]].max() < t[arrays["test"]].min()
    assert meta["identification"]["split"] == "forecast"
    assert meta["identification"]["n_test"] == n_test


def test_control_only_without_gp(control_only_run):
    code, out = control_only_run
    assert code == 0
    assert _files(out) == {"metrics.json", "timing.json", "data.npz", "config.json",
                           "joint1.png", "joint2.png", "exercises.png", "torques.png", MANIFEST}
    metrics = json.loads((out / "metrics.json").read_text())
    assert "identification" not in metrics
    c = metrics["control"]
    assert set(c["rms_error"]) == {"none", "estimate", "oracle"}
    # oracle compensation cancels the unknown dynamics, so it tracks better than none
    for j in range(2):
        assert c["rms_error"]["oracle"][j] < c["rms_error"]["none"][j]


def test_gp_compensation_without_identification_is_refused(tmp_path, capsys):
    cfg = _config(tmp_path, "bad.toml", CONTROL_ONLY.replace('"oracle"]', '"oracle", "gp"]'))
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("rehabgp: error: ")
    assert str(cfg) in err[0] and "'gp'" in err[0] and "identification" in err[0]
    assert not out.exists()


def test_rerun_without_force_is_refused(control_only_run, tmp_path):
    _, earlier = control_only_run
    out = tmp_path / "out"
    shutil.copytree(earlier, out)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    cfg = _config(tmp_path, "ctl.toml", CONTROL_ONLY)
    proc = subprocess.run([str(Path(sys.executable).with_name("rehabgp")), "run", str(cfg),
                           "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rehabgp: error: ")
    assert "--force" in lines[0] and "Traceback" not in proc.stderr
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def _force_ident_only_over(earlier: Path, tmp_path: Path) -> Path:
    """Copy an earlier run to a fresh folder and rerun an identification-only config there."""
    out = tmp_path / "out"
    shutil.copytree(earlier, out)
    cfg = _config(tmp_path, "ident.toml", IDENT_ONLY)
    assert main(["run", str(cfg), "--out", str(out), "--quiet", "--force"]) == 0
    return out


def test_rerun_with_force_replaces_metrics(control_only_run, tmp_path):
    out = _force_ident_only_over(control_only_run[1], tmp_path)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["experiment"] == "ident-only"
    assert "control" not in metrics and "identification" in metrics
    meta, arrays = load_container(out / "data.npz", "rehabgp.experiment", 1)
    assert meta["experiment"] == "ident-only"
    assert not any(k.startswith("control_") for k in arrays)


def test_rerun_with_force_leaves_no_outputs_of_the_earlier_run(control_only_run, tmp_path):
    out = _force_ident_only_over(control_only_run[1], tmp_path)
    assert _files(out) == {"metrics.json", "timing.json", "data.npz", "config.json", "gp.npz",
                           "identification.png", "torques.png", MANIFEST}
