"""Offline identification from recordings: the estimator driver reproduces the simulation
loop's estimator exactly, and the round trip (simulate with sensor noise and quantisation ->
export -> drop the rates -> ``rehabgp identify``) gives GP predictions close to the
in-simulation pipeline's on the same windows, from CSV, Parquet and a ROS 2 bag."""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

import rehabgp as rg
from rehabgp.cli import main
from rehabgp.estimators import ESTIMATOR_TYPES
from rehabgp.experiments import validate_config
from rehabgp.experiments.identify import IDENTIFY_OUTPUTS, run_identify
from rehabgp.experiments.pipeline import build_setup, run_identification
from rehabgp.recordings import RecordingSpec, estimate, prepare, read_table

#: the exported columns: what a robot's controller logs (measured angles and rates, torque)
LOGGED = ("t", "y_q1", "y_q2", "y_qd1", "y_qd2", "tau1", "tau2")

#: identification at 1 kHz from a 16-bit encoder with noise; the compensated FTE with a
#: boundary layer (the paper's variant chatters too much at 1 kHz for a fair comparison)
CONFIG = {
    "experiment": {"name": "roundtrip", "seed": 0},
    "simulation": {"dt": 1e-4, "control_dt": 1e-3},
    "sensor": {"noise_q": 1e-4, "resolution_q": 2 * math.pi / 2**16, "noise_qd": 1e-3},
    "estimator": {"xi0": [0.0, 0.0], "variant": "compensated", "nu": 3.0,
                  "boundary_layer": 0.02},
    "identification": {"T": 40.0, "log_every": 1, "features": ["t", "q1", "q2"]},
    "gp": {"n_restarts": 2},
}
#: the stated tolerance of the round trip: over every window of the in-simulation run, the
#: RMS difference of the two GPs' means is at most 5 % of the range of h, per output
TOLERANCE = 0.05

TOML = """
[experiment]
name = "roundtrip"
[simulation]
dt = 1e-4
control_dt = 1e-3
[estimator]
xi0 = [0.0, 0.0]
variant = "compensated"
nu = 3.0
boundary_layer = 0.02
[identification]
T = 40.0
features = ["t", "q1", "q2"]
[gp]
n_restarts = 2
[recording]
q1 = "y_q1"
q2 = "y_q2"
"""


@pytest.fixture(scope="module")
def sim():
    """The in-simulation pipeline and its run exported as a robot's CSV log."""
    return run_identification(validate_config(CONFIG))


