"""Two-channel multi-sine signals: reference trajectories, excitation and interaction forces."""

from __future__ import annotations

import numpy as np

from rehabgp._validation import as_array

__all__ = ["MultiSine", "paper_reference"]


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

