"""Independent pieces of work on local processes (the sweep's "processes" backend and
``reproduce``'s experiments)."""

from __future__ import annotations

import multiprocessing
import os
import pickle
import warnings
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from rehabgp._errors import EnvironmentFailure

__all__ = ["available_cores", "process_map"]


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return max(1, os.cpu_count() or 1)


def _showwarning():
    """This process's ``warnings.showwarning`` if a worker can receive it (a module-level
    function, as the CLI's one-line format is), else None (the default display)."""
    try:
        pickle.dumps(warnings.showwarning)
    except Exception:
        return None
    return warnings.showwarning


def _show_warnings_with(showwarning) -> None:
    # a worker shows its warnings as the calling process does (the CLI: one line each)
    if showwarning is not None:
        warnings.showwarning = showwarning


def process_map(func: Callable, items: Iterable, workers: int) -> Iterator[tuple[int, object]]:
    """Yield ``(i, func(items[i]))`` in the order the calls finish, computed on ``workers``
    fresh ("spawn") processes.

    ``func`` must be importable by name and ``items`` and results picklable. Spawned, not
    forked: a worker starts from a clean interpreter (no copied locks or threads) on every
    platform, and loads the compiled code from numba's disk cache. An exception in a call is
    re-raised here; a worker shows warnings with the caller's ``warnings.showwarning`` where
    that can be sent to it. On any exception (Ctrl-C, SIGTERM included) the workers are
    terminated at once and the pending calls are cancelled.
    """
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_show_warnings_with, initargs=(_showwarning(),))
    futures = {pool.submit(func, item): i for i, item in enumerate(items)}
    pending = set(futures)
    try:
        while pending:
            # a timed wait, so that Ctrl-C / SIGTERM reach the main thread promptly
            finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            for fut in finished:
                try:
                    result = fut.result()
                except BrokenProcessPool as exc:
                    raise EnvironmentFailure(
                        f"a worker process died while running item {futures[fut]} (killed by "
                        f"a signal, or by the system when out of memory): {exc}") from None
                yield futures[fut], result
    except BaseException:
        for proc in list((getattr(pool, "_processes", None) or {}).values()):
            proc.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
