"""First run after an installation: ``rehabgp reproduce all`` with empty caches, then warm.

Runs ``rehabgp reproduce all --out D --force --quiet`` in a fresh process with empty
``REHABGP_CACHE_DIR`` and ``NUMBA_CACHE_DIR`` (temporary folders), so everything is compiled
(the cold run, what a new user waits for), then once more with the caches it filled (the warm
run). Prints wall and CPU seconds (the reproduction's processes, workers included) and the load
average before and after each, since the host's load changes wall times. Baselines, measured in
the same invocation: ``--serial`` repeats both with ``--workers 1``; ``--baseline-python PATH``
repeats both with another installation (for example a virtual environment of the main branch).

Usage: ``python benchmarks/bench_first_run.py [--serial] [--baseline-python PATH] [--keep DIR]``.
The last line is ``first_run_s=<cold wall> warm_run_s=<warm wall> loops_compiled=<n>`` of this
installation with the default workers.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CODE = "import sys; from rehabgp.cli import main; sys.exit(main())"


def _load() -> str:
    return "load " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def _run(python: str, env: dict, out: Path, extra: list[str]) -> tuple[float, float]:
    """Wall and CPU seconds of one reproduction (CPU of the process and its workers)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([python, "-c", CODE, "reproduce", "all", "--out", str(out), "--force",
                    "--quiet", *extra], env=env, check=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def measure(python: str, label: str, extra: list[str],
            keep: Path | None = None) -> tuple[float, float, int]:
    """Cold then warm reproduction with fresh caches; prints and returns (cold, warm, loops).

    The outputs go to ``keep/<label>`` when ``keep`` is given (to compare them), else they are
    deleted with the caches."""
    with tempfile.TemporaryDirectory(prefix="rehabgp-first-run-") as tmp:
        tmp = Path(tmp)
        env = {**os.environ, "REHABGP_CACHE_DIR": str(tmp / "rehabgp"),
               "NUMBA_CACHE_DIR": str(tmp / "numba")}
        out = tmp / "out" if keep is None else keep / label.replace(", ", "-").replace(" ", "_")
        results = []
        for run in ("cold", "warm"):
            start = _load()
            wall, cpu = _run(python, env, out, extra)
            print(f"{label:28s} {run}: {wall:6.1f} s wall, {cpu:6.1f} s CPU ({start} before, "
                  f"{_load()} after)", flush=True)
            results.append(wall)
        loops = len(list((tmp / "rehabgp" / "loops").glob("loop_*.py")))
        print(f"{label:28s} loops compiled: {loops}", flush=True)
    return results[0], results[1], loops


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--serial", action="store_true",
                    help="also measure with --workers 1 (baseline)")
    ap.add_argument("--baseline-python", metavar="PATH",
                    help="also measure the rehabgp installed for this interpreter (baseline)")
    ap.add_argument("--keep", metavar="DIR", type=Path,
                    help="keep each installation's outputs in DIR/<label> (to compare them)")
    args = ap.parse_args()
    print(f"cores: {len(os.sched_getaffinity(0))}")
    runs = [(sys.executable, "this installation", [])]
    if args.serial:
        runs.append((sys.executable, "this installation, serial", ["--workers", "1"]))
    if args.baseline_python:
        runs.append((args.baseline_python, "baseline", []))
        if args.serial:
            runs.append((args.baseline_python, "baseline, serial", ["--workers", "1"]))
    figures = [measure(python, label, extra, args.keep) for python, label, extra in runs]
    cold, warm, loops = figures[0]
    print(f"first_run_s={cold:.1f} warm_run_s={warm:.1f} loops_compiled={loops}")


if __name__ == "__main__":
    main()
