"""Benchmark of ``rehabgp identify`` on a 10-minute recording at 1 kHz (issue 14).

Target: ``rehabgp identify`` on a 10-minute 1 kHz recording finishes in at most 30 s with the
sparse GP (``[gp] method = "sparse"``). The recording is generated here from the simulator:
joint friction (``[dynamics] name = "friction"``) on the designed multi-sine of
``generalization_friction``, a 16-bit encoder with noise, the controller and estimator at
1 kHz; it is exported with ``SimulationResult.to_csv`` as a robot would log it (time,
measured angles, torque: no rates, so the differentiator runs), and identified by the CLI in
a fresh process (interpreter start, imports and the numba cache included).

Baseline, measured in the same run: the in-simulation pipeline on the same configuration
(``run_identification``: the 600 s simulation with the estimator in the loop at 10 kHz RK4
steps, the sampler and the same sparse GP fit), which is what ``rehabgp run`` does for the
identification.

Usage::

    python benchmarks/bench_identify.py            # 600 s recording (about 1 minute)
    python benchmarks/bench_identify.py --T 60     # a shorter one

The last line is ``identify_s=.. identify_cpu_s=.. target_s=30 baseline_in_simulation_s=..
csv_rows=.. nrmse_h1=.. nrmse_h2=..``: the faster of two runs' wall time, its CPU time (user +
system of the process; on a shared, loaded host the wall time is inflated by the other
processes, the CPU time is what the run itself costs), and the NRMSE of the recorded GP against
the true h on the in-simulation windows (which only a simulated recording allows).
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_S = 30.0
LOGGED = ("t", "y_q1", "y_q2", "tau1", "tau2")

TOML = """
[experiment]
name = "bench_identify"
seed = 0
[dynamics]
name = "friction"
[simulation]
dt = 1e-4
control_dt = 1e-3
[sensor]
noise_q = 1e-4
resolution_q = {res!r}
noise_qd = 1e-3
[estimator]
xi0 = [0.0, 0.0]
variant = "compensated"
nu = 20.0
boundary_layer = 0.05
[identification]
T = {T!r}
excitation = "designed"
sample_rate = 10.0
log_every = 1
[identification.envelope]
q_max = [0.3, 0.4]
qd_max = [1.5, 2.0]
omega_band = [1.0, 8.0]
n_tones = 6
period = 20.0
[gp]
method = "sparse"
n_inducing = 100
n_restarts = 0               # one optimiser start
[control]
compensations = ["none", "gp"]   # gp_online needs the exact GP (a rule of the schema)
"""


def make_recording(T: float, work: Path):
    """Simulate the benchmark's configuration for ``T`` s with the in-simulation pipeline and
    export its log as a robot's CSV into ``work``; returns ``(outcome, csv path, config path,
    seconds of the pipeline)``."""
    from rehabgp.experiments.identify import load_identify_config
    from rehabgp.experiments.pipeline import run_identification

    config = work / "identify.toml"
    config.write_text(TOML.format(res=2 * math.pi / 2**16, T=T)
                      + '[recording]\nq1 = "y_q1"\nq2 = "y_q2"\n')
    cfg, _ = load_identify_config(config)
    started = time.perf_counter()
    sim = run_identification(cfg)
    baseline = time.perf_counter() - started
    recording = work / "recording.csv"
    sim.result.to_csv(recording, columns=LOGGED)
    return sim, recording, config, baseline


def nrmse(sim, gp) -> np.ndarray:
    """RMS error of ``gp`` against the true h on the in-simulation windows, over h's range."""
    H = sim.samples.H
    return np.sqrt(np.mean((gp.predict(sim.samples.X) - H) ** 2, axis=0)) / np.ptp(H, axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--T", type=float, default=600.0, help="recording length in s")
    args = parser.parse_args()

    from rehabgp.gp import SparseUniversalKriging

    work = Path(tempfile.mkdtemp(prefix="bench_identify_"))
    started = time.perf_counter()
    sim, recording, config, baseline = make_recording(args.T, work)
    print(f"in-simulation pipeline ({args.T:g} s simulated, sparse GP on {len(sim.samples)} "
          f"windows): {baseline:.2f} s (GP fit {sim.timing['fit_seconds']:.2f} s)")
    print(f"export to CSV ({len(sim.result)} rows, {recording.stat().st_size / 1e6:.0f} MB): "
          f"{time.perf_counter() - started - baseline:.2f} s (not part of the target)")

    env = {**os.environ}
    command = [sys.executable, "-m", "rehabgp.cli", "identify", str(recording), "--config",
               str(config), "--quiet", "--force"]
    times, cpu = [], []
    for attempt in ("first", "second"):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        started = time.perf_counter()
        subprocess.run([*command, "--out", str(work / "out")], check=True, env=env)
        times.append(time.perf_counter() - started)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
        print(f"rehabgp identify, {attempt} run (fresh process): {times[-1]:.2f} s wall, "
              f"{cpu[-1]:.2f} s CPU, load average {os.getloadavg()[0]:.1f} on "
              f"{os.cpu_count()} cores")
    err = nrmse(sim, SparseUniversalKriging.load(work / "out" / "gp.npz"))
    best = min(times)
    verdict = "meets" if max(times) <= TARGET_S else "misses"
    print(f"{verdict} the {TARGET_S:g} s target (slowest run {max(times):.2f} s); "
          f"in-simulation baseline {baseline:.2f} s")
    print(f"identify_s={best:.2f} identify_cpu_s={min(cpu):.2f} target_s={TARGET_S:g} "
          f"baseline_in_simulation_s={baseline:.2f} "
          f"csv_rows={len(sim.result)} nrmse_h1={err[0]:.3f} nrmse_h2={err[1]:.3f}")


if __name__ == "__main__":
    main()