@pytest.fixture(scope="module")
def csv_path(sim, tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.csv"
    sim.result.to_csv(path, columns=LOGGED)
    return path


def _identify(path, spec):
    cfg = validate_config(CONFIG)
    prep = prepare(read_table(path, spec), spec)
    return run_identify(prep, cfg, build_setup(cfg)), prep


@pytest.fixture(scope="module")
def from_csv(csv_path):
    """``rehabgp identify``'s pipeline on the CSV without its rate columns."""
    return _identify(csv_path, RecordingSpec(q1="y_q1", q2="y_q2"))


def test_recorded_rates_reproduce_the_simulation_exactly(sim, csv_path):
    spec = RecordingSpec(q1="y_q1", q2="y_q2", qd1="y_qd1", qd2="y_qd2", period=1e-3)
    rec, prep = _identify(csv_path, spec)
    assert prep.issues == [] and not prep.segments[0].resampled
    # the same estimator kernels on the same measurements: the same raw output, tick by tick
    np.testing.assert_array_equal(rec.result.h_hat, sim.result.h_hat)
    np.testing.assert_array_equal(rec.result.psi, sim.result.psi)
    # the same windows after the same Lemma-1 bound, averaged in another order
    np.testing.assert_array_equal(rec.samples.t, sim.samples.t)
    np.testing.assert_allclose(rec.samples.Y, sim.samples.Y, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rec.samples.X, sim.samples.X, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rec.mean, sim.mean, rtol=1e-6, atol=1e-6)


def _compare(sim, rec):
    """RMS difference of the two GPs' means over the in-simulation windows, and the recorded
    GP's error against the true h, both relative to the range of h."""
    X, H = sim.samples.X, sim.samples.H
    span = np.ptp(H, axis=0)
    m_sim, m_rec = sim.gp.predict(X), rec.gp.predict(X)
    diff = np.sqrt(np.mean((m_rec - m_sim) ** 2, axis=0)) / span
    err = np.sqrt(np.mean((m_rec - H) ** 2, axis=0)) / span
    return diff, err


def test_round_trip_without_rates_is_within_the_stated_tolerance(sim, from_csv):
    rec, prep = from_csv
    assert prep.rates["source"] == "estimated" and prep.period == 1e-3
    # the differentiator's stated noise: the encoder's noise and step times its gain
    sigma_q = math.hypot(1e-4, 2 * math.pi / 2**16 / math.sqrt(12))
    assert prep.rates["angle_noise_std"][0] == pytest.approx(sigma_q, rel=0.25)
    assert np.array_equal(rec.samples.t, sim.samples.t)  # the same windows
    diff, err = _compare(sim, rec)
    assert np.all(diff <= TOLERANCE), diff
    assert np.all(err <= TOLERANCE), err  # and it identified h itself


def test_parquet_gives_what_csv_gives(sim, from_csv, tmp_path):
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    log = sim.result.log
    cols = {c: log[:, sim.result.columns.index(c)] for c in LOGGED}
    path = tmp_path / "run.parquet"
    pq.write_table(pa.table(cols), path)
    from_parquet, _ = _identify(path, RecordingSpec(q1="y_q1", q2="y_q2"))
    np.testing.assert_array_equal(from_parquet.samples.Y, from_csv[0].samples.Y)
    np.testing.assert_array_equal(from_parquet.mean, from_csv[0].mean)


def _write_bag(result, path, storage):
    """A run as a ROS 2 bag written with rosbags' writer: sensor_msgs/JointState on
    /joint_states (position = the measured angles) stamped with the tick times, and the torque
    as std_msgs/Float64MultiArray on /effort_cmd (no header: its receive time)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = store.types
    JointState, Array = types["sensor_msgs/msg/JointState"], types["std_msgs/msg/Float64MultiArray"]
    Header, Time = types["std_msgs/msg/Header"], types["builtin_interfaces/msg/Time"]
    layout = types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    plugin = StoragePlugin.MCAP if "mcap" in storage else StoragePlugin.SQLITE3
    empty = np.array([], dtype=np.float64)
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        joints = writer.add_connection("/joint_states", JointState.__msgtype__, typestore=store)
        effort = writer.add_connection("/effort_cmd", Array.__msgtype__, typestore=store)
        for t, y, tau in zip(result.t, result.y, result.tau):
            ns = round(t * 1e9)
            stamp = Time(sec=ns // 10**9, nanosec=ns % 10**9)
            msg = JointState(header=Header(stamp=stamp, frame_id=""), name=["hip", "knee"],
                             position=np.array(y[:2]), velocity=empty, effort=empty)
            writer.write(joints, ns, store.serialize_cdr(msg, JointState.__msgtype__))
            cmd = Array(layout=layout, data=np.array(tau))
            writer.write(effort, ns, store.serialize_cdr(cmd, Array.__msgtype__))


BAG_SPEC = RecordingSpec(t="header", q1="/joint_states:position[0]",
                         q2="/joint_states:position[1]", tau1="/effort_cmd:data[0]",
                         tau2="/effort_cmd:data[1]")


@pytest.mark.skipif(importlib.util.find_spec("rosbags") is None, reason="needs rosbags (ros)")
@pytest.mark.parametrize("storage", ["sqlite3", "mcap", "bare-mcap"])
def test_ros2_bag_reads_what_csv_reads(sim, csv_path, tmp_path, storage):
    n = 3000  # the first 3 s
    part = rg.SimulationResult(sim.result.log[:n], None, sim.result.metadata)
    bag = tmp_path / "bag"
    _write_bag(part, bag, storage)
    path = next(bag.glob("*.mcap")) if storage == "bare-mcap" else bag
    from_bag = read_table(path, BAG_SPEC)
    from_csv = read_table(csv_path, RecordingSpec(q1="y_q1", q2="y_q2"))
    assert from_bag.format == "ros2" and len(from_bag) == n
    # nanosecond stamps: the tick times to 1e-9 s; the values exactly (the torque topic
    # interpolated onto the joint topic's stamps, which it shares)
    np.testing.assert_allclose(from_bag.columns["t"], from_csv.columns["t"][:n], atol=1e-9)
    for sig in ("q1", "q2", "tau1", "tau2"):
        np.testing.assert_array_equal(from_bag.columns[sig], from_csv.columns[sig][:n])
    prep = prepare(from_bag, BAG_SPEC)
    assert prep.issues == [] and not prep.segments[0].resampled and prep.period == 1e-3
    with pytest.raises(rg.recordings.RecordingError, match=r"topic\(s\) not found: /cmd; the "
                                                           r"bag has /effort_cmd, /joint_states"):
        read_table(path, RecordingSpec(t="header", q1="/cmd:data[0]", q2=BAG_SPEC.q2,
                                       tau1=BAG_SPEC.tau1, tau2=BAG_SPEC.tau2))


@pytest.mark.slow  # compiles a loop and a driver per estimator on a fresh cache
@pytest.mark.parametrize("kind", sorted(ESTIMATOR_TYPES))
def test_offline_driver_equals_the_loop_for_every_estimator(kind):
    """The driver runs each estimator component's own kernels: on the measurements of a
    simulation (noise-free, so the first measurement is the initial state) it reproduces the
    loop's logged output exactly."""
    est = ESTIMATOR_TYPES[kind]()
    res = rg.simulate(1.0, 1e-4, control_dt=1e-3, dynamics="eq35",
                      controller=rg.FeedbackLinearization(), estimator=est)
    out = estimate(est, res.nominal_params, res.t, res.y, res.tau, res.control_dt)
    np.testing.assert_array_equal(out[:, :2], res.h_hat)


def _write_config(tmp_path, extra=""):
    path = tmp_path / "identify.toml"
    path.write_text(TOML + extra)
    return path


def test_cli_writes_the_outputs_and_the_report(sim, csv_path, from_csv, tmp_path):
    out = tmp_path / "out"
    cfg = _write_config(tmp_path)
    assert main(["identify", str(csv_path), "--config", str(cfg), "--out", str(out),
                 "--quiet"]) == 0
    for name in IDENTIFY_OUTPUTS:
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    ident = metrics["identification"]
    # no field that needs the true h
    assert set(ident["outputs"][0]) == {"sample_rmse", "sample_coverage95"}
    assert "window_bias_rms" not in ident and "sample_rmse" not in metrics["estimator"]
    assert ident["n_train"] + ident["n_test"] == len(sim.samples)
    report = json.loads((out / "recording.json").read_text())
    assert report["rates"]["source"] == "estimated" and report["rates"]["delay_s"] == 0.0
    gp = rg.UniversalKriging.load(out / "gp.npz")
    X = sim.samples.X
    # the CLI's GP is the API's, saved and loaded
    np.testing.assert_allclose(gp.predict(X), from_csv[0].gp.predict(X), rtol=1e-9,
                               atol=1e-12)


def test_cli_refuses_a_messy_recording_in_one_line_and_writes_nothing(sim, tmp_path, capsys):
    log = sim.result.log[:3000].copy()
    log[[10, 11], 0] = log[[11, 10], 0]  # two stamps swapped
    bad = rg.SimulationResult(log, None, sim.result.metadata)
    path = tmp_path / "bad.csv"
    bad.to_csv(path, columns=LOGGED)
    out = tmp_path / "out"
    code = main(["identify", str(path), "--config", str(_write_config(tmp_path)),
                 "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "time stamps go backwards at row 11" in err[0] and "sort = true" in err[0]
    assert not out.exists()


def test_cli_refuses_an_unknown_recording_key(csv_path, tmp_path, capsys):
    cfg = _write_config(tmp_path, 'angle_units = "deg"\n')
    assert main(["identify", str(csv_path), "--config", str(cfg), "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "[recording] unknown key(s) ['angle_units']" in err


def test_csv_export_selects_columns_and_round_trips_floats(sim, csv_path):
    table = read_table(csv_path, RecordingSpec(q1="y_q1", q2="y_q2", qd1="y_qd1",
                                               qd2="y_qd2"))
    np.testing.assert_array_equal(table.columns["q1"], sim.result.y[:, 0])
    np.testing.assert_array_equal(table.columns["tau2"], sim.result.tau[:, 1])
    with pytest.raises(ValueError, match="unknown"):
        sim.result.to_csv(csv_path.with_name("x.csv"), columns=("t", "nope"))


@pytest.mark.slow  # about half a minute of CPU: a 600 s run, its 600 000-row CSV, the identify
def test_ten_minute_recording_with_the_sparse_gp(tmp_path):
    """The benchmark's case, run for correctness (its speed is benchmarks/bench_identify.py's):
    a 10-minute 1 kHz recording without rates, identified by the CLI with the sparse GP."""
    from importlib.util import module_from_spec, spec_from_file_location
    from pathlib import Path

    path = Path(__file__).parents[2] / "benchmarks" / "bench_identify.py"
    spec = spec_from_file_location("bench_identify", path)
    bench = module_from_spec(spec)
    spec.loader.exec_module(bench)
    sim, recording, config, _ = bench.make_recording(600.0, tmp_path)
    out = tmp_path / "out"
    assert main(["identify", str(recording), "--config", str(config), "--out", str(out),
                 "--quiet"]) == 0
    report = json.loads((out / "recording.json").read_text())
    assert report["n_rows"] == 600_000 and len(report["segments"]) == 1
    assert report["issues"] == [] and report["rates"]["source"] == "estimated"
    gp = rg.gp.SparseUniversalKriging.load(out / "gp.npz")
    assert gp.inducing_points_.shape[0] == 100
    assert np.all(bench.nrmse(sim, gp) < 0.05)  # the friction identified from the recording
