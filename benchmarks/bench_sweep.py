"""Throughput of the sweep backends on the same 40 runs: serial, local processes and a Dask
LocalCluster (2 workers each, on the loopback interface).

The serial figure is measured after this process has loaded the compiled loops; the parallel
backends start from fresh workers, which load them during the timed part as in a real sweep (the
Dask cluster's own start-up is excluded and printed). The last line is
``serial_runs_per_s=... processes_runs_per_s=... dask_runs_per_s=...``.

    python benchmarks/bench_sweep.py
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from rehabgp.sweep import execute_run, load_sweep, plan_sweep
from rehabgp.sweep.core import _BACKEND_FUNCS

SWEEP = """
[sweep]
name = "bench"
seed = 1
replicates = 5

[grid]
estimator = ["ndob", "kalman"]
scenario = ["eq35", "eq36"]
noise_qd = [0.0, 0.01]

[base.experiment]
tasks = ["identification"]
[base.simulation]
dt = 0.001
[base.identification]
T = 4.0
log_every = 1
[base.gp]
n_restarts = 1
"""
WORKERS = 2


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(SWEEP)
        plan = plan_sweep(load_sweep(path), Path(tmp) / "out")
        tasks = [{"index": r.index, "hash": r.hash, "values": r.values, "cfg": r.cfg}
                 for r in plan.runs]
    assert len(tasks) == 40, len(tasks)
    execute_run(tasks[0])  # compile / load the loops in this process

    started = time.perf_counter()
    list(_BACKEND_FUNCS["serial"](tasks, 1, None))
    serial = len(tasks) / (time.perf_counter() - started)

    # both parallel backends start from fresh worker processes that load the compiled loops
    # from numba's cache during the timed part; the Dask cluster's own start-up is excluded
    # (printed), the process pool's (a fraction of a second) is included
    started = time.perf_counter()
    list(_BACKEND_FUNCS["processes"](tasks, WORKERS, None))
    processes = len(tasks) / (time.perf_counter() - started)

    from distributed import Client, LocalCluster

    started = time.perf_counter()
    with LocalCluster(n_workers=WORKERS, threads_per_worker=1, processes=True,
                      host="127.0.0.1", dashboard_address=None) as cluster, \
            Client(cluster) as client:
        print(f"dask: cluster start-up {time.perf_counter() - started:.1f} s")
        started = time.perf_counter()
        list(_BACKEND_FUNCS["dask"](tasks, WORKERS, client))
        dask = len(tasks) / (time.perf_counter() - started)
    print(f"dask / processes = {dask / processes:.2f}")
    print(f"serial_runs_per_s={serial:.2f} processes_runs_per_s={processes:.2f} "
          f"dask_runs_per_s={dask:.2f}")


if __name__ == "__main__":
    main()
