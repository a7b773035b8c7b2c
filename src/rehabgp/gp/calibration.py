"""Online calibration of a predictive std: adaptive conformal scaling.

A GP's std is honest on data like its training data and can be far too small (or too large) at
states it never saw, which is where a new exercise goes. :class:`ConformalScale` keeps the
reported interval honest as the data arrive: before each new sample is used, its interval
``mean +- z * scale * std`` is scored, and the scale then moves,

    log scale <- log scale + rate * (miss - (1 - level)),

up by ``rate * level`` after a miss and down by ``rate * (1 - level)`` after a hit. This is
adaptive conformal inference (Gibbs and Candes, NeurIPS 2021) applied to the scale of the
interval instead of its quantile level: whatever the data do, the share of misses over the
first ``N`` scored samples is within ``(|log scale_N| + rate) / (rate N)`` of ``1 - level``
(the telescoping sum of the updates), so the coverage of the scored samples tends to
``level`` on any sequence, shifted or not. The scale it ends at says how over- (> 1) or
under-confident (< 1) the model was on those data. Each output has its own scale.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import norm

from rehabgp._validation import as_array, check_int, check_real

__all__ = ["ConformalScale"]


class ConformalScale:
    """The running scale of a predictive std that makes its intervals cover ``level``.

    Parameters
    ----------
    n_outputs : int
        Number of outputs, each with its own scale (>= 1).
    level : float
        Target coverage of ``mean +- z * scale * std``, ``z`` the standard normal quantile of
        ``(1 + level) / 2`` (1.96 for 0.95); in (0, 1).
    rate : float
        Step of ``log scale`` (> 0): a miss multiplies the scale by ``exp(rate * level)``
        (2.59 at 1 and 0.95), a hit by ``exp(-rate * (1 - level))`` (0.951). Larger adapts
        faster and holds the coverage closer over a short run, with a choppier scale: the
        default 1 keeps the bound above at most 0.04 over 60 samples while
        ``|log scale| <= 1.4``.

    Attributes
    ----------
    scale_ : ndarray of shape (n_outputs,)
        Current scale (1 before any sample).
    n_scored_, n_covered_ : ndarray of shape (n_outputs,)
        Samples scored by :meth:`update` with ``score=True``, and how many of them were inside
        their interval.
    """

    def __init__(self, n_outputs: int = 2, level: float = 0.95, rate: float = 1.0) -> None:
        self.n_outputs = check_int("n_outputs", n_outputs, low=1)
        self.level = check_real("level", level, low=0.0, high=1.0, low_inclusive=False,
                                high_inclusive=False)
        self.rate = check_real("rate", rate, low=0.0, low_inclusive=False)
        self.z = float(norm.ppf(0.5 + 0.5 * self.level))
        self._log_scale = np.zeros(self.n_outputs)
        self.n_scored_ = np.zeros(self.n_outputs, dtype=np.int64)
        self.n_covered_ = np.zeros(self.n_outputs, dtype=np.int64)

    @property
    def scale_(self) -> np.ndarray:
        return np.exp(self._log_scale)

    def update(self, y, mean, std, score=True) -> np.ndarray:
        """Score the samples ``y`` (n, n_outputs) one after the other against
        ``mean +- z * scale * std`` and move the scale after each; returns the mask (n,
        n_outputs) of the samples inside their interval.

        ``score`` (bool, or a mask of shape (n,)) says which samples count in
        :attr:`n_scored_` / :attr:`n_covered_`; every sample moves the scale.
        """
        shape = (None, self.n_outputs)
        y = as_array("y", y, shape=shape)
        mean = as_array("mean", mean, shape=(y.shape[0], self.n_outputs))
        std = as_array("std", std, shape=(y.shape[0], self.n_outputs))
        if np.any(std < 0):
            raise ValueError("std must be >= 0")
        score = np.broadcast_to(np.asarray(score, dtype=bool), (y.shape[0],))
        covered = np.empty(y.shape, dtype=bool)
        miss_target = 1.0 - self.level
        for i in range(y.shape[0]):
            inside = np.abs(y[i] - mean[i]) <= self.z * np.exp(self._log_scale) * std[i]
            covered[i] = inside
            if score[i]:
                self.n_scored_ += 1
                self.n_covered_ += inside
            self._log_scale += self.rate * ((~inside) - miss_target)
        return covered

    def coverage(self) -> list[float]:
        """Share of the scored samples inside their interval, per output (NaN before any)."""
        return [float(c / n) if n else math.nan for c, n in zip(self.n_covered_,
                                                                 self.n_scored_)]

    def __repr__(self) -> str:
        return (f"ConformalScale(n_outputs={self.n_outputs}, level={self.level}, "
                f"rate={self.rate})")
