"""Reproduction of the paper's examples with the shipped configurations (issue 5 targets),
the outputs they write, determinism, and rerunning into an existing folder."""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from rehabgp._io import load_container
from rehabgp.cli import main
from rehabgp.experiments import load_config, reproduce, run_experiment
from rehabgp.experiments.runner import example_config_path

pytestmark = pytest.mark.slow

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
OUTPUT_KEYS = {"rmse", "nrmse", "r2", "coverage95", "msll"}
COMPENSATIONS = ("none", "estimate", "gp", "oracle")
GENERALIZATION = ("generalization_friction", "generalization_human_force")


@pytest.fixture(scope="module")
def repro(tmp_path_factory):
    """Run ``reproduce all`` once; returns (root folder, metrics by configuration)."""
    root = tmp_path_factory.mktemp("reproduce")
    metrics = reproduce("all", root, quiet=True, print_summary=False)
    return root, metrics


def _strict_json(path: Path) -> dict:
    def no_constant(name):
        raise ValueError(f"{path}: non-finite {name} in JSON")
    return json.loads(path.read_text(), parse_constant=no_constant)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _is_png(path: Path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(8) == PNG_MAGIC


def test_reproduce_returns_metrics_written_to_disk(repro):
    root, metrics = repro
    assert set(metrics) == {"example1", "example2", "example3", *GENERALIZATION}
    for name, m in metrics.items():
        assert _strict_json(root / name / "metrics.json") == m
        assert m["experiment"] == name


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_identification_metrics_schema(repro, name):
    root, _ = repro
    m = _strict_json(root / name / "metrics.json")
    ident = m["identification"]
    assert len(ident["outputs"]) == 2
    for o in ident["outputs"]:
        assert set(o) >= OUTPUT_KEYS
        assert all(isinstance(o[k], float) for k in OUTPUT_KEYS)
    assert isinstance(ident["n_train"], int) and isinstance(ident["n_test"], int)
    assert ident["n_train"] > 0 and ident["n_test"] > 0
    assert "fit_seconds" not in ident  # wall-clock time lives in timing.json
    timing = _strict_json(root / name / "timing.json")
    assert timing["fit_seconds"] > 0 and timing["wall_seconds"] > timing["fit_seconds"]
    est = m["estimator"]
    assert set(est) >= {"convergence_time_bound", "convergence_time_observed", "sample_rmse"}
    assert len(est["sample_rmse"]) == 2
    # Lemma 1: the estimator has converged by the bound
    assert est["convergence_time_observed"] is not None
    assert 0 <= est["convergence_time_observed"] <= est["convergence_time_bound"]
    # test_fraction = 0.3 of the samples kept after the bound
    n = ident["n_train"] + ident["n_test"]
    assert n == est["n_samples"]
    assert ident["n_test"] == round(0.3 * n)


def test_example1_targets(repro):
    _, metrics = repro
    for o in metrics["example1"]["identification"]["outputs"]:
        assert o["nrmse"] <= 0.05
        assert 0.85 <= o["coverage95"] <= 1.0


def test_example2_targets(repro):
    _, metrics = repro
    for o in metrics["example2"]["identification"]["outputs"]:
        assert o["nrmse"] <= 0.15


def test_example3_control_schema_and_targets(repro):
    root, _ = repro
    c = _strict_json(root / "example3" / "metrics.json")["control"]
    for key in ("rms_error", "max_abs_torque", "torque_roughness"):
        assert set(c[key]) == set(COMPENSATIONS)
        for comp in COMPENSATIONS:
            assert len(c[key][comp]) == 2
            assert all(isinstance(v, float) and v >= 0 for v in c[key][comp])
    err, rough = c["rms_error"], c["torque_roughness"]
    for j in range(2):
        assert err["gp"][j] <= 0.25 * err["none"][j]
        assert rough["gp"][j] < 0.1 * rough["estimate"][j]


def _ratio(ex: dict, key: str, comp: str) -> np.ndarray:
    return np.array(ex[key][comp]) / np.array(ex[key]["none"])


@pytest.mark.parametrize("name", GENERALIZATION)
def test_generalization_tracking_targets(repro, name):
    """Issue 9, measured by the shipped reproduction: inside the envelope gp and gp_confident
    at most 0.15 of none; outside it gp_confident never above none and gp_online at most 0.3
    of none over the exercise's last half."""
    _, metrics = repro
    exercises = metrics[name]["control"]["exercises"]
    assert list(exercises) == ["inside", "larger", "faster"]
    for comp in ("gp", "gp_confident"):
        assert np.all(_ratio(exercises["inside"], "rms_error", comp) <= 0.15), comp
    for ex in ("larger", "faster"):
        assert np.all(_ratio(exercises[ex], "rms_error", "gp_confident") <= 1.0), ex
        assert np.all(_ratio(exercises[ex], "rms_error_last_half", "gp_online") <= 0.3), ex
    for ex in exercises.values():
        assert set(ex["backoff_fraction"]) == {"gp_confident", "gp_online"}
        assert all(0.0 <= b <= 1.0 for b in ex["backoff_fraction"]["gp_confident"])
        assert ex["online"]["gp_online"]["n_admitted"] <= ex["online"]["gp_online"]["n_offered"]


def test_oracle_is_the_best_compensation_of_every_shipped_run(repro):
    """Issue 19: the oracle (h_true one tick late, extrapolated to the tick's middle) tracks
    at least as well as every other compensation, on both joints of every exercise."""
    _, metrics = repro
    checked = 0
    for name, m in metrics.items():
        control = m.get("control")
        if not control or "oracle" not in control["rms_error"]:
            continue
        for ex in control.get("exercises", {"reference": control}).values():
            err = ex["rms_error"]
            for comp, e in err.items():
                assert np.all(np.array(err["oracle"]) <= np.array(e)), (name, comp, err)
            checked += 1
    assert checked == 7  # example3 and the two generalisation configurations' 3 exercises


def test_generalization_friction_identifies_h_true(repro):
    """Issue 19's target: with the 10 % mass mismatch, identification NRMSE against h_true
    (everything the nominal model lacks) at most 5 % on both outputs (measured 4.4 % / 3.5 %
    with the guarded second pass; 5.6 % / 4.1 % before it)."""
    _, metrics = repro
    outputs = metrics["generalization_friction"]["identification"]["outputs"]
    assert all(o["nrmse"] <= 0.05 for o in outputs), [o["nrmse"] for o in outputs]


@pytest.mark.parametrize("name", GENERALIZATION)
@pytest.mark.xfail(strict=True, reason="the identified GP's own std is not calibrated on the "
                   "shipped unseen exercises (measured coverage95 of the gp runs' samples, "
                   "joints 1 / 2: friction 0.84 / 0.92 inside, 0.32 / 0.85 larger, 0.39 / 0.59 "
                   "faster; "
                   "human_force 1.0 / 1.0, 0.89 / 0.84, 0.80 / 0.84); see docs/generalization.md")
def test_generalization_coverage_target(repro, name):
    """Issue 9's calibration target: coverage95 of the identified GP on every unseen
    exercise's samples within 0.85-0.99."""
    _, metrics = repro
    for ex in metrics[name]["control"]["exercises"].values():
        cov = np.array(ex["coverage95"]["gp"])
        assert np.all((cov >= 0.85) & (cov <= 0.99))


@pytest.mark.parametrize("name", GENERALIZATION)
def test_generalization_calibrated_coverage_target(repro, name):
    """Issue 9's calibration target with the identified GP's std calibrated online
    (ConformalScale): within 0.85-0.99 on every unseen exercise; gp_online's model at least
    0.85."""
    _, metrics = repro
    for ex in metrics[name]["control"]["exercises"].values():
        cov = np.array(ex["coverage95_calibrated"]["gp"])
        assert np.all((cov >= 0.85) & (cov <= 0.99)), cov
        assert np.all(np.array(ex["online"]["gp_online"]["coverage95_calibrated"]) >= 0.85)
        assert all(s > 0 for s in ex["std_scale"]["gp"])


@pytest.mark.parametrize("name, figures", [
    ("example1", ["identification.png", "torques.png"]),
    ("example2", ["identification.png", "torques.png"]),
    ("example3", ["joint1.png", "joint2.png", "torques.png",
                  "identification/identification.png", "identification/torques.png"]),
    *((name, ["exercises.png", "gp_std.png", "coverage.png", "joint1.png",
              "identification/identification.png"])
      for name in GENERALIZATION),
])
def test_figures_are_png(repro, name, figures):
    root, _ = repro
    for fig in figures:
        path = root / name / fig
        assert path.is_file(), path
        assert _is_png(path), path


@pytest.mark.parametrize("name", ["example1", "example2", "example3"])
def test_data_npz_loadable(repro, name):
    root, metrics = repro
    meta, arrays = load_container(root / name / "data.npz", "rehabgp.experiment", 1)
    assert meta == metrics[name]
    n = meta["estimator"]["n_samples"]
    assert arrays["samples_X"].shape == (n, 3)
    assert arrays["samples_Y"].shape == arrays["samples_H"].shape == (n, 2)
    train, test = arrays["train"], arrays["test"]
    assert train.size == meta["identification"]["n_train"]
    assert test.size == meta["identification"]["n_test"]
    assert np.intersect1d(train, test).size == 0
    assert arrays["test_mean"].shape == arrays["test_std"].shape == (test.size, 2)
    if name == "example3":
        for comp in COMPENSATIONS:
            t = arrays[f"control_{comp}_t"]
            assert arrays[f"control_{comp}_q"].shape == (t.size, 2)
            assert arrays[f"control_{comp}_tau"].shape == (t.size, 2)


def test_config_json_is_the_full_configuration(repro):
    root, _ = repro
    written = _strict_json(root / "example3" / "config.json")
    assert written == load_config(example_config_path("example3")).to_dict()


def test_determinism_same_config_same_arrays(tmp_path):
    cfg = load_config(example_config_path("example1"))
    m1 = run_experiment(cfg, tmp_path / "a", quiet=True, print_summary=False)
    m2 = run_experiment(cfg, tmp_path / "b", quiet=True, print_summary=False)
    meta1, arr1 = load_container(tmp_path / "a" / "data.npz", "rehabgp.experiment", 1)
    meta2, arr2 = load_container(tmp_path / "b" / "data.npz", "rehabgp.experiment", 1)
    assert set(arr1) == set(arr2)
    for key in arr1:
        assert arr1[key].dtype == arr2[key].dtype, key
        assert np.array_equal(arr1[key], arr2[key]), key
    assert m1 == m2 and meta1 == meta2
    for name in ("metrics.json", "data.npz", "gp.npz"):  # byte-identical, wall clock apart
        assert _sha256(tmp_path / "a" / name) == _sha256(tmp_path / "b" / name), name


def test_cli_reproduce_refuses_earlier_run_and_replaces_it_with_force(repro, tmp_path, capsys):
    _, metrics = repro
    out = tmp_path / "out"
    assert main(["reproduce", "example1", "--out", str(out), "--quiet"]) == 0
    (out / "example1" / "metrics.json").write_text("{}\n")  # an "earlier", different run
    (out / "example1" / "notes.txt").write_text("mine")  # the user's own files and folder
    (out / "example1" / "analysis").mkdir()
    (out / "example1" / "analysis" / "fig.png").write_bytes(PNG_MAGIC)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))

    assert main(["reproduce", "example1", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("rehabgp: error: ") and "--force" in err[0]
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert (out / "example1" / "metrics.json").read_text() == "{}\n"

    assert main(["reproduce", "example1", "--out", str(out), "--quiet", "--force"]) == 0
    assert capsys.readouterr().err == ""
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # same files
    assert (out / "example1" / "notes.txt").read_text() == "mine"
    assert (out / "example1" / "analysis" / "fig.png").read_bytes() == PNG_MAGIC
    fresh = _strict_json(out / "example1" / "metrics.json")
    assert fresh == metrics["example1"]


def test_reproduce_one_example_keeps_the_others(repro, tmp_path):
    root, _ = repro
    out = tmp_path / "out"
    assert main(["reproduce", "example2", "--out", str(out), "--quiet"]) == 0
    earlier = (out / "example2" / "metrics.json").read_bytes()
    assert main(["reproduce", "example1", "--out", str(out), "--quiet", "--force"]) == 0
    assert (out / "example2" / "metrics.json").read_bytes() == earlier
    assert (out / "example1" / "metrics.json").read_bytes() == \
        (root / "example1" / "metrics.json").read_bytes()


def test_outputs_of_a_folder_without_manifest_are_not_overwritten(repro, tmp_path, capsys):
    root, _ = repro
    out = tmp_path / "out"
    shutil.copytree(root / "example1", out / "example1")  # no manifest: not known as rehabgp's
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert main(["reproduce", "example1", "--out", str(out), "--quiet", "--force"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "was not written by rehabgp" in err[0]
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_cli_reproduce_subprocess_refusal(repro):
    import subprocess

    root, _ = repro
    proc = subprocess.run([str(Path(sys.executable).with_name("rehabgp")), "reproduce",
                           "example1", "--out", str(root), "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert len(proc.stderr.splitlines()) == 1
    assert "Traceback" not in proc.stderr
    assert "--force" in proc.stderr
