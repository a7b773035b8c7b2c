"""Checks of a simulation's size and discretisation made before anything runs or is written.

Shared by ``rehabgp simulate`` and the experiment configurations; each check names the inputs
as the user wrote them (``names`` maps ``"T"``, ``"dt"``, ... to ``"--T"`` or ``"[identification]
T"``).
"""

from __future__ import annotations

import math
import warnings

from rehabgp._validation import check_real
from rehabgp.core.layout import LOG_SIZE

__all__ = ["MAX_LOG_BYTES", "MAX_STEPS", "check_budget", "check_estimator_step", "ticks"]

#: most integration steps (T / dt) one simulation may take: 2e9 is about half an hour of the
#: compiled loop at ~1e6 steps/s, and beyond it a typo (``--dt 1e-12``) is far likelier than intent
MAX_STEPS = 2_000_000_000

#: most memory the logs of one command may need: rows x LOG_COLUMNS x 8 B (4 GiB)
MAX_LOG_BYTES = 4 * 2**30

#: float64 columns of a simulation log
LOG_COLUMNS = LOG_SIZE


def _fmt(x: float) -> str:
    return "more than 1e308" if not math.isfinite(x) else f"{x:.3g}"


def ticks(T: float, dt: float, control_dt: float | None, names: dict) -> tuple[int, int]:
    """Check ``T``, ``dt``, ``control_dt`` and return ``(steps, control ticks)``.

    ``dt`` must be a normal positive float, ``control_dt`` a whole multiple of it and at most
    ``T``. Does not check the step cap (see :func:`check_budget`).
    """
    dt = check_real(names["dt"], dt, low=0.0, low_inclusive=False)
    T = check_real(names["T"], T, low=0.0, low_inclusive=False)
    if dt < 2.2250738585072014e-308:  # subnormal: T / dt and every step lose precision
        raise ValueError(f"{names['dt']} must be a normal float (>= 2.2e-308), got {dt!r}")
    control_dt = dt if control_dt is None else check_real(
        names["control_dt"], control_dt, low=0.0, low_inclusive=False)
    ratio = control_dt / dt
    nsub = round(ratio) if math.isfinite(ratio) else 0
    if nsub < 1 or abs(nsub * dt - control_dt) > 1e-9 * control_dt:
        raise ValueError(f"{names['control_dt']} must be a whole multiple of {names['dt']} = "
                         f"{dt!r}, got {control_dt!r} ({_fmt(ratio)} x {names['dt']})")
    if T < nsub * dt * (1 - 1e-9):
        raise ValueError(f"{names['T']} must be >= {names['control_dt']} = {control_dt!r}, "
                         f"got {T!r}")
    steps = T / dt
    n_ticks = math.floor(T / (nsub * dt) + 1e-9) if math.isfinite(steps) else math.inf
    return steps, n_ticks


def check_budget(runs: list[tuple], names_of_limits: dict, max_steps: float = MAX_STEPS,
                 max_log_bytes: float = MAX_LOG_BYTES) -> int:
    """Refuse runs whose step count or whose logs together exceed the caps.

    Parameters
    ----------
    runs : list of (description, steps, n_ticks, log_every)
        ``description`` names the run's T and dt as the user wrote them.
    names_of_limits : dict
        How to raise the caps: ``{"max_steps": "--max-steps", "max_log_bytes": ...}``.

    Returns
    -------
    int
        The bytes the logs will take.
    """
    total = 0.0
    for what, steps, n_ticks, log_every in runs:
        if not steps <= max_steps:
            raise ValueError(f"{what} is {_fmt(steps)} integration steps, more than the cap of "
                             f"{max_steps:.3g} (raise it with {names_of_limits['max_steps']})")
        total += math.ceil(n_ticks / log_every) * LOG_COLUMNS * 8
    if total > max_log_bytes:
        raise ValueError(f"the simulation log(s) would need {total / 2**30:.3g} GiB of memory "
                         f"(rows / log_every x {LOG_COLUMNS} columns x 8 B), more than the cap "
                         f"of {max_log_bytes / 2**30:.3g} GiB (log less often, or raise the cap "
                         f"with {names_of_limits['max_log_bytes']})")
    return int(total)


def check_estimator_step(kd: float, nu: float, control_dt: float, names: dict,
                         qd_max: float) -> None:
    """The estimator's explicit-Euler step must be stable and its switching step sane.

    Per channel the estimator's error steps as
    ``psi+ = psi (1 - kd dt) - dt eps sig(psi)^(p0/q0) - dt (G sign(psi) + g)``
    (``FiniteTimeEstimator.chatter_band``). Its linear part multiplies psi by ``1 - kd dt``:
    for ``kd dt < 1`` the decay is monotone and keeps the sign of psi, which the chatter-band
    argument needs; for ``1 <= kd dt < 2`` psi flips sign every tick while it decays (stable,
    but the band no longer holds: warned); for ``kd dt >= 2``, ``|1 - kd dt| >= 1`` and the
    estimate does not converge at all (refused). The switching term moves the estimate by
    ``nu dt`` per tick; beyond a tenth of the joint-rate envelope ``qd_max`` the estimate is
    chatter and nothing else (refused).
    """
    kdt = kd * control_dt
    if kdt >= 2:
        raise ValueError(
            f"{names['kd']} x {names['control_dt']} = {kd!r} x {control_dt!r} = {kdt:.3g} must "
            f"be < 1 (explicit Euler: psi+ = psi (1 - kd dt) ... diverges for kd dt >= 2)")
    if kdt >= 1:
        warnings.warn(
            f"{names['kd']} x {names['control_dt']} = {kdt:.3g} >= 1: the estimator's error "
            f"changes sign every tick (psi+ = psi (1 - kd dt) ...); keep kd dt < 1",
            RuntimeWarning, stacklevel=2)
    step = nu * control_dt
    if step > 0.1 * qd_max:
        raise ValueError(
            f"{names['nu']} = {nu!r} moves the estimate by nu x {names['control_dt']} = "
            f"{step:.3g} rad/s per tick, more than a tenth of the joint-rate envelope "
            f"{qd_max:g} rad/s; nu must bound ||h||_1 (rad/s^2), not exceed it by orders")
