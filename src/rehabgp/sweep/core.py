"""Sweep files, their runs, the execution backends and the result table."""

from __future__ import annotations

import copy
import csv
import hashlib
import itertools
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rehabgp._errors import EnvironmentFailure, Interrupted
from rehabgp._io import atomic_write
from rehabgp._outputs import _Lock, _write_manifest, check_output, read_manifest
from rehabgp._parallel import process_map
from rehabgp._version import __version__
from rehabgp.estimators import ESTIMATOR_TYPES
from rehabgp.estimators._common import observed_convergence_time
from rehabgp.experiments.config import (
    SWEEP_BACKENDS,
    ConfigError,
    ExperimentConfig,
    PatientsTable,
    SweepTable,
    load_config,
    read_toml,
    validate_config,
)
from rehabgp.robot import RobotParams

__all__ = ["BACKENDS", "MAX_RUNS", "SweepError", "SweepPlan", "execute_run", "load_sweep",
           "plan_sweep"]

#: a sweep of more runs than this needs ``--yes`` (``confirm=True``)
MAX_RUNS = 500
#: no sweep has more runs than this, even with ``--yes``: every run is built and checked (a
#: configuration of some kB and milliseconds each) before the first one starts, so 10^5 runs
#: already take minutes and hundreds of MB before any work; split a larger design
MAX_RUNS_HARD = 100_000

BACKENDS = SWEEP_BACKENDS

#: Winter's segment lengths as fractions of body height: thigh (hip to knee) and leg (knee to
#: ankle), D. A. Winter, *Biomechanics and Motor Control of Human Movement*, fig. 4.1
THIGH_OF_HEIGHT, LEG_OF_HEIGHT = 0.245, 0.246

#: bumped when the per-run record changes, so that older run files are not reused
RECORD_VERSION = 1

#: named axes of [grid] and where each goes in the experiment configuration
_AXES = {"estimator": ("estimator", "type"), "scenario": ("dynamics", "name"),
         "noise_qd": ("sensor", "noise_qd")}
_SECTIONS = ("sweep", "base", "grid", "patients")


class SweepError(ConfigError):
    """An invalid sweep file (exit code 2)."""


