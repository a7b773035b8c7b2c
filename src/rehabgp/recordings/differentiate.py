"""Joint rates from sampled joint angles: a Savitzky-Golay differentiator.

On a uniform grid of period ``dt`` the differentiator fits a polynomial of order ``order`` to
the ``n`` (odd) samples centred on each instant by least squares and returns the fit's slope
there (Savitzky & Golay 1964; ``scipy.signal.savgol_filter`` with ``deriv=1``; at both ends of
a segment the polynomial fitted to the first or last window is differentiated instead). Its
properties, reported by :meth:`SavitzkyGolay.properties`:

* delay: 0. The window is centred, which offline identification can afford (a robot's
  controller, causal, would see a delay of ``(n - 1) / 2`` periods with the same window);
* noise: the derivative is a linear filter with coefficients ``c``, so white angle noise of
  standard deviation ``s`` becomes rate noise ``s * sqrt(sum c^2)`` (the noise gain, 1/s; for
  order 2, ``sqrt(12 / (n (n^2 - 1))) / dt``); quantisation by a step ``r`` counts as
  ``s = r / sqrt(12)``;
* bandwidth: the frequency at which the filter's gain falls 3 dB below an ideal
  differentiator's; slower motion is differentiated exactly up to the polynomial's order
  (order 2 is exact on quadratics, its error on a sinusoid of frequency ``f`` grows like
  ``(2 pi f n dt)^2``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rehabgp._validation import as_array, check_int, check_real

__all__ = ["SavitzkyGolay", "angle_noise"]


@dataclass(frozen=True)
class SavitzkyGolay:
    """Centred least-squares polynomial differentiator on a uniform grid.

    Parameters
    ----------
    window : float
        Window length in s; rounded to an odd number of samples, at least ``order + 2``.
    order : int
        Polynomial order (>= 1).
    """

    window: float = 0.05
    order: int = 2

    def __post_init__(self) -> None:
        check_real("window", self.window, low=0.0, low_inclusive=False)
        check_int("order", self.order, low=1)

    def samples(self, dt: float) -> int:
        """Odd number of samples of the window at period ``dt``."""
        dt = check_real("dt", dt, low=0.0, low_inclusive=False)
        n = max(round(self.window / dt), self.order + 2)
        return n if n % 2 else n + 1

    def coefficients(self, dt: float) -> np.ndarray:
        """The derivative's filter coefficients over the window (oldest sample first), 1/s."""
        from scipy.signal import savgol_coeffs

        return savgol_coeffs(self.samples(dt), self.order, deriv=1, delta=dt, use="dot")

    def differentiate(self, x, dt: float) -> np.ndarray:
        """Rates of the samples ``x`` (shape (n,) or (n, k), uniform period ``dt``), per s.

        A segment shorter than the window is fitted with a window of its own length (odd,
        at least ``order + 2`` samples); one shorter still raises ValueError.
        """
        from scipy.signal import savgol_filter

        x = as_array("x", x, ndim=(1, 2))
        n = self.samples(dt)
        if x.shape[0] < n:
            n = x.shape[0] if x.shape[0] % 2 else x.shape[0] - 1
            if n < self.order + 2:
                raise ValueError(f"x needs at least {self.order + 2} samples to differentiate, "
                                 f"got {x.shape[0]}")
        return savgol_filter(x, n, self.order, deriv=1, delta=dt, axis=0, mode="interp")

    def noise_gain(self, dt: float) -> float:
        """Rate-noise standard deviation per unit of white angle noise, 1/s."""
        return float(np.sqrt(np.sum(self.coefficients(dt) ** 2)))

    def bandwidth(self, dt: float) -> float:
        """Frequency (Hz) below which the gain stays within 3 dB of an ideal differentiator's."""
        c = self.coefficients(dt)
        k = np.arange(c.size) - (c.size - 1) / 2
        f = np.linspace(0.0, 0.5 / dt, 4097)[1:]
        w = 2 * np.pi * f
        # the response of the antisymmetric filter is purely imaginary: sum c_k sin(w k dt)
        gain = np.abs(np.sin(np.outer(w, k * dt)) @ c) / w
        below = np.flatnonzero(gain < 10 ** (-3 / 20))
        return float(f[below[0]]) if below.size else float(0.5 / dt)

    def properties(self, dt: float, angle_std=None) -> dict:
        """Window, delay, noise gain and bandwidth at period ``dt``; with ``angle_std`` (the
        angle noise per joint, rad) also the rate noise it becomes (rad/s)."""
        n = self.samples(dt)
        gain = self.noise_gain(dt)
        out = {"method": "savitzky-golay", "order": self.order, "window_samples": n,
               "window_s": n * dt, "delay_s": 0.0, "noise_gain_per_s": gain,
               "bandwidth_hz": self.bandwidth(dt)}
        if angle_std is not None:
            out["angle_noise_std"] = [float(s) for s in angle_std]
            out["rate_noise_std"] = [float(gain * s) for s in angle_std]
        return out


def angle_noise(x) -> np.ndarray:
    """Robust estimate of the white noise on uniformly sampled angles, per column.

    Third differences of a smooth signal sampled fast are tiny, while white noise of standard
    deviation ``s`` gives them a standard deviation ``sqrt(20) s``; the median absolute third
    difference (times 1.4826, the MAD's Gaussian factor) over sqrt(20) estimates ``s``
    without being pulled by the motion or by outliers.
    """
    x = as_array("x", x, ndim=(1, 2))
    d3 = np.diff(x, n=3, axis=0)
    if d3.shape[0] == 0:
        return np.full(x.shape[1:] or (1,), np.nan)
    return 1.4826 * np.median(np.abs(d3 - np.median(d3, axis=0)), axis=0) / np.sqrt(20.0)
