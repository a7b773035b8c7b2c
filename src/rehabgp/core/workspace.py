"""Named structures the compiled loop runs on: a constant model and a mutable workspace.

As Pinocchio separates ``model`` from ``data``: :class:`LoopModel` holds what is fixed for a
run (steps, rates, the nominal and true robot, the sensor, the safety envelope) and
:class:`LoopData` everything the loop writes (state, measurement, the component states, the
log and the samples); :class:`LoopParams` bundles the components' parameters. All are
NamedTuples of scalars and arrays, which numba accepts and accesses by field name.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from rehabgp.core.layout import COUNTERS, LOG_SIZE, SAMPLE_SIZE

__all__ = ["STATE_FIELDS", "LoopData", "LoopModel", "LoopParams", "new_data"]


class LoopModel(NamedTuple):
    """Constant part of a run."""

    dt: float  #: integration step, s
    t0: float  #: start time, s
    nsub: int  #: integration steps per control tick
    log_every: int  #: log every this many ticks
    sample_every: int  #: ticks per integrate-and-dump window (0: no sampler)
    noisy: bool  #: whether noise rows are supplied per tick
    mv_nom: np.ndarray  #: packed nominal model (controller, estimator)
    mv_true: np.ndarray  #: packed true plant
    noise_std: np.ndarray  #: (4,) sensor noise std of q1, q2, qd1, qd2
    resolution: np.ndarray  #: (4,) quantisation steps
    q_min: np.ndarray  #: (2,) joint limits, rad
    q_max: np.ndarray
    qd_max: np.ndarray  #: (2,) speed limits, rad/s


class LoopParams(NamedTuple):
    """The components' parameters (each :meth:`~rehabgp.core.components.Component.params`),
    one bundle for the loop: constant during a run, swapped between chunks by ``replace``."""

    dynamics: Any
    estimator: Any
    compensation: Any
    controller: Any
    supervisor: Any
    faults: Any
    monitor: Any


class LoopData(NamedTuple):
    """Mutable workspace of a run."""

    x: np.ndarray  #: (4,) true state
    y: np.ndarray  #: (4,) measured state
    h: np.ndarray  #: (2,) the scenario's h at the tick
    h_true: np.ndarray  #: (2,) h_true of the last finished tick (the oracle's source)
    tau: np.ndarray  #: (2,) applied torque
    est_out: np.ndarray  #: (4,) estimator output [h_hat, aux]
    comp_out: np.ndarray  #: (4,) compensation [c, std]
    hx: np.ndarray  #: (4,) stage state handed to the dynamics kernel
    row: np.ndarray  #: (LOG_SIZE,) the tick's log row
    acc: np.ndarray  #: (SAMPLE_SIZE,) sums of the current sampling window
    count: np.ndarray  #: (1,) record of COUNTERS
    dyn_s: np.ndarray  #: component states
    est_s: np.ndarray
    comp_s: np.ndarray
    ctrl_s: np.ndarray
    sup_s: np.ndarray
    flt_s: np.ndarray
    mon_s: np.ndarray
    log: np.ndarray  #: (n_log, LOG_SIZE)
    samples: np.ndarray  #: (n_samples, SAMPLE_SIZE)


#: the LoopData field of each kind's carried state
STATE_FIELDS = {"dynamics": "dyn_s", "estimator": "est_s", "compensation": "comp_s",
                "controller": "ctrl_s", "supervisor": "sup_s", "faults": "flt_s",
                "monitor": "mon_s"}


def new_data(x0, states: dict, n_log: int, n_samples: int) -> LoopData:
    """A fresh workspace with the initial state and the components' initial states (kind ->
    state, see :data:`STATE_FIELDS`)."""
    return LoopData(
        x=np.array(x0, dtype=float), y=np.zeros(4), h=np.zeros(2), h_true=np.zeros(2),
        tau=np.zeros(2),
        est_out=np.zeros(4), comp_out=np.zeros(4), hx=np.zeros(4), row=np.zeros(LOG_SIZE),
        acc=np.zeros(SAMPLE_SIZE), count=np.zeros(1, dtype=COUNTERS),
        **{field: states[kind] for kind, field in STATE_FIELDS.items()},
        log=np.zeros((n_log, LOG_SIZE)), samples=np.zeros((n_samples, SAMPLE_SIZE)),
    )