def _fail(where: str, message: str):
    raise SweepError(f"{where}: {message}")


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file: its ``[sweep]`` and ``[patients]`` tables
    (:class:`~rehabgp.experiments.config.SweepTable`, ``PatientsTable``), the experiment
    tables of ``[base]`` as written (each run's configuration is validated when it is built)
    and the axes of ``[grid]``."""

    where: str
    base_dir: Path
    sweep: SweepTable
    base: dict
    grid: dict
    patients: PatientsTable | None

    def to_dict(self) -> dict:
        return {"sweep": self.sweep.to_dict(), "base": self.base, "grid": self.grid,
                "patients": None if self.patients is None else self.patients.to_dict()}


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file; raises :class:`SweepError` naming the key."""
    path = Path(path)
    try:
        data = read_toml(path)
    except ConfigError as exc:
        raise SweepError(str(exc).replace("configuration file", "sweep file")) from None
    return validate_sweep(data, str(path), path.resolve().parent)


def validate_sweep(data: dict, where: str = "<sweep>", base_dir: str | Path = ".") -> SweepSpec:
    """Check a parsed sweep file (see docs/tutorials/sweep.md, "Sweeps")."""
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        _fail(where, f"unknown section(s) {unknown}; allowed: {', '.join(_SECTIONS)}")
    try:
        sweep = SweepTable.parse(where, data.get("sweep"))
        patients = None if data.get("patients") is None else PatientsTable.parse(
            where, data["patients"])
    except ConfigError as exc:
        raise SweepError(str(exc)) from None
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        _fail(where, "[grid] must be a table")
    for axis, values in grid.items():
        if not isinstance(values, list) or not values:
            _fail(where, f"[grid] {axis} must be a non-empty list of values, got {values!r}")
        if axis not in _AXES and "." not in axis:
            _fail(where, f"[grid] unknown axis {axis!r}; allowed: {', '.join(_AXES)} or a "
                         f"configuration key 'section.key'")
    bad = [v for v in grid.get("estimator", []) if v not in ESTIMATOR_TYPES]
    if bad:
        _fail(where, f"[grid] estimator: unknown {bad}; known: {', '.join(ESTIMATOR_TYPES)}")
    base = data.get("base", {})
    if not isinstance(base, dict):
        _fail(where, "[base] must be a table of experiment sections")
    return SweepSpec(where, Path(base_dir), sweep, base, grid, patients)


def _patients(spec: SweepSpec) -> list[dict]:
    """Seeded draws of body mass and height, uniform in the ranges; segment lengths from
    Winter's fractions of height."""
    p = spec.patients
    rng = np.random.default_rng(np.random.SeedSequence([spec.sweep.seed, 0x9A71E]))
    out = []
    for _ in range(p.count):
        mass = float(rng.uniform(*p.body_mass))
        height = float(rng.uniform(*p.height))
        params = RobotParams.from_anthropometry(mass, THIGH_OF_HEIGHT * height,
                                                LEG_OF_HEIGHT * height)
        out.append({"body_mass": round(mass, 3), "height": round(height, 4),
                    "params": params.to_dict()})
    return out


def _axes(spec: SweepSpec) -> dict[str, list]:
    axes = dict(spec.grid)
    if spec.patients is not None:
        axes["patient"] = list(range(spec.patients.count))
    axes["replicate"] = list(range(spec.sweep.replicates))
    return axes


def _n_runs(spec: SweepSpec) -> int:
    """How many runs :func:`_designs` makes, counted without making them."""
    if spec.sweep.design == "random":
        return spec.sweep.n_runs
    return math.prod(len(v) for v in _axes(spec).values())


def _designs(spec: SweepSpec) -> list[dict]:
    axes = _axes(spec)
    names = list(axes)
    if spec.sweep.design == "grid":
        return [dict(zip(names, combo)) for combo in itertools.product(*axes.values())]
    points = []
    for i in range(spec.sweep.n_runs):
        rng = np.random.default_rng(np.random.SeedSequence([spec.sweep.seed, i, 1]))
        points.append({n: axes[n][int(rng.integers(len(axes[n])))] for n in names})
    return points


def run_seed(sweep_seed: int, index: int) -> int:
    """Seed of run ``index``: derived from the sweep's seed and the index only."""
    return int(np.random.SeedSequence([sweep_seed, index]).generate_state(1)[0])


def _set(data: dict, dotted: str, value) -> None:
    *path, key = dotted.split(".")
    node = data
    for part in path:
        node = node.setdefault(part, {})
    node[key] = value


def _code_digest(cfg: ExperimentConfig) -> str | None:
    """SHA-256 of the file of ``[dynamics] name = "file.py:function"`` (None for a named
    scenario or a module): an edited function must not reuse the results of the old one."""
    name = cfg.dynamics.name
    if ":" not in name or not name.split(":")[0].endswith(".py"):
        return None
    path = Path(cfg.base_dir) / name.split(":")[0]
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _config_hash(cfg: ExperimentConfig) -> str:
    text = json.dumps({"record": RECORD_VERSION, "config": cfg.to_dict(),
                       "code": _code_digest(cfg)},
                      sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _sweep_hint(message: str) -> str:
    """A configuration's message with the fix a sweep offers (it has no code options)."""
    for option in ("--allow-code-outside-config (allow_outside=True)",
                   "--allow-import (allow_import=True)"):
        message = message.replace(
            f"running it needs {option}",
            "a sweep runs only code in its own folder tree: move the file there")
    return message


@dataclass
class Run:
    index: int
    values: dict
    cfg: ExperimentConfig
    hash: str


def _build_runs(spec: SweepSpec, limits: dict) -> list[Run]:
    from rehabgp.experiments.preflight import check_experiment

    base: dict = {}
    if spec.sweep.base:
        path = spec.base_dir / spec.sweep.base
        load_config(path)  # checked on its own, its errors naming it
        # its tables as written: the validated form holds defaults (None) that are not values
        base = read_toml(path)
    for section, values in spec.base.items():
        if not isinstance(values, dict):
            _fail(spec.where, f"[base.{section}] must be a table")
        base.setdefault(section, {}).update(copy.deepcopy(values))
    patients = _patients(spec) if spec.patients is not None else []
    runs = []
    for index, values in enumerate(_designs(spec)):
        data = copy.deepcopy(base)
        shown = dict(values)
        for axis, value in values.items():
            if axis in _AXES:
                _set(data, ".".join(_AXES[axis]), value)
            elif axis == "patient":
                _set(data, "robot.params", patients[value]["params"])
                shown.update(body_mass=patients[value]["body_mass"],
                             height=patients[value]["height"])
            elif axis != "replicate":
                _set(data, axis, value)
        _set(data, "experiment.seed", run_seed(spec.sweep.seed, index))
        _set(data, "experiment.name", f"{spec.sweep.name}-{index}")
        where = f"{spec.where} run {index} ({', '.join(f'{k}={v}' for k, v in values.items())})"
        try:
            cfg = validate_config(data, where=where, base_dir=spec.base_dir)
            check_experiment(cfg, **limits)
        except ConfigError as exc:
            raise SweepError(_sweep_hint(str(exc))) from None
        runs.append(Run(index, shown, cfg, _config_hash(cfg)))
    return runs


# --- one run ------------------------------------------------------------------------------

def _finite(x) -> float:
    x = float(x)
    return x if math.isfinite(x) else math.nan


def execute_run(task: dict) -> dict:
    """Run one experiment of a sweep (any backend's worker calls this); returns its record.

    ``task`` holds ``index``, ``hash``, ``values`` and ``cfg`` (an
    :class:`~rehabgp.experiments.config.ExperimentConfig`).
    BLAS runs on one thread, so that a run gives the same numbers in every backend.
    """
    from threadpoolctl import threadpool_limits

    from rehabgp.experiments.pipeline import run_control, run_identification
    from rehabgp.experiments.preflight import check_experiment
    from rehabgp.sim import SimulationDiverged

    cfg = task["cfg"]
    record = {"index": task["index"], "hash": task["hash"], "values": task["values"],
              "seed": cfg.experiment.seed, "status": "ok", "metrics": {},
              "warnings": [], "record_version": RECORD_VERSION}
    started = time.perf_counter()
    simulated = 0.0
    with threadpool_limits(1), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            setup = check_experiment(cfg)
            m = record["metrics"]
            gp = None
            if cfg.has("identification"):
                ident = run_identification(cfg, setup)
                gp = ident.gp
                simulated += cfg.identification.T
                e, outs = ident.metrics["estimator"], ident.metrics["identification"]["outputs"]
                diag = setup.estimator.diagnose(ident.result, warn=False)
                for j in range(2):
                    m[f"sample_rmse_{j + 1}"] = e["sample_rmse"][j]
                    m[f"chatter_rms_{j + 1}"] = e["raw_chatter_rms"][j]
                    m[f"nrmse_{j + 1}"] = outs[j]["nrmse"]
                m["convergence_bound"] = _finite(e["convergence_time_bound"])
                m["convergence_observed"] = _finite(observed_convergence_time(ident.result))
                m["condition_ok"] = bool(diag.get("satisfied", True))
                m["n_samples"] = e["n_samples"]
            if cfg.has("control"):
                control = run_control(cfg, gp, setup).metrics["control"]
                simulated += cfg.control.T * len(cfg.control.compensations)
                for comp in cfg.control.compensations:
                    for j in range(2):
                        m[f"rms_error_{comp}_{j + 1}"] = control["rms_error"][comp][j]
                        m[f"torque_roughness_{comp}_{j + 1}"] = \
                            control["torque_roughness"][comp][j]
        except SimulationDiverged as exc:
            record["status"] = f"diverged: {exc}"
        except (ValueError, ArithmeticError) as exc:
            record["status"] = f"failed: {type(exc).__name__}: {exc}"
    wall = time.perf_counter() - started
    record["warnings"] = sorted({w.category.__name__ for w in caught})
    record["wall_seconds"] = wall
    record["wall_per_sim_second"] = wall / simulated if simulated else math.nan
    return record


# --- backends -------------------------------------------------------------------------------

def _loop_key(task: dict) -> str:
    """Runs with the same key use the same compiled loops (estimator and dynamics kinds), so
    one worker loading them once serves them all."""
    cfg = task["cfg"]
    return json.dumps([cfg.estimator.type, cfg.dynamics.name, cfg.plant.type,
                       cfg.experiment.tasks, cfg.control.compensations])


def _groups(tasks: list[dict]) -> list[list[dict]]:
    """The tasks grouped by :func:`_loop_key`, in order of first appearance: a parallel
    backend sends each group to one worker, since loading a compiled loop into a fresh process
    costs several runs' time."""
    groups: dict[str, list] = {}
    for task in tasks:
        groups.setdefault(_loop_key(task), []).append(task)
    return list(groups.values())


def execute_runs(tasks: list[dict]) -> list[dict]:
    """:func:`execute_run` on each task of a group, in one worker.

    A task with a ``record_path`` has its record written there as soon as it finishes (the
    group returns only when all have), so that Ctrl-C or a killed worker loses only the runs
    in progress; the sweep adopts such records when it resumes.
    """
    records = []
    for task in tasks:
        record = execute_run(task)
        if task.get("record_path"):
            text = json.dumps(record, default=str)
            atomic_write(task["record_path"], lambda tmp, text=text: tmp.write_text(text + "\n"))
        records.append(record)
    return records


def _serial(tasks, workers, scheduler):
    for task in tasks:
        yield execute_run(task)


def _processes(tasks, workers, scheduler):
    for _, records in process_map(execute_runs, _groups(tasks), workers):
        yield from records


def _dask(tasks, workers, scheduler):
    try:
        from distributed import Client, KilledWorker
        from distributed import as_completed as dask_completed
    except ImportError:
        raise SweepError("the dask backend needs dask.distributed "
                         "(pip install 'rehabgp[dask]')") from None
    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        futures = client.map(execute_runs, _groups(tasks), pure=False)
        try:
            for fut in dask_completed(futures):
                try:
                    records = fut.result()
                except KilledWorker as exc:
                    raise EnvironmentFailure(f"a Dask worker died while running a group of "
                                             f"runs (killed, or out of memory): {exc}") from None
                yield from records
        except BaseException:
            client.cancel(futures)
            raise
    finally:
        if client is not scheduler:
            client.close()


#: how long :func:`plan_sweep` waits for a Dask scheduler to answer, s
CONNECT_TIMEOUT = 10.0


def _connect(scheduler):
    """A ``distributed.Client`` of ``scheduler`` (an address, or a Client kept as it is).

    Raises :class:`SweepError` for a malformed address and
    :class:`~rehabgp._errors.EnvironmentFailure` for a scheduler that does not answer.
    """
    from distributed import Client
    from distributed.comm import parse_address

    if isinstance(scheduler, Client):
        return scheduler
    try:
        parse_address(str(scheduler))
        _, rest = str(scheduler).split("://", 1) if "://" in str(scheduler) else ("", scheduler)
        if ":" not in rest:
            raise ValueError("missing port number")
    except ValueError as exc:
        raise SweepError(f"--scheduler / [sweep] scheduler {scheduler!r} is not a scheduler "
                         f"address ({exc}); expected tcp://HOST:PORT") from None
    try:
        return Client(scheduler, timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError) as exc:
        raise EnvironmentFailure(f"the Dask scheduler at {scheduler} does not answer within "
                                 f"{CONNECT_TIMEOUT:g} s ({exc}); is it running and "
                                 f"reachable?") from None


_BACKEND_FUNCS = {"serial": _serial, "processes": _processes, "dask": _dask}


# --- the plan -------------------------------------------------------------------------------

RUNS_DIR = "runs"


@dataclass
class SweepPlan:
    """Every run of a sweep, checked, and where the results go (nothing has run)."""

    spec: SweepSpec
    out: Path
    runs: list = field(default_factory=list)
    done: dict = field(default_factory=dict)
    backend: str = "serial"
    workers: int = 1
    scheduler: object = None
    #: whether :attr:`scheduler` is a client :func:`plan_sweep` opened (closed after the run)
    owns_client: bool = False

    @property
    def pending(self) -> list:
        return [r for r in self.runs if r.hash not in self.done]

    def run(self, quiet: bool = False) -> list[dict]:
        """Run the pending runs, write each run's record as it finishes, then the table and
        the figures; returns the records in run order."""
        out = self.out
        out.mkdir(parents=True, exist_ok=True)
        lock = _Lock(out.parent / f".{out.name}.lock", out)
        lock.acquire()
        try:
            written = set(read_manifest(out)["files"])
            self._write(out / "sweep.json", json.dumps(
                {"written_by": f"rehabgp {__version__}", "spec": self.spec.to_dict(),
                 "runs": [{"index": r.index, "hash": r.hash, "values": r.values}
                          for r in self.runs]}, indent=1, default=str), written)
            (out / RUNS_DIR).mkdir(exist_ok=True)
            # records found in runs/ (some written by a worker of an interrupted sweep) are ours
            written |= {f"{RUNS_DIR}/{h}.json" for h in self.done}
            # a local worker writes its records itself (its group returns only when all are
            # done); a Dask worker may be on another machine, whose disk is not ours
            path = out / RUNS_DIR if self.backend == "processes" else None
            tasks = [{"index": r.index, "hash": r.hash, "values": r.values, "cfg": r.cfg,
                      "record_path": None if path is None else str(path / f"{r.hash}.json")}
                     for r in self.pending]
            if not quiet:
                print(f"sweep {self.spec.sweep.name}: {len(self.runs)} runs, "
                      f"{len(self.runs) - len(tasks)} already done, {len(tasks)} to run on "
                      f"{self.backend}", file=sys.stderr, flush=True)
            func = _BACKEND_FUNCS[self.backend]
            finished = 0
            try:
                for finished, record in enumerate(func(tasks, self.workers, self.scheduler),
                                                  1):
                    self.done[record["hash"]] = record
                    self._write(out / RUNS_DIR / f"{record['hash']}.json",
                                json.dumps(record, default=str), written)
                    if not quiet:
                        print(f"  [{finished}/{len(tasks)}] run {record['index']} "
                              f"{record['status']} ({record['wall_seconds']:.1f} s)",
                              file=sys.stderr, flush=True)
            except KeyboardInterrupt:
                # unlike a run's, a sweep's folder is written as it goes: say what it holds
                raise Interrupted(
                    f"{len(self.runs) - len(tasks) + finished} of {len(self.runs)} runs are "
                    f"done and kept in {out / RUNS_DIR}; the table was not written; rerun the "
                    f"same command to resume") from None
            records = [self.done[r.hash] for r in self.runs]
            rows = table_rows(records)
            self._write(out / "results.csv", _csv_text(rows), written)
            if _write_parquet(rows, out / "results.parquet"):
                written.add("results.parquet")
                _write_manifest(out, sorted(written), [RUNS_DIR, "figures"])
            for name in summary_figures(rows, out / "figures"):
                written.add(f"figures/{name}")
            _write_manifest(out, sorted(written), [RUNS_DIR, "figures"])
        finally:
            lock.release()
            if self.owns_client:
                self.scheduler.close()
        return records

    def _write(self, path: Path, text: str, written: set) -> None:
        atomic_write(path, lambda tmp: tmp.write_text(text + "\n"))
        written.add(str(path.relative_to(self.out)))
        _write_manifest(self.out, sorted(written), [RUNS_DIR, "figures"])


def _same_sweep(out: Path, spec: SweepSpec) -> bool:
    """Whether ``out/sweep.json`` was written for the sweep ``spec``."""
    try:
        stored = json.loads((out / "sweep.json").read_text())["spec"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return stored == json.loads(json.dumps(spec.to_dict(), default=str))


#: the fields of a run's record that the table reads
_RECORD_FIELDS = {"status", "seed", "metrics", "warnings", "wall_seconds", "wall_per_sim_second"}


def _load_done(out: Path, runs: list) -> dict:
    done = {}
    for r in runs:
        path = out / RUNS_DIR / f"{r.hash}.json"
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        # a damaged record (another JSON value, missing fields) is run again
        if isinstance(record, dict) and record.get("hash") == r.hash \
                and record.get("record_version") == RECORD_VERSION \
                and _RECORD_FIELDS <= set(record) and isinstance(record["metrics"], dict):
            record["index"], record["values"] = r.index, r.values
            done[r.hash] = record
    return done


def plan_sweep(spec: SweepSpec, out: str | Path, *, force: bool = False, confirm: bool = False,
               workers: int | None = None, scheduler=None, max_steps: float | None = None,
               max_log_bytes: float | None = None) -> SweepPlan:
    """Build and check every run of ``spec`` and the output folder; nothing runs or is written.

    The backend is ``spec``'s ``[sweep] backend`` unless ``scheduler`` (a Dask address or
    ``distributed.Client``: the dask backend) or ``workers > 1`` (local processes) is given.
    A folder holding an earlier run of a sweep is resumed: runs whose result file (named by
    the run's configuration hash) is there are not run again.
    """
    # the real path: the lock of a symlinked --out is the lock of the folder it leads to
    out = Path(os.path.realpath(out))
    limits = {"max_steps": max_steps, "max_log_bytes": max_log_bytes}
    n = _n_runs(spec)  # counted before anything is built
    if n == 0:
        _fail(spec.where, "the design has no runs")
    if n > MAX_RUNS_HARD:
        _fail(spec.where, f"the design has {n:.4g} runs, more than rehabgp runs in one sweep "
                          f"({MAX_RUNS_HARD}); split it into several sweeps")
    if n > MAX_RUNS and not confirm:
        _fail(spec.where, f"the design has {n} runs, more than {MAX_RUNS}; pass --yes to run "
                          f"them all")
    runs = _build_runs(spec, limits)
    manifest = read_manifest(out) if out.is_dir() else {"files": []}
    # only the same sweep resumes: another one's table needs --force to be replaced
    resuming = "sweep.json" in manifest["files"] and _same_sweep(out, spec)
    planned = ["sweep.json", "results.csv", *(f"{RUNS_DIR}/{r.hash}.json" for r in runs)]
    if not resuming:
        if "sweep.json" in manifest["files"] and not force:
            raise SweepError(f"--out {out} holds the results of another sweep (its sweep.json "
                             f"differs from {spec.where}); pass --force to replace its table, "
                             f"or choose another --out")
        check_output(out, force, planned)
    elif not (out / RUNS_DIR).is_dir() and os.path.lexists(out / RUNS_DIR):
        raise SweepError(f"--out {out}: {out / RUNS_DIR} is not a folder")
    backend = spec.sweep.backend
    workers = spec.sweep.workers if workers is None else workers
    if scheduler is None and spec.sweep.scheduler:
        scheduler = spec.sweep.scheduler
    if scheduler is not None:
        backend = "dask"
    elif workers > 1 and backend == "serial":
        backend = "processes"
    if backend == "dask" and scheduler is None:
        _fail(spec.where, "[sweep] backend = 'dask' needs a scheduler address ([sweep] "
                          "scheduler or --scheduler)")
    if backend == "dask":
        import importlib.util

        if importlib.util.find_spec("distributed") is None:
            raise SweepError("the dask backend needs dask.distributed "
                             "(pip install 'rehabgp[dask]')")
        given = scheduler
        scheduler = _connect(scheduler)  # before anything is written
        owns_client = scheduler is not given
    # a run's record is reused whichever sweep wrote it: its name is its configuration's hash
    done = _load_done(out, runs) if "sweep.json" in manifest["files"] else {}
    return SweepPlan(spec, out, runs, done, backend, workers, scheduler,
                     backend == "dask" and owns_client)


# --- table and figures ---------------------------------------------------------------------

def table_rows(records: list[dict]) -> list[dict]:
    """One flat row per run: index, hash, status, seed, the swept values, the metrics, the
    warning classes and the wall times."""
    rows = []
    for rec in sorted(records, key=lambda r: r["index"]):
        row = {"index": rec["index"], "hash": rec["hash"], "status": rec["status"],
               "seed": rec["seed"], **rec["values"], **rec["metrics"],
               "warnings": ";".join(rec["warnings"]), "wall_seconds": rec["wall_seconds"],
               "wall_per_sim_second": rec["wall_per_sim_second"]}
        rows.append(row)
    return rows


def _columns(rows: list[dict]) -> list[str]:
    cols: list[str] = []
    for row in rows:
        cols += [c for c in row if c not in cols]
    return cols


def _csv_text(rows: list[dict]) -> str:
    import io

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=_columns(rows), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    return buf.getvalue().rstrip("\n")


def _write_parquet(rows: list[dict], path: Path) -> bool:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    cols = _columns(rows)

    def cell(v):  # a list or table (a swept value such as q0) as its JSON text
        return json.dumps(v, default=str) if isinstance(v, list | tuple | dict) else v

    table = pa.table({c: [cell(r.get(c)) for r in rows] for c in cols})
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))
    return True


#: metrics of the summary figures (mean over the joints, replicates and patients)
FIGURE_METRICS = {"sample_rmse": "sample RMSE [rad/s^2]", "nrmse": "GP test NRMSE"}


def summary_figures(rows: list[dict], folder: Path) -> list[str]:
    """One figure per metric of :data:`FIGURE_METRICS` against ``noise_qd``, one panel per
    scenario, one line per estimator; none when the sweep has no such axes."""
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok or not all(k in ok[0] for k in ("estimator", "scenario", "noise_qd")):
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    scenarios = sorted({r["scenario"] for r in ok})
    estimators = sorted({r["estimator"] for r in ok})
    names = []
    for metric, label in FIGURE_METRICS.items():
        if f"{metric}_1" not in ok[0]:
            continue
        fig, axes = plt.subplots(1, len(scenarios), figsize=(4 * len(scenarios), 3.2),
                                 squeeze=False)
        for ax, scen in zip(axes[0], scenarios):
            for est in estimators:
                sel = [r for r in ok if r["scenario"] == scen and r["estimator"] == est]
                noise = sorted({r["noise_qd"] for r in sel})
                vals = [np.mean([0.5 * (r[f"{metric}_1"] + r[f"{metric}_2"])
                                 for r in sel if r["noise_qd"] == n]) for n in noise]
                ax.plot(noise, vals, "o-", label=est)
            ax.set_yscale("log")
            ax.set_title(scen)
            ax.set_xlabel("noise_qd [rad/s]")
        axes[0][0].set_ylabel(label)
        axes[0][-1].legend(fontsize=7)
        fig.tight_layout()
        name = f"{metric}_vs_noise.png"
        atomic_write(folder / name, lambda tmp, fig=fig: fig.savefig(tmp, format="png",
                                                                       dpi=100))
        plt.close(fig)
        names.append(name)
    return names


def markdown_table(rows: list[dict]) -> str:
    """The comparison of docs/tutorials/sweep.md: sample RMSE (mean of the joints) and GP
    NRMSE per estimator, scenario and noise level, averaged over replicates and patients."""
    ok = [r for r in rows if r["status"] == "ok"]
    noise = sorted({r["noise_qd"] for r in ok})
    scen = sorted({r["scenario"] for r in ok})
    head = "| estimator | " + " | ".join(f"{s}, noise {n:g}" for s in scen for n in noise) + " |"
    lines = [head, "|" + " --- |" * (1 + len(scen) * len(noise))]
    for est in ESTIMATOR_TYPES:
        cells = []
        for s in scen:
            for n in noise:
                sel = [r for r in ok if (r["estimator"], r["scenario"], r["noise_qd"]) ==
                       (est, s, n)]
                if not sel:
                    cells.append("")
                    continue
                rm = np.mean([0.5 * (r["sample_rmse_1"] + r["sample_rmse_2"]) for r in sel])
                nr = np.mean([0.5 * (r["nrmse_1"] + r["nrmse_2"]) for r in sel])
                cells.append(f"{rm:.3g} / {100 * nr:.1f} %")
        if any(cells):
            lines.append(f"| {est} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
