"""Two-channel signals: multi-sines (reference trajectories, excitation, interaction forces) and
sampled references (for example the EMG-derived one of :mod:`rehabgp.emg`)."""

from __future__ import annotations

import numpy as np

from rehabgp._validation import as_array

__all__ = ["MultiSine", "SampledReference", "paper_reference"]


def _per_channel(name: str, value: object, n_terms: int | None) -> np.ndarray:
    arr = as_array(name, value, ndim=(0, 1, 2))
    if arr.ndim == 0:
        arr = np.full((2, 1 if n_terms is None else n_terms), float(arr))
    elif arr.ndim == 1:
        if arr.shape[0] != 2:
            raise ValueError(f"{name} must have shape (2,) or (2, K), got {arr.shape}")
        arr = arr[:, None]
    if arr.shape[0] != 2:
        raise ValueError(f"{name} must have shape (2,) or (2, K), got {arr.shape}")
    if n_terms is not None and arr.shape[1] != n_terms:
        if arr.shape[1] == 1:
            arr = np.repeat(arr, n_terms, axis=1)
        else:
            raise ValueError(f"{name} must have {n_terms} term(s) per channel, got {arr.shape}")
    return arr


class MultiSine:
    """``y_j(t) = offset_j + sum_k amplitude_jk sin(omega_jk t + phase_jk)`` for j = 1, 2.

    Parameters
    ----------
    amplitude : array_like, shape (2,) or (2, K)
        Amplitude of each term, in the unit of the signal (rad for a reference, N for a force).
    omega : array_like, shape (2,) or (2, K), or scalar
        Angular frequency of each term in rad/s.
    phase : array_like, optional
        Phase of each term in rad (default 0).
    offset : array_like, shape (2,), optional
        Constant offset (default 0).
    """

    def __init__(self, amplitude, omega, phase=0.0, offset=(0.0, 0.0)) -> None:
        amp = _per_channel("amplitude", amplitude, None)
        n_terms = amp.shape[1]
        self.amplitude = amp
        self.omega = _per_channel("omega", omega, n_terms)
        self.phase = _per_channel("phase", phase, n_terms)
        self.offset = as_array("offset", offset, shape=(2,))

    @property
    def n_terms(self) -> int:
        """Number of sine terms per channel, K."""
        return self.amplitude.shape[1]

    def coeffs(self) -> np.ndarray:
        """Packed coefficients for the compiled kernels (see ``kernels.multisine``)."""
        terms = [np.stack([self.amplitude[j], self.omega[j], self.phase[j]], axis=1).ravel()
                 for j in range(2)]
        return np.concatenate([[float(self.n_terms)], self.offset, *terms])

    def __call__(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value, first and second derivative at times ``t``.

        Parameters
        ----------
        t : float or array_like, shape (n,)
            Time in s.

        Returns
        -------
        y, yd, ydd : ndarray, shape (2,) or (n, 2)
        """
        tt = np.asarray(t, dtype=float)
        arg = self.omega[None] * tt.reshape(-1, 1, 1) + self.phase[None]
        s, c = np.sin(arg), np.cos(arg)
        y = self.offset + np.sum(self.amplitude * s, axis=2)
        yd = np.sum(self.amplitude * self.omega * c, axis=2)
        ydd = -np.sum(self.amplitude * self.omega**2 * s, axis=2)
        if tt.ndim == 0:
            return y[0], yd[0], ydd[0]
        return y, yd, ydd

    def to_dict(self) -> dict:
        """JSON-serialisable description."""
        return {
            "amplitude": self.amplitude.tolist(),
            "omega": self.omega.tolist(),
            "phase": self.phase.tolist(),
            "offset": self.offset.tolist(),
        }

    def __repr__(self) -> str:
        return f"MultiSine(K={self.n_terms}, offset={self.offset.tolist()})"


def paper_reference() -> MultiSine:
    """The paper's desired trajectory, eq. 37: q1d = q2d = 0.1 sin(2 t) rad."""
    return MultiSine(amplitude=[0.1, 0.1], omega=2.0)



class SampledReference:
    """A two-channel reference through uniformly spaced samples: a cubic spline (``not-a-knot``)
    with its first and second derivatives, held at the end values (zero derivatives) outside
    the sampled interval.

    The controller's kernel evaluates the same piecewise polynomials
    (:meth:`coeffs`), so the value, rate and acceleration it tracks are this object's.

    Parameters
    ----------
    t : array_like, shape (n,)
        Uniformly spaced, increasing sample times in s (n >= 4).
    values : array_like, shape (n, 2)
        The reference (rad) at those times, one column per joint.
    """

    def __init__(self, t, values) -> None:
        from scipy.interpolate import CubicSpline

        t = as_array("t", t, ndim=1)
        y = as_array("values", values, shape=(t.size, 2))
        if t.size < 4:
            raise ValueError(f"t needs at least 4 samples, got {t.size}")
        step = np.diff(t)
        if np.any(step <= 0) or np.ptp(step) > 1e-6 * step.mean():
            raise ValueError("t must be uniformly spaced and increasing")
        self.t = t
        self.values = y
        self._spline = CubicSpline(t, y, axis=0)

    def coeffs(self) -> tuple[np.ndarray, np.ndarray]:
        """Kernel layout: ``([t0, step, n_intervals], c)`` with ``c[i, k, j]`` the coefficient
        of ``(t - t_i)^(3 - k)`` of joint ``j`` on interval ``i``."""
        c = np.ascontiguousarray(np.transpose(self._spline.c, (1, 0, 2)))
        grid = np.array([self.t[0], (self.t[-1] - self.t[0]) / (self.t.size - 1),
                         float(self.t.size - 1)])
        return grid, c

    def __call__(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value, first and second derivative at times ``t`` (like :meth:`MultiSine.__call__`)."""
        tt = np.asarray(t, dtype=float)
        flat = tt.reshape(-1)
        inside = (flat >= self.t[0]) & (flat <= self.t[-1])
        clamped = np.clip(flat, self.t[0], self.t[-1])
        y = self._spline(clamped)
        yd = np.where(inside[:, None], self._spline(clamped, 1), 0.0)
        ydd = np.where(inside[:, None], self._spline(clamped, 2), 0.0)
        if tt.ndim == 0:
            return y[0], yd[0], ydd[0]
        return y, yd, ydd

    def to_dict(self) -> dict:
        """JSON-serialisable summary (the samples themselves are in the run's data)."""
        return {"type": "SampledReference", "t0": float(self.t[0]), "t1": float(self.t[-1]),
                "n_samples": int(self.t.size)}

    def __repr__(self) -> str:
        return f"SampledReference(n={self.t.size}, t=[{self.t[0]:g}, {self.t[-1]:g}] s)"
