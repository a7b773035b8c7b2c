"""Template of the offline estimator driver: an estimator's own kernels on recorded data.

Like :mod:`rehabgp.core.loop`, this module is a template: :func:`rehabgp.core.compose.compose_loop`
(called with ``template=`` this module) copies its source into a generated module per
estimator, binds the estimator's compiled ``output`` and ``update`` kernels to the names below,
and numba compiles and caches it. So the equations run offline are the very kernels of the
simulation loop, called in the same order at each tick: ``output`` on the measured state, then
``update`` with the torque of the tick over one period.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# --- component kernels: bound per estimator by rehabgp.core.compose ------------------------
est_output = None  # output(t, y, mv, p, s, out)
est_update = None  # update(t, y, tau, mv, p, s, out, dtc)

KERNEL_SLOTS = {("estimator", "output"): "est_output", ("estimator", "update"): "est_update"}


@njit(cache=True, error_model="numpy")
def run_estimator(t, y, tau, mv, p, s, dtc, out):  # pragma: no cover - compiled
    """Run the estimator over the ticks ``t`` (n,) with the measured states ``y`` (n, 4) and
    torques ``tau`` (n, 2); fills ``out`` (n, 4) with ``[h_hat1, h_hat2, aux1, aux2]`` of each
    tick. ``s`` is the estimator's state, advanced in place."""
    yk = np.empty(4)
    tk = np.empty(2)
    eo = np.empty(4)
    for k in range(t.shape[0]):
        for i in range(4):
            yk[i] = y[k, i]
        tk[0], tk[1] = tau[k, 0], tau[k, 1]
        est_output(t[k], yk, mv, p, s, eo)
        for i in range(4):
            out[k, i] = eo[i]
        est_update(t[k], yk, tk, mv, p, s, eo, dtc)
