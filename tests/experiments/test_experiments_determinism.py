"""The same configuration and seed give byte-identical metrics.json, data.npz and gp.npz; the
wall-clock durations are in timing.json."""

from __future__ import annotations

import hashlib
import json
import time

import pytest

from rehabgp.cli import main

SMALL = """\
[experiment]
name = "small"
seed = 4
tasks = ["identification", "control"]
[simulation]
dt = 1e-3
control_dt = 1e-3
[sensor]
noise_qd = 0.001
[identification]
T = 5.0
[gp]
n_restarts = 1
[control]
T = 2.0
metric_start = 1.0
compensations = ["none", "gp"]
"""


def _sha256(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.slow
def test_same_config_gives_identical_bytes(tmp_path):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    for name in ("a", "b"):
        assert main(["run", str(cfg), "--out", str(tmp_path / name), "--quiet"]) == 0
        time.sleep(2.1)  # zip timestamps have a 2 s resolution: the runs differ in wall time
    for name in ("metrics.json", "data.npz", "gp.npz", "config.json"):
        assert _sha256(tmp_path / "a" / name) == _sha256(tmp_path / "b" / name), name
    metrics = (tmp_path / "a" / "metrics.json").read_text()
    assert "seconds" not in metrics
    timing = json.loads((tmp_path / "a" / "timing.json").read_text())
    assert set(timing) == {"fit_seconds", "simulation_wall_seconds", "wall_seconds"}
    assert all(v > 0 for v in timing.values())
