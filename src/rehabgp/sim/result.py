"""The result of a simulation: time series at the logging rate, window samples and metadata."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import NamedTuple

import numpy as np

import rehabgp.estimators  # noqa: F401  (the built-in estimators register themselves)
from rehabgp._deprecation import UNRELEASED, warn_deprecated
from rehabgp._io import atomic_write, load_container, save_container
from rehabgp._validation import describe
from rehabgp.core import layout as L
from rehabgp.core.components import Estimator
from rehabgp.core.monitor import ALARMS, CHANNELS
from rehabgp.estimators.fte import FiniteTimeEstimator
from rehabgp.faults import FAULT_KINDS

__all__ = ["Event", "SimulationDiverged", "SimulationResult", "estimator_from_dict"]

FORMAT = "rehabgp.simulation"
#: version 2 added the "fault" and "alarm" log columns (a version-1 log reads them as zero);
#: version 3 the "h_true" log and sample columns (an older file reads them as its h: what the
#: simulator then took for the truth)
FORMAT_VERSION = 3
_V1_COLUMNS = L.LOG_COLUMNS.index("fault")
_V2_COLUMNS = L.LOG_COLUMNS.index("h_true1")
_V2_SAMPLE_COLUMNS = L.SAMPLE_COLUMNS.index("h_true1")


class Event(NamedTuple):
    """One row of :meth:`SimulationResult.events`."""

    time: float  #: first logged tick at which it was active, s
    end: float  #: last logged tick at which it was active, s
    source: str  #: "fault" (injected), "alarm" (detected) or "stop" (the run stopped)
    name: str  #: a name of FAULT_KINDS or ALARMS, or the stop's cause
    channel: int  #: channel (q1, q2, qd1, qd2 or joint 1, 2 by the name); -1 for a stop


class SimulationResult:
    """Logged time series of a closed-loop run.

    Each row of the log is one logged control tick (every ``log_every``-th), at the tick's time,
    before the plant is advanced. Units: s, rad, rad/s, N m, rad/s^2.

    Attributes
    ----------
    log : ndarray, shape (n, 24)
        All logged columns, named by :attr:`columns`.
    samples : ndarray, shape (m, 13) or None
        Integrate-and-dump window averages (``SAMPLE_COLUMNS``) when a sampler ran.
    metadata : dict
        Parameters, configuration, seed and package version of the run.
    """

    columns = L.LOG_COLUMNS
    sample_columns = L.SAMPLE_COLUMNS

    def __init__(self, log: np.ndarray, samples: np.ndarray | None, metadata: dict) -> None:
        self.log = log
        self.samples = samples
        self.metadata = metadata

    # --- time series views -------------------------------------------------------------
    @property
    def t(self) -> np.ndarray:
        """Time, shape (n,), s."""
        return self.log[:, L.L_T]

    @property
    def q(self) -> np.ndarray:
        """True joint angles, shape (n, 2), rad."""
        return self.log[:, L.L_X:L.L_X + 2]

    @property
    def qd(self) -> np.ndarray:
        """True joint rates, shape (n, 2), rad/s."""
        return self.log[:, L.L_X + 2:L.L_X + 4]

    @property
    def y(self) -> np.ndarray:
        """Measured state ``[q1, q2, qd1, qd2]``, shape (n, 4)."""
        return self.log[:, L.L_Y:L.L_Y + 4]

    @property
    def tau(self) -> np.ndarray:
        """Applied (saturated) torque, shape (n, 2), N m."""
        return self.log[:, L.L_TAU:L.L_TAU + 2]

    @property
    def tau_cmd(self) -> np.ndarray:
        """Commanded torque before saturation, shape (n, 2), N m."""
        return self.log[:, L.L_TAU_CMD:L.L_TAU_CMD + 2]

    @property
    def h(self) -> np.ndarray:
        """True unknown dynamics at the logged instants, shape (n, 2), rad/s^2."""
        return self.log[:, L.L_H:L.L_H + 2]

    @property
    def h_true(self) -> np.ndarray:
        """True unknown dynamics, everything the nominal model lacks, shape (n, 2), rad/s^2.

        ``qdd - p(x) - M(q)^-1 tau``: the plant's own acceleration at the tick's start
        (:attr:`rehabgp.sim.plants.Plant.last_qdd`; the analytic equations with the true
        parameters in the compiled loop) minus what the nominal model predicts for the state
        and the applied torque. Equals :attr:`h` up to round-off when plant and nominal model
        agree; with a model mismatch (``true_params``) it includes the inertia and gravity
        error. Where the plant reports no acceleration it is the scenario's h.
        """
        return self.log[:, L.L_HTRUE:L.L_HTRUE + 2]

    @property
    def h_hat(self) -> np.ndarray | None:
        """Raw estimator output, shape (n, 2), rad/s^2; None when no estimator ran."""
        return self.log[:, L.L_HHAT:L.L_HHAT + 2] if self.metadata.get("estimator") else None

    @property
    def aux(self) -> np.ndarray | None:
        """The estimator's diagnostic output (log columns ``aux1``, ``aux2``), shape (n, 2):
        the finite-time estimator's psi, a Kalman filter's posterior std of h, ... (each
        estimator's documentation says); None when no estimator ran."""
        return self.log[:, L.L_AUX:L.L_AUX + 2] if self.metadata.get("estimator") else None

    @property
    def psi(self) -> np.ndarray | None:
        """The finite-time estimator's error ``xi - qd_measured``, shape (n, 2), rad/s: its
        :attr:`aux`; None when no estimator ran.

        Of a run of another estimator it is deprecated (its diagnostic output is no psi): use
        :attr:`aux`.
        """
        aux = self.aux
        if aux is not None:
            name = self.metadata["estimator"].get("type", "FiniteTimeEstimator")
            if not issubclass(Estimator.registry.get(name, Estimator), FiniteTimeEstimator):
                warn_deprecated(f"SimulationResult.psi of a {name} run",
                                "SimulationResult.aux (psi is the FiniteTimeEstimator's error)",
                                UNRELEASED)
        return aux

    @property
    def flag(self) -> np.ndarray:
        """Supervisor intervention code at each logged tick, shape (n,) int (0: none)."""
        return self.log[:, L.L_FLAG].astype(np.int64)

    @property
    def fault(self) -> np.ndarray:
        """Bit mask of the faults injected at each logged tick (OR over the ticks since the
        previous logged row), shape (n,) int; decoded by :meth:`events`."""
        return self.log[:, L.L_FAULT].astype(np.int64)

    @property
    def alarm(self) -> np.ndarray:
        """Bit mask of the monitor's and the guard's alarms at each logged tick (OR over the
        ticks since the previous logged row), shape (n,) int; decoded by :meth:`events`."""
        return self.log[:, L.L_ALARM].astype(np.int64)

    def events(self) -> list[Event]:
        """Injected faults, detections and the stop of a diverged run, in order of time.

        An event is one stretch of consecutive logged ticks at which a fault kind (or alarm)
        was active on a channel; a run logged every ``log_every`` ticks reports a one-tick
        event at the next logged row. A diverged run ends with a ``"stop"`` event at the time
        of the failure (``metadata["stop"]`` holds its message and state).
        """
        t = self.t
        out = []
        for source, masks, names in (("fault", self.fault, FAULT_KINDS),
                                     ("alarm", self.alarm, ALARMS)):
            present = int(np.bitwise_or.reduce(masks)) if len(masks) else 0
            for bit in range(CHANNELS * len(names)):
                if not present >> bit & 1:
                    continue
                on = np.concatenate([[0], (masks >> bit) & 1, [0]])
                starts = np.flatnonzero(np.diff(on) == 1)
                ends = np.flatnonzero(np.diff(on) == -1) - 1
                code, channel = divmod(bit, CHANNELS)
                out += [Event(float(t[a]), float(t[b]), source, names[code], channel)
                        for a, b in zip(starts, ends, strict=True)]
        stop = self.metadata.get("stop")
        if stop is not None:
            out.append(Event(stop["time"], stop["time"], "stop", stop["cause"], -1))
        return sorted(out, key=lambda e: (e.time, e.source != "fault"))

    @property
    def saturated(self) -> np.ndarray:
        """Whether the supervisor (the torque limit) changed the command at each logged tick."""
        return self.log[:, L.L_FLAG] != 0.0

    # --- sample views --------------------------------------------------------------------
    def _sample_cols(self, cols) -> np.ndarray | None:
        return None if self.samples is None else self.samples[:, cols]

    @property
    def sample_t(self) -> np.ndarray | None:
        """Mid-time of each integrate-and-dump window, shape (m,), s; None without a sampler."""
        return self._sample_cols(L.SAMPLE_T)

    @property
    def sample_y(self) -> np.ndarray | None:
        """Window means of the measured state, shape (m, 4)."""
        return self._sample_cols(L.SAMPLE_Y)

    @property
    def sample_h_hat(self) -> np.ndarray | None:
        """Window means of the estimator output, shape (m, 2), rad/s^2."""
        return self._sample_cols(L.SAMPLE_HHAT)

    @property
    def sample_h(self) -> np.ndarray | None:
        """Window means of the scenario's h over the same ticks, shape (m, 2), rad/s^2."""
        return self._sample_cols(L.SAMPLE_H)

    @property
    def sample_h_true(self) -> np.ndarray | None:
        """Window means of :attr:`h_true` over the same ticks, shape (m, 2), rad/s^2."""
        return self._sample_cols(L.SAMPLE_HTRUE)

    # --- typed metadata --------------------------------------------------------------------
    @property
    def control_dt(self) -> float:
        """Controller and estimator period, s."""
        return float(self.metadata["control_dt"])

    @property
    def log_every(self) -> int:
        """Logged every this many control ticks."""
        return int(self.metadata.get("log_every", 1))

    @property
    def status(self) -> str | None:
        """``"ok"`` or ``"diverged"``."""
        return self.metadata.get("status")

    @property
    def nominal_params(self):
        """The nominal model the controller and the estimator used (RobotParams)."""
        from rehabgp.robot.params import RobotParams

        return RobotParams.from_dict(self.metadata["params"])

    @property
    def estimator(self):
        """The estimator that ran, rebuilt from the metadata; None when none ran."""
        data = self.metadata.get("estimator")
        if not data:
            return None
        return estimator_from_dict(data)

    @property
    def sensor_info(self) -> dict:
        """The sensor's noise and resolution (``Sensor.to_dict``)."""
        return self.metadata.get("sensor") or {}

    @property
    def sampler_rate(self) -> float | None:
        """Rate of the integrate-and-dump sampler in Hz; None without one."""
        return (self.metadata.get("sampler") or {}).get("rate")

    @property
    def wall_seconds(self) -> float:
        """Wall-clock time of the run, s."""
        return float(self.metadata.get("wall_seconds", float("nan")))

    @property
    def n_saturated_ticks(self) -> int:
        """Control ticks at which the supervisor changed the command."""
        return int(self.metadata.get("n_saturated_ticks", 0))

    def __len__(self) -> int:
        return self.log.shape[0]

    def __repr__(self) -> str:
        m = self.metadata
        return (f"SimulationResult(n={len(self)}, T={m.get('T')}, dt={m.get('dt')}, "
                f"dynamics={m.get('dynamics', {}).get('name')!r})")

    # --- persistence ---------------------------------------------------------------------
    def save(self, path: str | Path, compress: bool = True) -> Path:
        """Save losslessly as npz with JSON metadata (written atomically).

        ``compress=False`` writes about 50 times faster and about twice as large.
        """
        arrays = {"log": self.log}
        if self.samples is not None:
            arrays["samples"] = self.samples
        return save_container(path, FORMAT, FORMAT_VERSION, self.metadata, arrays, compress)

    @classmethod
    def load(cls, path: str | Path) -> SimulationResult:
        """Load a file written by :meth:`save`; a corrupt or foreign file raises ValueError."""
        metadata, arrays = load_container(path, FORMAT, FORMAT_VERSION)
        log, samples = arrays.get("log"), arrays.get("samples")
        if log is not None and log.ndim == 2 and log.shape[1] == _V1_COLUMNS:
            log = np.pad(log, ((0, 0), (0, _V2_COLUMNS - _V1_COLUMNS)))
        if log is not None and log.ndim == 2 and log.shape[1] == _V2_COLUMNS:
            log = np.column_stack([log, log[:, L.L_H:L.L_H + 2]])
        if log is None or log.ndim != 2 or log.shape[1] != len(cls.columns):
            raise ValueError(f"{path}: simulation log missing or of the wrong shape")
        if samples is not None and samples.ndim == 2 and samples.shape[1] == _V2_SAMPLE_COLUMNS:
            samples = np.column_stack([samples, samples[:, L.SAMPLE_H]])
        return cls(log, samples, metadata)

    def to_csv(self, path: str | Path, columns=None) -> Path:
        """Export the log as CSV with a header row (written atomically).

        ``columns`` selects and orders log columns by name (all of :attr:`columns` by
        default); for example ``("t", "y_q1", "y_q2", "tau1", "tau2")`` is what a robot's
        controller logs: the measured angles and the torque. Values are written in full
        precision (``repr``), so reading the file back gives the same floats.
        """
        names = tuple(self.columns) if columns is None else \
            tuple(self.columns.canonical(c) for c in columns)
        unknown = [c for c in names if c not in self.columns]
        if unknown or not names:
            raise ValueError(f"columns must be a non-empty selection of {list(self.columns)}, "
                             f"got unknown {unknown}" if unknown else
                             "columns must not be empty")
        log = self.log if columns is None else self.log[:, [self.columns.index(c)
                                                            for c in names]]

        def write(tmp: Path) -> None:
            with open(tmp, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(names)
                w.writerows(log.tolist())

        return atomic_write(path, write)

    def plot(self, path: str | Path | None = None):
        """Figure of q, qd and tau over time; saved as PNG when ``path`` is given.

        Returns
        -------
        matplotlib.figure.Figure
        """
        from rehabgp.plotting import plot_states_and_torques

        return plot_states_and_torques(self, path)


class SimulationDiverged(RuntimeError):
    """A run left the safety envelope or produced a non-finite state.

    Attributes
    ----------
    time : float
        Simulation time at which the bad state was detected, s.
    state : ndarray, shape (4,)
        The offending state ``[q1, q2, qd1, qd2]``.
    result : SimulationResult
        Everything logged up to the failure.
    phase : dict or None
        Where in an experiment it happened (:meth:`in_phase`): for example
        ``{"phase": "identification", "pass": 2, "passes": 2, "compensation": "gp_confident",
        "time": 11.6}``; None for a bare :func:`rehabgp.simulate`.
    partial_metrics : dict or None
        The metrics of the experiment up to the failure (what its ``metrics.json`` would hold,
        with the failure under ``"failure"``), when an experiment runner attached them.
    """

    def __init__(self, message: str, time: float, state: np.ndarray,
                 result: SimulationResult, phase: dict | None = None,
                 partial_metrics: dict | None = None) -> None:
        super().__init__(message)
        self.time = time
        self.state = state
        self.result = result
        self.phase = phase
        self.partial_metrics = partial_metrics

    def in_phase(self, phase: dict) -> SimulationDiverged:
        """The same failure named by the experiment's ``phase`` (a dict: ``phase`` and, as they
        apply, ``pass``, ``passes``, ``exercise``, ``compensation``): the message starts with
        it and :attr:`phase` holds it with the time. An already named failure is returned
        as it is (the innermost phase names it)."""
        if self.phase is not None:
            return self
        where = [phase["phase"]]
        if "pass" in phase:
            where.append(f"pass {phase['pass']} of {phase['passes']}")
        if "exercise" in phase:
            where.append(f"exercise {phase['exercise']!r}")
        if "compensation" in phase:
            where.append(f"compensation {phase['compensation']!r}")
        return type(self)(f"{' '.join(where[:2])}{', ' if len(where) > 2 else ''}"
                          f"{', '.join(where[2:])}: {self}", self.time, self.state, self.result,
                          {**phase, "time": float(self.time)}, self.partial_metrics)

    def __reduce__(self):  # picklable with its attributes (it crosses worker processes)
        return type(self), (str(self), self.time, self.state, self.result, self.phase,
                            self.partial_metrics)


def estimator_from_dict(data: dict) -> Estimator:
    """Rebuild an estimator from its :meth:`~rehabgp.core.components.Component.to_dict` (result
    metadata), looked up by class name in :attr:`Estimator.registry`.

    Every subclass registers itself when its module is imported; this module imports
    :mod:`rehabgp.estimators`, so the built-ins are always known.
    """
    if not isinstance(data, dict):
        raise TypeError(f"estimator data must be a dict, got {describe(data)}")
    name = data.get("type", "FiniteTimeEstimator")
    cls = Estimator.registry.get(name)
    if cls is None:
        raise ValueError(f"unknown estimator type {name!r}; known: {sorted(Estimator.registry)}")
    return cls.from_dict(data)
