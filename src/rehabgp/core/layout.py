"""Column layout of the simulation log and of the integrate-and-dump samples.

The names are the single definition; every index the loop or a reader uses is derived from them
here, so :class:`~rehabgp.sim.result.SimulationResult` can offer named accessors and no module
slices columns by number.
"""

from __future__ import annotations

import numpy as np

from rehabgp._deprecation import UNRELEASED, renamed_names, warn_deprecated

__all__ = ["COUNTERS", "LOG_COLUMNS", "SAMPLE_COLUMNS", "SAMPLE_FIRST", "SAMPLE_SOURCE",
           "ColumnNames"]

#: column names of 0.6 and before: the estimator's diagnostic output was named after the
#: finite-time estimator's psi whatever the estimator
RENAMED_COLUMNS = {"psi1": "aux1", "psi2": "aux2"}


class ColumnNames(tuple):
    """The names of the log's or the samples' columns; :meth:`index` and ``in`` still take
    the names of 0.6 (:data:`RENAMED_COLUMNS`), with a warning naming the new one."""

    def canonical(self, name):
        """``name``, or the new spelling of a renamed column (with a DeprecationWarning)."""
        if isinstance(name, str) and name in RENAMED_COLUMNS:
            warn_deprecated(f"the column name {name!r}", repr(RENAMED_COLUMNS[name]), UNRELEASED,
                            stacklevel=4)
            return RENAMED_COLUMNS[name]
        return name

    def index(self, name, *args):
        return super().index(self.canonical(name), *args)

    def __contains__(self, name):
        return super().__contains__(self.canonical(name))

#: one row per logged control tick, at the tick's time before the plant advances; ``h`` is the
#: scenario's unknown dynamics at the tick, ``h_true`` everything the controller's nominal model
#: lacks, ``qdd - p(x) - M(q)^-1 tau`` from the plant's own acceleration at the tick's start;
#: ``aux`` is the estimator's diagnostic output (the finite-time estimator's psi, a Kalman
#: filter's posterior std of h, ...)
LOG_COLUMNS = ColumnNames((
    "t", "q1", "q2", "qd1", "qd2", "y_q1", "y_q2", "y_qd1", "y_qd2", "tau1", "tau2",
    "tau_cmd1", "tau_cmd2", "h1", "h2", "h_hat1", "h_hat2", "aux1", "aux2", "flag",
    "fault", "alarm", "h_true1", "h_true2",
))
#: integrate-and-dump window averages; ``aux1``, ``aux2`` hold the estimator's diagnostic
#: output at the window's FIRST tick, not its mean (``SAMPLE_FIRST``): consecutive windows'
#: values of the FTE's psi give its change across a window
#: (``IntegrateAndDump(target="corrected")``)
SAMPLE_COLUMNS = ColumnNames(("t", "y_q1", "y_q2", "y_qd1", "y_qd2", "h_hat1", "h_hat2", "h1",
                              "h2", "aux1", "aux2", "h_true1", "h_true2"))


def _at(columns, first: str, n: int = 1):
    i = columns.index(first)
    return i if n == 1 else slice(i, i + n)


# log indices used by the compiled loop (ints and slices are compile-time constants there)
L_T = _at(LOG_COLUMNS, "t")
L_X = _at(LOG_COLUMNS, "q1")
L_Y = _at(LOG_COLUMNS, "y_q1")
L_TAU = _at(LOG_COLUMNS, "tau1")
L_TAU_CMD = _at(LOG_COLUMNS, "tau_cmd1")
L_H = _at(LOG_COLUMNS, "h1")
L_HHAT = _at(LOG_COLUMNS, "h_hat1")
L_AUX = _at(LOG_COLUMNS, "aux1")
L_FLAG = _at(LOG_COLUMNS, "flag")  # supervisor intervention code, 0 = none
# bit masks (rehabgp.faults) of the faults injected and the alarms raised, OR-ed over the
# ticks since the previous logged row
L_FAULT = _at(LOG_COLUMNS, "fault")
L_ALARM = _at(LOG_COLUMNS, "alarm")
L_HTRUE = _at(LOG_COLUMNS, "h_true1")
LOG_SIZE = len(LOG_COLUMNS)

#: log column averaged into each sample column, in order
SAMPLE_SOURCE = tuple(LOG_COLUMNS.index(c) for c in SAMPLE_COLUMNS)
SAMPLE_SIZE = len(SAMPLE_COLUMNS)
#: per sample column: True where the window's first value is kept instead of the mean
SAMPLE_FIRST = tuple(c in ("aux1", "aux2") for c in SAMPLE_COLUMNS)
SAMPLE_T = _at(SAMPLE_COLUMNS, "t")
SAMPLE_Y = _at(SAMPLE_COLUMNS, "y_q1", 4)
SAMPLE_HHAT = _at(SAMPLE_COLUMNS, "h_hat1", 2)
SAMPLE_H = _at(SAMPLE_COLUMNS, "h1", 2)
SAMPLE_AUX = _at(SAMPLE_COLUMNS, "aux1", 2)
SAMPLE_HTRUE = _at(SAMPLE_COLUMNS, "h_true1", 2)

#: counters of the loop workspace (a numpy record, fields by name in compiled code)
COUNTERS = np.dtype([
    ("tick", np.int64),  # control ticks done
    ("rec", np.int64),  # log rows written
    ("samp", np.int64),  # samples written
    ("acc_n", np.int64),  # ticks in the current sampling window
    ("sat", np.int64),  # ticks at which the supervisor intervened (flag != 0)
    ("fault", np.int64),  # OR of the fault masks since the last logged row
    ("alarm", np.int64),  # OR of the alarm masks since the last logged row
], align=True)

__getattr__ = renamed_names(__name__, UNRELEASED, SAMPLE_PSI="SAMPLE_AUX")
