"""Experiments of one plan on several processes (``ExperimentPlan.run(workers=N)``,
``rehabgp reproduce --workers N``): the same bytes as one after the other, failures reported as
in a serial run, the output folder untouched by a failed run."""

from __future__ import annotations

import hashlib
import json
import tomllib

import pytest

from rehabgp import SimulationDiverged
from rehabgp.cli import main
from rehabgp.experiments import validate_config
from rehabgp.experiments.preflight import check_experiment
from rehabgp.experiments.runner import ExperimentPlan

pytestmark = pytest.mark.slow

SMALL = """\
[experiment]
name = "{name}"
seed = {seed}
tasks = ["identification", "control"]
[simulation]
dt = 1e-3
control_dt = 1e-3
[sensor]
noise_qd = 0.001
[identification]
T = 4.0
[gp]
n_restarts = 0
[control]
T = 2.0
metric_start = 1.0
compensations = ["none", "gp"]
"""


def _plan(out, texts, base_dir=".") -> ExperimentPlan:
    plan = ExperimentPlan(out, force=True, scope=[name for name, _ in texts])
    for name, text in texts:
        cfg = validate_config(tomllib.loads(text), where=f"{name}.toml", base_dir=base_dir)
        plan.entries.append((name, cfg, check_experiment(cfg), name))
    return plan


def _digests(folder) -> dict:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != "timing.json"
            and not p.name.startswith(".")}


def test_workers_write_the_same_bytes_as_a_serial_run(tmp_path):
    texts = [(f"small{s}", SMALL.format(name=f"small{s}", seed=s)) for s in (1, 2, 3)]
    serial = _plan(tmp_path / "serial", texts).run(quiet=True, print_summary=False)
    parallel = _plan(tmp_path / "parallel", texts).run(quiet=True, print_summary=False,
                                                      workers=2)
    assert list(parallel) == list(serial) == ["small1", "small2", "small3"]  # plan's order
    assert parallel == serial
    # every process runs the same compiled code with the same BLAS thread limit on this
    # machine: the same bytes by construction, whatever the CPU
    digests = _digests(tmp_path / "serial")
    assert any(k.endswith("gp.npz") for k in digests) and len(digests) > 20
    assert _digests(tmp_path / "parallel") == digests


def test_a_failing_worker_is_reported_and_the_folder_keeps_the_earlier_run(tmp_path):
    out = tmp_path / "out"
    good = [("small1", SMALL.format(name="small1", seed=1))]
    _plan(out, good).run(quiet=True, print_summary=False)
    before = _digests(out)
    # unknown dynamics that grow without bound: the knee leaves its range of motion
    (tmp_path / "runaway.py").write_text(
        "import numba\nimport numpy as np\n\n\n@numba.njit\ndef h(t, q, qd):\n"
        "    return np.array([0.0, 50.0 * t * t])\n")
    bad = SMALL.format(name="bad", seed=1).replace(
        "[simulation]", '[dynamics]\nname = "runaway.py:h"\n[simulation]')
    plan = _plan(out, [*good, ("bad", bad)], base_dir=tmp_path)
    with pytest.raises(SimulationDiverged) as info:
        plan.run(quiet=True, print_summary=False, workers=2)
    assert info.value.time > 0 and info.value.state.shape == (4,)  # its attributes came along
    assert _digests(out) == before
    # no staging folder left; beside out only the failing entry's metrics up to the failure
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "out", "out.partial-metrics.json", "runaway.py"]
    partial = json.loads((tmp_path / "out.partial-metrics.json").read_text())
    assert partial["experiment"] == "bad" and partial["failure"]["time"] == info.value.time
    # a later failure never replaces a user's file of that name
    (tmp_path / "out.partial-metrics.json").write_text("mine\n")
    with pytest.raises(SimulationDiverged, match=r"out-2\.partial-metrics\.json"):
        plan.run(quiet=True, print_summary=False)
    assert (tmp_path / "out.partial-metrics.json").read_text() == "mine\n"


@pytest.mark.parametrize("value", ["0", "-2"])
def test_cli_refuses_a_bad_worker_count_in_one_line(tmp_path, capsys, value):
    assert main(["reproduce", "example1", "--out", str(tmp_path / "o"), "--workers",
                 value]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [f"rehabgp: error: --workers must be >= 1, got {value}"]
    assert not (tmp_path / "o").exists()


def test_cli_runs_a_reproduction_on_the_available_cores_by_default(tmp_path, monkeypatch):
    """The command line's default is one process per available core, at most one per
    configuration; --workers 1 runs serially (the library's default)."""
    import rehabgp._parallel as parallel

    seen = []

    def run(self, quiet=False, print_summary=True, workers=1):
        seen.append((len(self.entries), workers))
        return {}

    monkeypatch.setattr(ExperimentPlan, "run", run)
    monkeypatch.setattr(parallel, "available_cores", lambda: 8)
    out = str(tmp_path / "o")
    assert main(["reproduce", "generalization", "--out", out, "--quiet"]) == 0
    assert main(["reproduce", "example1", "--out", out, "--quiet"]) == 0
    assert main(["reproduce", "all", "--out", out, "--quiet", "--workers", "1"]) == 0
    monkeypatch.setattr(parallel, "available_cores", lambda: 2)
    assert main(["reproduce", "all", "--out", out, "--quiet"]) == 0
    assert seen == [(2, 2), (1, 1), (5, 1), (5, 2)]


def test_workers_take_the_longest_entries_first_and_report_in_the_plans_order(tmp_path,
                                                                           monkeypatch):
    """The entries go to the processes longest first (simulated steps), so that a long one is
    not started last; the results still come back by name in the plan's order."""
    import rehabgp.experiments.runner as runner

    texts = [(f"small{s}", SMALL.format(name=f"small{s}", seed=s).replace(
        "T = 2.0", f"T = {T}")) for s, T in ((1, 1.5), (2, 3.0), (3, 2.0))]
    submitted = []

    def fake_map(func, jobs, workers):
        submitted.extend(cfg["experiment"]["name"] for cfg, _, _ in jobs)
        for k in reversed(range(len(jobs))):  # finishing in another order still
            yield k, ({"experiment": jobs[k][0]["experiment"]["name"]}, {"wall_seconds": 0.0})

    monkeypatch.setattr(runner, "process_map", fake_map)
    monkeypatch.setattr(runner, "output_transaction", _no_transaction)
    results = _plan(tmp_path / "o", texts).run(quiet=True, print_summary=False, workers=2)
    assert submitted == ["small2", "small3", "small1"]
    assert list(results) == ["small1", "small2", "small3"]
    assert all(m["experiment"] == name for name, m in results.items())


class _no_transaction:
    """Stands for the output transaction: the fake workers above write nothing."""

    def __init__(self, out, *args):
        self.out = out

    def __enter__(self):
        return self.out

    def __exit__(self, *exc):
        return False
