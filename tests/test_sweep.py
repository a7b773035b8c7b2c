"""Sweeps: validation before anything runs, the tidy table, resuming, and the same results on
every backend."""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import pytest

from rehabgp.cli import main
from rehabgp.robot import RobotParams
from rehabgp.sweep import MAX_RUNS, load_sweep, plan_sweep
from rehabgp.sweep.core import THIGH_OF_HEIGHT, run_seed

SMALL = """
[sweep]
name = "small"
seed = 7

[grid]
estimator = ["ndob", "kalman"]
scenario = ["eq35"]
noise_qd = [0.0, 0.01]

[patients]
count = 1
body_mass = [60.0, 90.0]
height = [1.6, 1.9]

[base.experiment]
tasks = ["identification"]
[base.simulation]
dt = 0.001
[base.identification]
T = 3.0
log_every = 1
[base.gp]
n_restarts = 1
"""

WALL = ("wall_seconds", "wall_per_sim_second")


def write(tmp_path, text=SMALL, name="s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def read_rows(out: Path) -> list[dict]:
    with open(out / "results.csv") as fh:
        return list(csv.DictReader(fh))


def strip_wall(rows):
    return [{k: v for k, v in r.items() if k not in WALL} for r in rows]


@pytest.fixture(scope="module")
def serial_out(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    out = tmp / "out"
    assert main(["sweep", str(write(tmp)), "--out", str(out), "--quiet"]) == 0
    return tmp, out


@pytest.mark.parametrize("text, match", [
    (SMALL + "\n[extra]\n", r"unknown section\(s\) \['extra'\]"),
    (SMALL.replace('seed = 7', 'seed = 7\nworkerz = 2'),
     r"\[sweep\] unknown key\(s\) \['workerz'\]"),
    (SMALL.replace('noise_qd = [0.0, 0.01]', 'noise_qd = []'),
     r"\[grid\] noise_qd must be a non-empty list"),
    (SMALL.replace('"ndob", "kalman"', '"ndob", "luenberger"'),
     r"estimator: unknown \['luenberger'\]"),
    (SMALL.replace('[grid]', '[grid]\nfoo = [1]'), r"unknown axis 'foo'"),
    (SMALL.replace('T = 3.0', 'T = -3.0'), r"run 0 .*\[identification\] T"),
    (SMALL.replace('[base.gp]', '[base.gp]\nbogus = 1'), r"\[gp\] unknown key\(s\) \['bogus'\]"),
    (SMALL.replace('[0.0, 0.01]', "[" + ", ".join(str(0.001 * i) for i in range(MAX_RUNS)) + "]"),
     rf"more than {MAX_RUNS}; pass --yes"),
])
def test_bad_sweep_files_exit_2_with_one_line_before_anything_runs(tmp_path, capsys, text,
                                                                   match):
    out = tmp_path / "out"
    assert main(["sweep", str(write(tmp_path, text)), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("rehabgp: error:")
    import re

    assert re.search(match, err), err
    assert not out.exists()


def test_table_has_a_row_per_run_with_swept_values_and_metrics(serial_out):
    out = serial_out[1]
    rows = read_rows(out)
    assert [int(r["index"]) for r in rows] == [0, 1, 2, 3]
    assert [(r["estimator"], float(r["noise_qd"])) for r in rows] == [
        ("ndob", 0.0), ("ndob", 0.01), ("kalman", 0.0), ("kalman", 0.01)]
    for r in rows:
        assert r["status"] == "ok"
        assert int(r["seed"]) == run_seed(7, int(r["index"]))
        for col in ("sample_rmse_1", "nrmse_2", "chatter_rms_1", "convergence_observed",
                    "convergence_bound", "wall_per_sim_second", "body_mass", "height"):
            assert float(r[col]) >= 0.0, col
    # noise raises the sample error of the NDOB (h_hat = z + L qd carries L x noise)
    assert float(rows[1]["sample_rmse_1"]) > 3 * float(rows[0]["sample_rmse_1"])
    assert (out / "runs").is_dir() and len(list((out / "runs").glob("*.json"))) == 4
    if importlib.util.find_spec("pyarrow"):
        import pyarrow.parquet as pq

        assert pq.read_table(out / "results.parquet").num_rows == 4
    assert (out / "figures" / "sample_rmse_vs_noise.png").is_file()


def test_patients_come_from_anthropometry_within_the_ranges(serial_out):
    tmp, out = serial_out
    rows = read_rows(out)
    mass, height = float(rows[0]["body_mass"]), float(rows[0]["height"])
    assert 60 <= mass <= 90 and 1.6 <= height <= 1.9
    cfg = plan_sweep(load_sweep(tmp / "s.toml"), tmp / "elsewhere").runs[0].cfg
    expected = RobotParams.from_anthropometry(mass, THIGH_OF_HEIGHT * height, 0.246 * height)
    assert cfg.robot.params["m1"] == pytest.approx(expected.m1, rel=1e-3)


def test_resume_skips_finished_runs(serial_out, tmp_path):
    tmp, out = serial_out
    copy = tmp_path / "copy"
    import shutil

    shutil.copytree(out, copy)
    first = sorted((copy / "runs").glob("*.json"))[0]
    first.unlink()
    (copy / "results.csv").unlink()
    plan = plan_sweep(load_sweep(tmp / "s.toml"), copy)   # no --force needed to resume
    assert len(plan.pending) == 1 and plan.pending[0].hash == first.stem
    plan.run(quiet=True)
    assert strip_wall(read_rows(copy)) == strip_wall(read_rows(out))


def test_a_folder_with_foreign_files_needs_force(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("x")
    assert main(["sweep", str(write(tmp_path)), "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err


@pytest.mark.slow
def test_processes_give_the_serial_table(serial_out, tmp_path):
    tmp, out = serial_out
    assert main(["sweep", str(tmp / "s.toml"), "--out", str(tmp_path / "p"), "--quiet",
                 "--workers", "2"]) == 0
    assert strip_wall(read_rows(tmp_path / "p")) == strip_wall(read_rows(out))


@pytest.mark.slow
def test_dask_local_cluster_gives_the_serial_table(serial_out, tmp_path):
    if importlib.util.find_spec("distributed") is None:
        pytest.skip("dask.distributed is not installed (pip install 'rehabgp[dask]')")
    from distributed import LocalCluster

    tmp, out = serial_out
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert main(["sweep", str(tmp / "s.toml"), "--out", str(tmp_path / "d"), "--quiet",
                     "--scheduler", cluster.scheduler_address]) == 0
    assert strip_wall(read_rows(tmp_path / "d")) == strip_wall(read_rows(out))
    meta = json.loads((tmp_path / "d" / "sweep.json").read_text())
    assert len(meta["runs"]) == 4


def test_a_base_file_with_optional_keys_is_taken_as_written(tmp_path):
    """A shipped configuration as [sweep] base: its optional keys (None when validated) must
    not reach the second validation of each run."""
    from rehabgp.experiments.runner import example_config_path
    from rehabgp.sweep.core import _build_runs, load_sweep

    path = write(tmp_path, f'[sweep]\nbase = "{example_config_path("generalization_friction")}"'
                           '\n[grid]\n"plant.mass_scale" = [1.0, 1.2]\n')
    runs = _build_runs(load_sweep(path), {})
    assert [r.cfg.plant.mass_scale for r in runs] == [1.0, 1.2]
    assert runs[0].cfg.control.exercises[0]["name"] == "inside"
