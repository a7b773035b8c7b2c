"""Result persistence: lossless npz round trip, CSV export, clear errors on bad files."""

from __future__ import annotations

import csv
import zipfile

import numpy as np
import pytest

import rehabgp as rg


@pytest.fixture(scope="module")
def result():
    return rg.simulate(0.5, 1e-3, dynamics="eq36", controller=rg.FeedbackLinearization(),
                       estimator=rg.FiniteTimeEstimator(), sampler=rg.IntegrateAndDump(50.0),
                       sensor=rg.Sensor(noise_q=1e-3), seed=4)


def test_save_load_is_lossless(result, tmp_path):
    path = result.save(tmp_path / "r.npz")
    back = rg.SimulationResult.load(path)
    assert np.array_equal(back.log, result.log)
    assert np.array_equal(back.samples, result.samples)
    assert back.metadata == result.metadata
    assert not list(tmp_path.glob(".*")), "temporary file left behind"


def test_views_have_documented_shapes(result):
    n = len(result)
    assert result.t.shape == (n,) and result.q.shape == (n, 2) and result.y.shape == (n, 4)
    assert result.h_hat.shape == (n, 2) and result.psi.shape == (n, 2)
    assert rg.simulate(0.1, 1e-3).h_hat is None


def test_csv_export(result, tmp_path):
    path = result.to_csv(tmp_path / "r.csv")
    with open(path) as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == list(rg.SimulationResult.columns)
    assert len(rows) == len(result) + 1
    np.testing.assert_allclose(np.array(rows[1:], dtype=float), result.log, rtol=1e-15)


def test_truncated_file_gives_clear_error(result, tmp_path):
    path = result.save(tmp_path / "r.npz")
    data = path.read_bytes()
    bad = tmp_path / "bad.npz"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="corrupt or unreadable"):
        rg.SimulationResult.load(bad)


def test_foreign_files_give_clear_errors(tmp_path):
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a rehabgp file"):
        rg.SimulationResult.load(tmp_path / "other.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ValueError, match="corrupt or unreadable"):
        rg.SimulationResult.load(tmp_path / "text.npz")
    with pytest.raises(ValueError, match="no such file"):
        rg.SimulationResult.load(tmp_path / "missing.npz")


def test_newer_format_version_is_refused(result, tmp_path):
    from rehabgp._io import save_container

    path = save_container(tmp_path / "v9.npz", "rehabgp.simulation", 9, {}, {"log": result.log})
    with pytest.raises(ValueError, match=r"unsupported rehabgp\.simulation format version 9"):
        rg.SimulationResult.load(path)
    assert zipfile.is_zipfile(path)


def test_plot_writes_png(result, tmp_path):
    result.plot(tmp_path / "s.png")
    assert (tmp_path / "s.png").read_bytes()[:4] == b"\x89PNG"
