"""Parameter sweeps: many ordinary experiments from one TOML design, run on a chosen backend.

:func:`load_sweep` reads and validates a sweep file (schema in docs/tutorials/sweep.md, "Sweeps"),
:func:`plan_sweep` builds and checks every run before anything runs, and
:meth:`SweepPlan.run` executes the pending ones (serially, in local processes or on a Dask
cluster), writing one result file per run so that an interrupted sweep resumes, then the tidy
table ``results.csv`` (and ``results.parquet`` with pyarrow) and summary figures.
"""

from rehabgp.sweep.core import (
    BACKENDS,
    MAX_RUNS,
    SweepError,
    SweepPlan,
    execute_run,
    execute_runs,
    load_sweep,
    plan_sweep,
)

__all__ = ["BACKENDS", "MAX_RUNS", "SweepError", "SweepPlan", "execute_run", "execute_runs",
           "load_sweep",
           "plan_sweep"]
