"""Exception types shared by the library and the CLI's error contract (see ``rehabgp.cli``)."""

from __future__ import annotations

import os
from contextlib import contextmanager

__all__ = ["EnvironmentFailure", "Interrupted", "OutputError", "UserCodeError", "exit_description",
           "exits_raise"]


class UserCodeError(ValueError):
    """Code named by the user (``"file.py:function"``, ``"module:function"``) failed.

    Raised when importing it raises, or when the function raises or returns something unusable
    during a run; the message names the function and, where known, the simulated time. A
    ``ValueError`` for backwards compatibility; the CLI reports it with exit code 3.
    """

    def __init__(self, message: str, function: str | None = None,
                 time: float | None = None) -> None:
        super().__init__(message)
        self.function = function
        self.time = time

    def __reduce__(self):  # picklable with its attributes (it crosses worker processes)
        return type(self), (str(self), self.function, self.time)


class OutputError(ValueError):
    """An output folder cannot be used: not a folder, not writable, already holding a run
    (without ``force``), holding a file rehabgp did not write where an output goes, or locked
    by another run."""


class EnvironmentFailure(RuntimeError):
    """What the run depends on failed, not the input nor rehabgp: a worker process died
    (killed, out of memory), a Dask scheduler cannot be reached (exit code 3, named)."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM, with what it left in ``--out`` (the message; exit code 130).

    A plain ``KeyboardInterrupt`` means that ``--out`` was not changed.
    """


class _UserExit(SystemExit):
    """``os._exit(status)`` called by user code while :func:`exits_raise` is active."""


def _raising_exit(status=0):
    raise _UserExit(status)


@contextmanager
def exits_raise():
    """Within the block (user code running), ``os._exit`` raises ``SystemExit`` instead of
    ending the process on the spot, so that user code cannot end a run silently with exit
    code 0 and nothing written; ``sys.exit`` raises ``SystemExit`` anyway. The caller turns
    either into a :class:`UserCodeError`."""
    saved = os._exit
    os._exit = _raising_exit
    try:
        yield
    finally:
        os._exit = saved


def exit_description(exc: SystemExit) -> str:
    """``"called sys.exit(0)"`` or ``"called os._exit(1)"``: how user code tried to exit."""
    how = "os._exit" if isinstance(exc, _UserExit) else "sys.exit"
    return f"called {how}({exc.code!r})"
