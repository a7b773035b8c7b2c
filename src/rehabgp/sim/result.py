"""The result of a simulation: time series at the logging rate, window samples and metadata."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from rehabgp._io import atomic_write, load_container, save_container
from rehabgp.sim import loop as L

__all__ = ["SimulationDiverged", "SimulationResult"]

FORMAT = "rehabgp.simulation"
FORMAT_VERSION = 1


class SimulationResult:
    """Logged time series of a closed-loop run.

    Each row of the log is one logged control tick (every ``log_every``-th), at the tick's time,
    before the plant is advanced. Units: s, rad, rad/s, N m, rad/s^2.

    Attributes
    ----------
    log : ndarray, shape (n, 20)
        All logged columns, named by :attr:`columns`.
    samples : ndarray, shape (m, 9) or None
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
    def h_hat(self) -> np.ndarray | None:
        """Raw estimator output, shape (n, 2), rad/s^2; None when no estimator ran."""
        return self.log[:, L.L_HHAT:L.L_HHAT + 2] if self.metadata.get("estimator") else None

    @property
    def psi(self) -> np.ndarray | None:
        """Estimator error xi - qd_measured, shape (n, 2), rad/s; None without an estimator."""
        return self.log[:, L.L_PSI:L.L_PSI + 2] if self.metadata.get("estimator") else None

    @property
    def saturated(self) -> np.ndarray:
        """Whether the torque limit clipped the command at each logged tick, shape (n,)."""
        return self.log[:, L.L_SAT] > 0.0

    def __len__(self) -> int:
        return self.log.shape[0]

    def __repr__(self) -> str:
        m = self.metadata
        return (f"SimulationResult(n={len(self)}, T={m.get('T')}, dt={m.get('dt')}, "
                f"dynamics={m.get('dynamics', {}).get('name')!r})")

    # --- persistence ---------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Save losslessly as npz with JSON metadata (written atomically)."""
        arrays = {"log": self.log}
        if self.samples is not None:
            arrays["samples"] = self.samples
        return save_container(path, FORMAT, FORMAT_VERSION, self.metadata, arrays)

    @classmethod
    def load(cls, path: str | Path) -> SimulationResult:
        """Load a file written by :meth:`save`; a corrupt or foreign file raises ValueError."""
        metadata, arrays = load_container(path, FORMAT, FORMAT_VERSION)
        log = arrays.get("log")
        if log is None or log.ndim != 2 or log.shape[1] != len(cls.columns):
            raise ValueError(f"{path}: simulation log missing or of the wrong shape")
        return cls(log, arrays.get("samples"), metadata)

    def to_csv(self, path: str | Path) -> Path:
        """Export the log as CSV with a header row (written atomically)."""

        def write(tmp: Path) -> None:
            with open(tmp, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(self.columns)
                w.writerows(self.log.tolist())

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
    """

    def __init__(self, message: str, time: float, state: np.ndarray,
                 result: SimulationResult) -> None:
        super().__init__(message)
        self.time = time
        self.state = state
        self.result = result
