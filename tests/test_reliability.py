"""The second reliability battery (issue 24), kept as tests: each bad outcome it found is
reproduced here first, then shown impossible. Fast cases only (tiny runs); the CLI's error
taxonomy is walked by ``test_cli_errors.py``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from rehabgp._io import FormatError, check_npz_members
from rehabgp._outputs import MANIFEST, output_transaction, read_manifest
from rehabgp.cli import main

FAST = ["--T", "0.5", "--dt", "1e-3", "--control-dt", "1e-3", "--quiet"]
SRC = str(Path(__file__).parents[1] / "src")
NAMES = ["config.json", "data.npz", "metrics.json", "sub/gp.npz"]


def _write(folder: Path, names, text: str) -> None:
    for name in names:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(text)


# --- 1. a manifest entry never leaves --out ---------------------------------------------------

def test_force_never_deletes_files_a_manifest_names_outside_out(tmp_path):
    out = tmp_path / "o"
    with output_transaction(out, False, NAMES) as staging:  # what every command runs through
        _write(staging, NAMES, "old")
    victim, absolute = tmp_path / "victim.txt", tmp_path / "abs" / "victim2.txt"
    victim.write_text("mine")
    absolute.parent.mkdir()
    absolute.write_text("mine too")
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "x").write_text("through a link")
    (out / "link").symlink_to(tmp_path / "elsewhere")
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["files"] += ["../victim.txt", str(absolute), "link/x", "a/../../victim.txt"]
    manifest["dirs"] += ["..", "link"]
    (out / MANIFEST).write_text(json.dumps(manifest))
    with output_transaction(out, True, ["result.npz"]) as staging:
        _write(staging, ["result.npz"], "new")
    assert victim.read_text() == "mine" and absolute.read_text() == "mine too"
    assert (tmp_path / "elsewhere" / "x").read_text() == "through a link"
    assert read_manifest(out)["files"] == ["result.npz"]


# --- 2. a user's file next to --out is never overwritten ------------------------------------

DIVERGE = ["simulate", "--T", "20", "--dt", "0.01", "--control-dt", "0.3", "--quiet",
           "--no-estimator"]


def test_divergence_does_not_overwrite_a_users_file_next_to_out(tmp_path, capsys):
    out = tmp_path / "o"
    mine = tmp_path / "o.partial.npz"
    mine.write_text("mine\n")
    assert main([*DIVERGE, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert mine.read_text() == "mine\n"
    assert "o-2.partial.npz" in err and (tmp_path / "o-2.partial.npz").is_file()
    # rehabgp's own partial result of an earlier run is replaced, not piled up
    assert main([*DIVERGE, "--out", str(out)]) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o-2.partial.npz", "o.partial.npz"]


# --- 8. an interrupted --force never leaves a mix of two runs -------------------------------

def test_ctrl_c_during_the_final_moves_leaves_the_whole_new_run(tmp_path, monkeypatch):
    out = tmp_path / "o"
    with output_transaction(out, False, NAMES) as staging:
        _write(staging, NAMES, "old")
    real, calls = os.replace, []

    def slow_replace(src, dst):  # a slow file system, and Ctrl-C after the second move
        calls.append(dst)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGINT)
        real(src, dst)

    monkeypatch.setattr(os, "replace", slow_replace)
    with pytest.raises(KeyboardInterrupt, match="already finished"):
        with output_transaction(out, True, NAMES) as staging:
            _write(staging, NAMES, "new")
    monkeypatch.undo()
    assert len(calls) >= len(NAMES)
    assert {n: (out / n).read_text() for n in NAMES} == dict.fromkeys(NAMES, "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


def test_a_commit_killed_midway_is_completed_by_the_next_command(tmp_path):
    out = tmp_path / "o"
    with output_transaction(out, False, NAMES) as staging:
        _write(staging, NAMES, "old")
    (out / "user.txt").write_text("mine")
    script = textwrap.dedent(f"""
        import os, sys, time
        sys.path.insert(0, {SRC!r})
        from pathlib import Path
        from rehabgp._outputs import output_transaction
        real, n = os.replace, [0]
        def slow(src, dst):
            n[0] += 1
            if n[0] == 3:
                print("moving", flush=True)
                time.sleep(60)
            real(src, dst)
        with output_transaction({str(out)!r}, True, {NAMES!r}) as staging:
            for name in {NAMES!r}:
                (staging / name).parent.mkdir(parents=True, exist_ok=True)
                (staging / name).write_text("new")
            os.replace = slow
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "moving"
    finally:
        proc.kill()  # kill -9 in the middle of the moves
        proc.wait()
    texts = {n: (out / n).read_text() for n in NAMES}
    assert set(texts.values()) == {"old", "new"}  # the mix the journal must repair
    with output_transaction(out, True, ["other.txt"], scope=["other.txt"]) as staging:
        (staging / "other.txt").write_text("x")
    assert {n: (out / n).read_text() for n in NAMES} == dict.fromkeys(NAMES, "new")
    assert (out / "user.txt").read_text() == "mine"
    assert set(read_manifest(out)["files"]) == {*NAMES, "other.txt"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


# --- siblings of --out that only look like rehabgp's -----------------------------------------

def test_a_users_siblings_named_like_rehabgps_are_kept(tmp_path, capsys):
    out = tmp_path / "o"
    folder = tmp_path / ".o.tmp-abcd1234"  # rehabgp's pattern, but no mark inside
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    assert main(["simulate", *FAST, "--out", str(out)]) == 0
    assert (folder / "notes.txt").read_text() == "mine"
    lock = tmp_path / ".p.lock"
    lock.write_text("my lock file\n")
    assert main(["simulate", *FAST, "--out", str(tmp_path / "p")]) == 2
    assert "was not written by rehabgp" in capsys.readouterr().err
    assert lock.read_text() == "my lock file\n"


# --- 7. npz members are checked by their uncompressed size whatever their name ----------------

@pytest.mark.parametrize("name", ["payload", "payload.npy", "payload.txt"])
def test_npz_members_are_bounded_whatever_their_name(tmp_path, name):
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        with zf.open("header.npy", "w") as fh:
            np.lib.format.write_array(fh, np.array("{}"))
        with zf.open(name, "w", force_zip64=True) as fh:
            chunk = bytes(1 << 20)
            for _ in range(64):  # 64 MiB of zeros, about 64 kB compressed
                fh.write(chunk)
    started = time.perf_counter()
    with pytest.raises(FormatError, match=name.replace(".", r"\.")):
        check_npz_members(path, max_bytes=2**20)
    assert time.perf_counter() - started < 1.0  # refused from the headers, nothing inflated


# --- 3. a finished sweep's table is replaced only with --force ---------------------------------

SWEEP = """
[sweep]
name = "{name}"
[grid]
noise_qd = [0.0]
[base.experiment]
tasks = ["identification"]
[base.simulation]
dt = 0.001
[base.identification]
T = 1.5
[base.gp]
n_restarts = 0
"""


@pytest.mark.slow
def test_another_sweep_does_not_replace_a_finished_sweeps_table(tmp_path, capsys):
    first, other = tmp_path / "a.toml", tmp_path / "b.toml"
    first.write_text(SWEEP.format(name="first"))
    other.write_text(SWEEP.format(name="other"))
    out = tmp_path / "o"
    assert main(["sweep", str(first), "--out", str(out), "--quiet"]) == 0
    before = {n: (out / n).read_bytes() for n in ("results.csv", "sweep.json")}
    assert main(["sweep", str(other), "--out", str(out), "--quiet"]) == 2
    assert "holds the results of another sweep" in capsys.readouterr().err
    assert {n: (out / n).read_bytes() for n in before} == before
    # the same sweep again resumes (nothing to run), and --force replaces the table
    assert main(["sweep", str(first), "--out", str(out), "--quiet"]) == 0
    assert main(["sweep", str(other), "--out", str(out), "--quiet", "--force"]) == 0
    assert json.loads((out / "sweep.json").read_text())["spec"]["sweep"]["name"] == "other"


# --- 4. huge designs are refused before they are built ----------------------------------------

@pytest.mark.parametrize("design", [
    "[sweep]\n[grid]\n" + "".join(f'"sensor.x{i}" = [{", ".join("0.0" for _ in range(10))}]\n'
                                 for i in range(9)),  # 10^9 runs
    '[sweep]\ndesign = "random"\nn_runs = 1000000000000\n[grid]\nnoise_qd = [0.0, 0.1]\n',
])
def test_a_huge_design_is_refused_at_once_even_with_yes(tmp_path, capsys, design):
    path = tmp_path / "huge.toml"
    path.write_text(design)
    started = time.perf_counter()
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--quiet", "--yes"]) == 2
    assert time.perf_counter() - started < 2.0  # counted, not built (it used to take minutes)
    assert "split it into several sweeps" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# --- 5. user code that exits is an error in the user's function, not a success --------------

RUN = """
[experiment]
name = "tiny"
tasks = ["identification"]
[dynamics]
name = "dyn.py:h"
[simulation]
dt = 1e-3
[identification]
T = 1.5
[gp]
n_restarts = 0
"""
EXITS = {
    "sys.exit": ("import sys\n", "sys.exit(0)", "called sys.exit(0)"),
    "os._exit": ("import os\n", "os._exit(0)", "called os._exit(0)"),
    "nan": ("", "return [float('nan'), 0.0]", "returned non-finite values [nan, 0.0]"),
}


@pytest.mark.parametrize("kind", sorted(EXITS))
def test_user_code_that_exits_or_returns_nan_mid_run_is_exit_3(tmp_path, capsys, kind):
    head, action, said = EXITS[kind]
    (tmp_path / "dyn.py").write_text(f"{head}def h(t, q, qd):\n    if t > 0.2:\n"
                                     f"        {action}\n    return [0.0, 0.0]\n")
    (tmp_path / "c.toml").write_text(RUN)
    code = main(["run", str(tmp_path / "c.toml"), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 3, err
    assert "error in your function dyn.py:h at t = 0.2" in err and said in err, err
    assert not (tmp_path / "o").exists()


def test_user_code_exiting_at_import_is_exit_3(tmp_path, capsys):
    (tmp_path / "dyn.py").write_text("import sys\nsys.exit(0)\n")
    (tmp_path / "c.toml").write_text(RUN)
    assert main(["run", str(tmp_path / "c.toml"), "--out", str(tmp_path / "o"), "--quiet"]) == 3
    assert "while importing" in capsys.readouterr().err


def test_a_sweep_run_whose_code_exits_is_recorded_failed_and_the_table_written(tmp_path):
    (tmp_path / "dyn.py").write_text(
        "import os\ndef h(t, q, qd):\n    if t > 0.2 and q[0] > -10:\n        os._exit(0)\n"
        "    return [0.0, 0.0]\n")
    sweep = SWEEP.format(name="exits") + '[base.dynamics]\nname = "dyn.py:h"\n'
    sweep = sweep.replace("noise_qd = [0.0]", "noise_qd = [0.0, 0.01]")
    (tmp_path / "s.toml").write_text(sweep)
    assert main(["sweep", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"),
                 "--quiet"]) == 0
    rows = (tmp_path / "o" / "results.csv").read_text().splitlines()
    assert len(rows) == 3 and all("called os._exit(0)" in r for r in rows[1:])


# --- 9. wrong units in a recording are refused, not identified silently ---------------------

@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A robot's log of 4 s at 1 kHz on a reference of 0.05 rad: 2.9 degrees, so that angles
    logged in degrees stay inside the 2 pi check of the joint limits."""
    import rehabgp as rg

    res = rg.simulate(4.0, 1e-3, dynamics="eq35", estimator=rg.FiniteTimeEstimator(),
                      controller=rg.FeedbackLinearization(
                          reference=rg.MultiSine(amplitude=[0.05, 0.05], omega=2.0)))
    path = tmp_path_factory.mktemp("rec") / "rad.csv"
    res.to_csv(path, columns=("t", "y_q1", "y_q2", "tau1", "tau2"))
    return path


IDENTIFY = """
[experiment]
name = "units"
[identification]
T = 4.0
[gp]
n_restarts = 0
[recording]
q1 = "y_q1"
q2 = "y_q2"
"""


def _scaled(src: Path, dst: Path, columns: tuple, factor: float) -> Path:
    lines = src.read_text().splitlines()
    head = lines[0].split(",")
    idx = [head.index(c) for c in columns]
    rows = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        for i in idx:
            cells[i] = repr(float(cells[i]) * factor)
        rows.append(",".join(cells))
    dst.write_text("\n".join(rows) + "\n")
    return dst


@pytest.mark.parametrize("columns, factor, said", [
    (("y_q1", "y_q2"), 180 / np.pi, "angles in degrees"),
    (("tau1", "tau2"), 1000.0, "is it in N mm?"),
])
def test_identify_refuses_a_recording_in_wrong_units(recording, tmp_path, capsys, columns,
                                                     factor, said):
    (tmp_path / "c.toml").write_text(IDENTIFY)
    bad = _scaled(recording, tmp_path / "bad.csv", columns, factor)
    code = main(["identify", str(bad), "--config", str(tmp_path / "c.toml"), "--out",
                 str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert said in err
    assert not (tmp_path / "o").exists()


def test_identify_accepts_the_same_recording_in_the_right_units(recording, tmp_path):
    (tmp_path / "c.toml").write_text(IDENTIFY)
    assert main(["identify", str(recording), "--config", str(tmp_path / "c.toml"), "--out",
                 str(tmp_path / "o"), "--quiet"]) == 0


# --- the compensator's boundary: finite inputs, and no compilation inside the control loop ----

@pytest.fixture(scope="module")
def compensator():
    import rehabgp as rg
    from rehabgp.gp import SparseUniversalKriging

    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (60, 3))
    Y = np.column_stack([np.sin(X[:, 0]), X[:, 1] * X[:, 2]])
    gp = SparseUniversalKriging(trend="linear", n_inducing=10, n_restarts=0,
                                random_state=0).fit(X, Y)
    return rg.Compensator(gp, ("t", "q1", "q2"), rg.RobotParams.default())


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_compensator_step_refuses_non_finite_inputs(compensator, bad):
    for t, q, qd in ((bad, [0.1, 0.2], [0.0, 0.0]), (0.5, [bad, 0.2], [0.0, 0.0]),
                     (0.5, [0.1, 0.2], [0.0, bad])):
        with pytest.raises(ValueError, match="must be finite"):
            compensator.step(t, np.array(q), np.array(qd))


def test_compensator_step_converts_ints_and_lists_without_compiling(compensator):
    from rehabgp.control.compensator import _packed_step

    tau, _ = compensator.step(1.0, np.array([0.25, -0.5]), np.array([1.0, 2.0]))
    want = tau.copy()
    compiled = len(_packed_step.signatures)
    started = time.perf_counter()
    for q, qd in (([0.25, -0.5], [1, 2]), (np.array([0.25, -0.5]), np.array([1, 2])),
                  ((0.25, -0.5), (1, 2)), (np.array([0.25, -0.5])[::1], np.arange(1, 3)),
                  (np.asfortranarray([[0.25, -0.5]])[0], np.array([1.0, 2.0], np.float32))):
        tau, _ = compensator.step(1, q, qd)
        np.testing.assert_array_equal(tau, want)  # the same float64 computation
    assert len(_packed_step.signatures) == compiled
    assert time.perf_counter() - started < 0.5  # compiling one would take seconds
    with pytest.raises(TypeError, match="q must be 2 numbers"):
        compensator.step(0.0, ["a", "b"], [0.0, 0.0])
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        compensator.step(0.0, [[0.1, 0.2]], [0.0, 0.0])


# --- checks before work: a GP file that declares a huge model is refused before it is built ---

def test_gp_load_refuses_a_huge_model_before_building_it(tmp_path):
    from rehabgp._io import save_container
    from rehabgp.gp import UniversalKriging

    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (30, 2))
    gp = UniversalKriging(trend="linear", n_restarts=0, random_state=0).fit(
        X, np.column_stack([np.sin(X[:, 0]), X[:, 1]]))
    path = gp.save(tmp_path / "gp.npz")
    meta, arrays, _ = UniversalKriging._read(path)
    n = 20_000  # 2 x 20000^2 x 8 B = 6 GiB of factorisation, from a file of about 100 kB
    arrays.update(X=np.zeros((n, 2)), Y=np.zeros((n, 2)))
    save_container(path, UniversalKriging._FORMAT, UniversalKriging._FORMAT_VERSION, meta,
                   arrays)
    assert path.stat().st_size < 2**20
    started = time.perf_counter()
    with pytest.raises(FormatError, match=r"needs 5.96 GiB .*shape \(20000, 2\)"):
        UniversalKriging.load(path)
    assert time.perf_counter() - started < 1.0


# --- byte-order marks ---------------------------------------------------------------------------

def test_a_byte_order_mark_is_accepted_in_toml_and_csv(tmp_path, recording):
    from rehabgp.experiments.config import read_toml
    from rehabgp.recordings import RecordingSpec, read_table

    path = tmp_path / "c.toml"
    path.write_bytes(b"\xef\xbb\xbf" + IDENTIFY.encode())
    assert read_toml(path)["experiment"]["name"] == "units"
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + recording.read_bytes())
    spec = RecordingSpec(q1="y_q1", q2="y_q2")
    np.testing.assert_array_equal(read_table(bom, spec).columns["t"],
                                  read_table(recording, spec).columns["t"])


# --- sweep semantics --------------------------------------------------------------------------

def test_a_symlinked_out_shares_the_lock_of_its_folder(tmp_path):
    from rehabgp._errors import OutputError

    real = tmp_path / "real"
    (tmp_path / "link").symlink_to(real, target_is_directory=True)
    real.mkdir()
    with output_transaction(real, True, ["a"]) as staging:
        (staging / "a").write_text("1")
        with pytest.raises(OutputError, match="in use by another rehabgp run"):
            with output_transaction(tmp_path / "link", True, ["a"]):
                pass
    assert (real / "a").read_text() == "1" and (tmp_path / "link").is_symlink()


def test_editing_the_users_code_changes_the_run_hash(tmp_path):
    from rehabgp.sweep import load_sweep, plan_sweep

    (tmp_path / "dyn.py").write_text("def h(t, q, qd):\n    return [0.0, 0.0]\n")
    path = tmp_path / "s.toml"
    path.write_text(SWEEP.format(name="code") + '[base.dynamics]\nname = "dyn.py:h"\n')
    before = plan_sweep(load_sweep(path), tmp_path / "o").runs[0].hash
    (tmp_path / "dyn.py").write_text("def h(t, q, qd):\n    return [0.1, 0.0]\n")
    assert plan_sweep(load_sweep(path), tmp_path / "o").runs[0].hash != before


@pytest.mark.parametrize("text", ["[]", '{"hash": "%s", "record_version": 1}', "{not json"])
def test_a_damaged_run_record_is_run_again_not_an_internal_error(tmp_path, text):
    from rehabgp.sweep import load_sweep, plan_sweep
    from rehabgp.sweep.core import _load_done

    path = tmp_path / "s.toml"
    path.write_text(SWEEP.format(name="damaged"))
    run = plan_sweep(load_sweep(path), tmp_path / "o").runs[0]
    (tmp_path / "o" / "runs").mkdir(parents=True)
    (tmp_path / "o" / "runs" / f"{run.hash}.json").write_text(text.replace("%s", run.hash))
    assert _load_done(tmp_path / "o", [run]) == {}


def test_missing_npz_members_are_named(tmp_path):
    from rehabgp._io import load_container, write_npz

    path = tmp_path / "x.npz"
    with open(path, "wb") as fh:
        write_npz(fh, {"header": np.array('{"format": "k", "format_version": 1}')})
    with pytest.raises(FormatError, match=r"member metadata\.npy is missing"):
        load_container(path, "k", 1)


def test_max_steps_reaches_simulate(tmp_path, monkeypatch):
    import rehabgp as rg

    seen = {}

    def fake(*args, **kwargs):
        seen.update(kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(rg, "simulate", fake)
    assert main(["simulate", *FAST, "--max-steps", "3e9", "--max-log-bytes", "1e6", "--out",
                 str(tmp_path / "o")]) == 130
    assert seen["max_steps"] == 3e9 and seen["max_log_bytes"] == 1e6


def test_identify_does_not_run_the_dynamics_code(recording, tmp_path):
    (tmp_path / "d.py").write_text("raise SystemExit('this code must not run')\n")
    (tmp_path / "c.toml").write_text(IDENTIFY + '[dynamics]\nname = "d.py:h"\n')
    assert main(["identify", str(recording), "--config", str(tmp_path / "c.toml"), "--out",
                 str(tmp_path / "o"), "--quiet"]) == 0


def test_ctrl_c_in_a_sweep_says_what_out_holds(tmp_path, monkeypatch, capsys):
    import rehabgp.sweep.core as core

    calls = []

    def fake(task):
        calls.append(task["index"])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return {"index": task["index"], "hash": task["hash"], "values": task["values"],
                "seed": 0, "status": "ok", "metrics": {}, "warnings": [], "wall_seconds": 0.0,
                "wall_per_sim_second": 0.0, "record_version": core.RECORD_VERSION}

    monkeypatch.setattr(core, "execute_run", fake)
    path = tmp_path / "s.toml"
    path.write_text(SWEEP.format(name="stop").replace("[0.0]", "[0.0, 0.01]"))
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 130
    err = capsys.readouterr().err
    assert "1 of 2 runs are done and kept" in err and "not changed" not in err
    assert len(list((tmp_path / "o" / "runs").iterdir())) == 1


def test_a_folder_or_fifo_is_named_for_what_it_is(tmp_path):
    from rehabgp._io import load_container

    os.mkfifo(tmp_path / "fifo.npz")
    (tmp_path / "dir.npz").mkdir()
    for name, said in (("fifo.npz", "not a regular file"), ("dir.npz", "is a folder"),
                       ("none.npz", "no such file")):
        with pytest.raises(FormatError, match=said):
            load_container(tmp_path / name, "k", 1)


def test_a_worker_writes_each_record_as_it_finishes(tmp_path, monkeypatch):
    import rehabgp.sweep.core as core

    def fake(task):
        if task["index"] == 1:
            raise KeyboardInterrupt  # Ctrl-C while the group's second run is in progress
        return {"index": task["index"], "hash": task["hash"]}

    monkeypatch.setattr(core, "execute_run", fake)
    tasks = [{"index": i, "hash": f"h{i}", "record_path": str(tmp_path / f"h{i}.json")}
             for i in range(2)]
    with pytest.raises(KeyboardInterrupt):
        core.execute_runs(tasks)
    assert json.loads((tmp_path / "h0.json").read_text()) == {"index": 0, "hash": "h0"}
    assert not (tmp_path / "h1.json").exists()
