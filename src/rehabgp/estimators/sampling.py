"""Integrate-and-dump sampling of the estimator output for identification (SPEC section 3).

After convergence the estimator output is a switching signal whose local mean is h. A sampler
averages it over each sampling interval, as a data-acquisition front end would, instead of
picking instantaneous values. The simulator accumulates the window sums in its compiled loop
(so memory stays bounded and no tick is missed); :meth:`IntegrateAndDump.samples` then turns
them into identification data, and :func:`integrate_and_dump` does the same for any sampled
signal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rehabgp._deprecation import deprecated_alias, renamed_names
from rehabgp._validation import as_array, check_choice, check_real
from rehabgp.core.layout import (
    SAMPLE_AUX,
    SAMPLE_COLUMNS,
    SAMPLE_H,
    SAMPLE_HHAT,
    SAMPLE_HTRUE,
    SAMPLE_T,
)

__all__ = [
    "FEATURES",
    "SAMPLE_TARGETS",
    "TRUTHS",
    "IdentificationSamples",
    "IntegrateAndDump",
    "integrate_and_dump",
    "moving_average",
]

#: feature names and their column in the simulator's sample table
FEATURES = {name: SAMPLE_COLUMNS.index(col) for name, col in
            (("t", "t"), ("q1", "y_q1"), ("q2", "y_q2"), ("qd1", "y_qd1"), ("qd2", "y_qd2"))}

#: what a sample's target is: the window mean of the estimator output (the paper), or that mean
#: corrected by the change of the FTE's error state psi across the window (``[identification]
#: target``; named apart from the fault injector's targets)
SAMPLE_TARGETS = ("estimate", "corrected")

#: what a sample's truth ``H`` is: the window mean of ``h_true`` (everything the nominal model
#: lacks, what the estimator estimates) or of the scenario's h
TRUTHS = {"h_true": SAMPLE_HTRUE, "h": SAMPLE_H}


@dataclass(frozen=True)
class IdentificationSamples:
    """Identification data: window-averaged features, estimator targets and true h.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Window mid-times (mean of the tick times in each window), s.
    X : ndarray, shape (n, d)
        Features (averaged measured signals) named by ``features``.
    Y : ndarray, shape (n, 2)
        Window averages of the estimator output, rad/s^2 (the GP targets).
    H : ndarray, shape (n, 2)
        Window averages of the truth over the same ticks (for evaluation only): the true unknown
        dynamics ``h_true`` (:attr:`SimulationResult.h_true`) unless asked otherwise.
    features : tuple of str
    """

    t: np.ndarray
    X: np.ndarray
    Y: np.ndarray
    H: np.ndarray
    features: tuple

    def __len__(self) -> int:
        return self.t.shape[0]


@dataclass(frozen=True)
class IntegrateAndDump:
    """Window-averaging sampler running at ``rate`` Hz inside the simulation loop.

    Parameters
    ----------
    rate : float
        Sampling rate in Hz (> 0); the window ``1 / rate`` must be a whole number of control
        periods.
    target : {"estimate", "corrected"}
        The sample's target. ``"estimate"`` (the paper): the window mean of the estimator
        output. ``"corrected"`` (finite-time estimator only): that mean minus the change of the
        estimator's error state ``psi = xi - qd`` across the window divided by its length.
        Since the FTE's output satisfies ``h_hat - h = psi'`` exactly (both variants), the
        window mean of ``h_hat`` is the window mean of h plus ``(psi_end - psi_start) / T_w``:
        a residue of the chatter of up to ``2 x band / T_w`` that no averaging removes (about
        0.8 rad/s^2 with ``nu = 60`` at 1 kHz and 0.1 s windows). Subtracting it leaves the
        window mean of h as the discrete loop sees it (the measured rate's change over the
        window against the nominal model), up to the measurement noise of the rate at the two
        window edges, ``sqrt(2) std(qd noise) / T_w``. A window needs the next one's first
        tick (or the result's last logged row at that tick): the last window of a run is
        dropped otherwise.
    """

    rate: float = 50.0
    target: str = "estimate"

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate", check_real("rate", self.rate, low=0.0,
                                                    low_inclusive=False))
        object.__setattr__(self, "target", check_choice("target", self.target, SAMPLE_TARGETS))

    def window_ticks(self, control_dt: float) -> int:
        """Number of control ticks per window; raises if it is not a whole number."""
        n = 1.0 / (self.rate * control_dt)
        ticks = round(n)
        if ticks < 1 or abs(n - ticks) > 1e-6 * n:
            raise ValueError(
                f"sampler rate {self.rate} Hz must divide the control rate "
                f"{1.0 / control_dt:g} Hz into a whole number of ticks, got {n:g}"
            )
        return ticks

    def samples(self, result, discard_before: float | str | None = "bound",
                features=("t", "q1", "q2"), truth: str = "h_true") -> IdentificationSamples:
        """Identification data from a result whose simulation ran this sampler.

        Parameters
        ----------
        result : SimulationResult
            Result of :func:`rehabgp.simulate` with ``sampler=`` set to a sampler of this rate
            and an estimator.
        discard_before : float, "bound" or None
            Drop windows that start before this time (s, on the clock of ``result.t``).
            ``"bound"`` (default) drops those that start before the Lemma-1 convergence bound
            computed from the run's initial error ``result.psi[0]`` and the estimator that ran
            (``result.t[0] + result.estimator.convergence_bound(result)``), when the
            estimate has no guarantee yet; ``None`` keeps every window.
        features : sequence of str
            Names from ``("t", "q1", "q2", "qd1", "qd2")``.
        truth : {"h_true", "h"}
            What ``H`` averages: the true unknown dynamics (everything the nominal model lacks,
            default) or the scenario's h (the two differ under a model mismatch).
        """
        truth_cols = TRUTHS[check_choice("truth", truth, tuple(TRUTHS))]
        if result.samples is None:
            raise ValueError("result has no samples: run simulate(..., sampler=IntegrateAndDump())")
        if result.estimator is None:
            raise ValueError("result has no estimator output to sample")
        ran = result.sampler_rate
        if ran is not None and abs(ran - self.rate) > 1e-9 * self.rate:
            raise ValueError(f"result was sampled at {ran} Hz, not at this sampler's "
                             f"{self.rate} Hz")
        cols = []
        for f in features:
            if f not in FEATURES:
                raise ValueError(f"unknown feature {f!r}; known: {list(FEATURES)}")
            cols.append(FEATURES[f])
        s = result.samples
        dtc = result.control_dt
        hhat = s[:, SAMPLE_HHAT]
        if self.target == "corrected":
            s, hhat = self._corrected(result, s)
        if isinstance(discard_before, str):
            if discard_before != "bound":
                raise ValueError(f"discard_before must be a time in s, 'bound' or None, got "
                                 f"{discard_before!r}")
            discard_before = float(result.t[0]) + result.estimator.convergence_bound(result)
        if discard_before is not None:
            discard_before = check_real("discard_before", discard_before)
            keep = self.starts_after(s[:, SAMPLE_T], dtc, discard_before)
            s, hhat = s[keep], hhat[keep]
        return IdentificationSamples(t=s[:, SAMPLE_T].copy(), X=s[:, cols].copy(),
                                     Y=hhat.copy(), H=s[:, truth_cols].copy(),
                                     features=tuple(features))

    def starts_after(self, t, control_dt: float, start: float) -> np.ndarray:
        """Mask of the samples of times ``t`` (:attr:`IdentificationSamples.t`) whose window
        starts at or after ``start`` (s), at control period ``control_dt``."""
        return self._starts(np.asarray(t, float), control_dt) >= start - 1e-6 * control_dt

    def _starts(self, t: np.ndarray, dtc: float) -> np.ndarray:
        # a sample's time is the mean of its ticks' times: the window starts
        # (ticks - 1) / 2 control periods earlier
        return t - 0.5 * (self.window_ticks(dtc) - 1) * dtc

    def _corrected(self, result, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The windows that have an end value of psi, and their corrected targets."""
        from rehabgp.estimators.fte import FiniteTimeEstimator

        if not isinstance(result.estimator, FiniteTimeEstimator):
            raise ValueError(f"target='corrected' needs the finite-time estimator's psi, got "
                             f"{type(result.estimator).__name__}")
        dtc = result.control_dt
        window = self.window_ticks(dtc) * dtc
        psi_end = np.full((s.shape[0], 2), np.nan)
        starts = self._starts(s[:, SAMPLE_T], dtc)
        # the next window's first tick ends this one, when it is the next window
        nxt = np.abs(starts[1:] - starts[:-1] - window) <= 1e-6 * dtc
        psi_end[:-1][nxt] = s[1:, SAMPLE_AUX][nxt]
        if s.shape[0] and abs(result.t[-1] - starts[-1] - window) <= 1e-6 * dtc:
            psi_end[-1] = result.psi[-1]  # a run that logged the tick after its last window
        ok = np.isfinite(psi_end[:, 0])
        hhat = s[ok][:, SAMPLE_HHAT] - (psi_end[ok] - s[ok][:, SAMPLE_AUX]) / window
        return s[ok], hhat

    def to_dict(self) -> dict:
        """JSON-serialisable description for metadata."""
        return {"type": "IntegrateAndDump", "rate": self.rate, "target": self.target}

    describe = deprecated_alias("to_dict", "0.5.0", method=True)  # the 0.1 name


def _signal_and_window(signal, window) -> tuple[np.ndarray, int]:
    x = as_array("signal", signal, ndim=(1, 2), allow_nonfinite=True)
    if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 1:
        raise ValueError(f"window must be an integer >= 1, got {window!r}")
    return x, int(window)


def integrate_and_dump(signal, window: int) -> np.ndarray:
    """Average consecutive blocks of ``window`` rows of a sampled signal.

    Parameters
    ----------
    signal : array_like, shape (n,) or (n, k)
        Uniformly sampled signal.
    window : int
        Rows per block (>= 1); a trailing incomplete block is dropped.

    Returns
    -------
    ndarray, shape (n // window,) or (n // window, k)
    """
    x, window = _signal_and_window(signal, window)
    m = x.shape[0] // window
    return x[: m * window].reshape(m, window, *x.shape[1:]).mean(axis=1)


def moving_average(signal, window: int) -> np.ndarray:
    """Sliding mean over ``window`` consecutive rows (the local mean of a switching signal).

    Parameters
    ----------
    signal : array_like, shape (n,) or (n, k)
        Uniformly sampled signal.
    window : int
        Rows per mean (>= 1).

    Returns
    -------
    ndarray, shape (n - window + 1,) or (n - window + 1, k)
        Row ``j`` is the mean of rows ``j .. j + window - 1``; empty when ``n < window``.
    """
    x, window = _signal_and_window(signal, window)
    if x.shape[0] < window:
        return np.zeros((0, *x.shape[1:]))
    c = np.cumsum(x, axis=0)
    c = np.concatenate([np.zeros((1, *x.shape[1:])), c], axis=0)
    return (c[window:] - c[:-window]) / window


__getattr__ = renamed_names(__name__, "0.6.0", TARGETS="SAMPLE_TARGETS")  # the 0.5 name
