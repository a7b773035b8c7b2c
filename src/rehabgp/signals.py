"""Two-channel signals: multi-sines (reference trajectories, excitation, interaction forces) and
sampled references (for example the EMG-derived one of :mod:`rehabgp.emg`)."""

from __future__ import annotations

import math

import numpy as np

from rehabgp._validation import as_array, check_int, check_real

__all__ = ["MultiSine", "SampledReference", "design_excitation", "envelope_coverage",
           "paper_reference"]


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


def design_excitation(q_max, qd_max, omega_band=(1.0, 8.0), n_tones: int = 6,
                      period: float = 20.0, centre=(0.0, 0.0), seed: int = 0,
                      n_trials: int = 16) -> MultiSine:
    """A persistently exciting random-phase multi-sine that fills a joint envelope exactly.

    Each joint gets ``n_tones`` harmonics of ``2 pi / period`` inside ``omega_band``; the two
    joints use interleaved harmonics, so they are uncorrelated over a period and every tone
    excites one joint only. Because every frequency is a harmonic, the signal repeats with
    ``period``: its maxima over one period are its maxima for ever. Per joint the amplitudes are
    ``a_k = c omega_k^-gamma``; ``gamma`` is solved (bisection) so that the ratio
    ``max |qd| / max |q - centre|`` equals ``qd_max / q_max``, then ``c`` so that
    ``max |q - centre| = q_max``: both bounds are met exactly (to the 1e-4 relative resolution
    of the time grid). Among ``n_trials`` seeded random phase sets the one with the lowest crest
    factor (peak over RMS of q) is kept, so the signal spends more of its time near the bounds.

    How to choose it: ``q_max`` and ``qd_max`` are the range of motion and the speed the
    exercises will need (the GP is trusted only inside them); the band should contain the
    exercises' frequencies and must satisfy ``omega_lo < qd_max / q_max < omega_hi`` per joint
    (a pure tone of frequency w has qd_max / q_max = w); more tones excite more directions of
    the (q, qd) space; the identification run should last at least one ``period``.

    Parameters
    ----------
    q_max, qd_max : array_like, shape (2,)
        Half-range of each joint angle about ``centre`` (rad) and maximum rate (rad/s), > 0.
    omega_band : (float, float)
        Lowest and highest angular frequency in rad/s, ``0 < lo < hi``.
    n_tones : int
        Tones per joint (>= 2).
    period : float
        Period of the signal in s; the harmonics are multiples of ``2 pi / period``.
    centre : array_like, shape (2,)
        Centre of the envelope (rad).
    seed : int
        Seed of the random phases; the same arguments give the same signal.
    n_trials : int
        Random phase sets tried for the crest factor (>= 1).

    Returns
    -------
    MultiSine
    """
    q_max = as_array("q_max", q_max, shape=(2,))
    qd_max = as_array("qd_max", qd_max, shape=(2,))
    if np.any(q_max <= 0) or np.any(qd_max <= 0):
        raise ValueError(f"q_max and qd_max must be > 0, got {q_max.tolist()}, "
                         f"{qd_max.tolist()}")
    band = as_array("omega_band", omega_band, shape=(2,))
    if not 0 < band[0] < band[1]:
        raise ValueError(f"omega_band must be (lo, hi) with 0 < lo < hi, got {band.tolist()}")
    n_tones = check_int("n_tones", n_tones, low=2)
    period = check_real("period", period, low=0.0, low_inclusive=False)
    centre = as_array("centre", centre, shape=(2,))
    seed = check_int("seed", seed, low=0)
    n_trials = check_int("n_trials", n_trials, low=1)
    w0 = 2 * np.pi / period
    harmonics = np.arange(math.ceil(band[0] / w0 - 1e-9), math.floor(band[1] / w0 + 1e-9) + 1)
    if harmonics.size < 2 * n_tones:
        raise ValueError(f"omega_band {band.tolist()} rad/s holds {harmonics.size} harmonics "
                         f"of 2 pi / period = {w0:.4g} rad/s, fewer than 2 n_tones = "
                         f"{2 * n_tones}; widen the band, lengthen period or use fewer tones")
    # 2 n_tones harmonics spread over the band (log-spaced), interleaved between the joints
    pick = np.unique(np.round(np.geomspace(harmonics[0], harmonics[-1], 2 * n_tones)))
    if pick.size < 2 * n_tones:  # a narrow band: evenly spaced instead
        pick = harmonics[np.round(np.linspace(0, harmonics.size - 1, 2 * n_tones)).astype(int)]
    omega = (pick * w0).reshape(n_tones, 2).T.copy()
    # 500 points per period of the fastest tone: a sampled peak is within 2e-5 of the true one
    t = np.linspace(0.0, period, math.ceil(period * band[1] / (2 * np.pi) * 500),
                    endpoint=False)
    rng = np.random.default_rng(seed)
    amp, phase = np.zeros((2, n_tones)), np.zeros((2, n_tones))
    for j in range(2):
        ratio = qd_max[j] / q_max[j]
        if not omega[j, 0] < ratio < omega[j, -1]:
            raise ValueError(f"joint {j + 1}: qd_max / q_max = {ratio:.4g} rad/s must lie "
                             f"strictly between its lowest and highest tone "
                             f"({omega[j, 0]:.4g}, {omega[j, -1]:.4g} rad/s); move omega_band")
        flat = 1.0 / omega[j]  # a flat velocity spectrum for choosing the phases
        trials = rng.uniform(0.0, 2 * np.pi, size=(n_trials, n_tones))
        crest = []
        for ph in trials:
            y = np.sin(omega[j][None] * t[:, None] + ph[None]) @ flat
            crest.append(np.max(np.abs(y)) / np.sqrt(np.mean(y**2)))
        phase[j] = trials[int(np.argmin(crest))]
        arg = omega[j][None] * t[:, None] + phase[j][None]
        sin, cos_w = np.sin(arg), np.cos(arg) * omega[j][None]

        def peaks(a, sin=sin, cos_w=cos_w):
            return float(np.max(np.abs(sin @ a))), float(np.max(np.abs(cos_w @ a)))

        def excess(gamma, j=j, ratio=ratio, peaks=peaks):
            m_q, m_qd = peaks(omega[j] ** -gamma)
            return m_qd / m_q - ratio

        lo, hi = -20.0, 20.0  # ratio -> highest tone as gamma -> -inf, lowest as +inf
        if not excess(lo) > 0 > excess(hi):
            raise ValueError(f"joint {j + 1}: cannot reach qd_max / q_max = {ratio:.4g} rad/s "
                             f"with tones {omega[j].tolist()}")
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if excess(mid) > 0 else (lo, mid)
        a = omega[j] ** -(0.5 * (lo + hi))
        amp[j] = a * q_max[j] / peaks(a)[0]
    return MultiSine(amplitude=amp, omega=omega, phase=phase, offset=centre)


def envelope_coverage(q, qd, q_max, qd_max, centre=(0.0, 0.0), bins: int = 10) -> np.ndarray:
    """Fraction of a joint envelope a trajectory visits, per joint.

    The box ``|q - centre| <= q_max``, ``|qd| <= qd_max`` of each joint is cut into
    ``bins x bins`` cells; a cell counts when it lies inside the inscribed ellipse (the part of
    the box that a signal bounded in q and qd can reach at all: a sinusoid at its peak angle
    has zero rate) and at least one sample falls in it.

    Parameters
    ----------
    q, qd : array_like, shape (n, 2)
        Joint angles (rad) and rates (rad/s) along the trajectory.
    q_max, qd_max, centre : array_like, shape (2,)
        The envelope, as in :func:`design_excitation`.
    bins : int
        Cells per axis (>= 2).

    Returns
    -------
    ndarray, shape (2,)
        Visited fraction of the cells inside the ellipse, per joint.
    """
    q = as_array("q", q, shape=(None, 2))
    qd = as_array("qd", qd, shape=q.shape)
    q_max = as_array("q_max", q_max, shape=(2,))
    qd_max = as_array("qd_max", qd_max, shape=(2,))
    centre = as_array("centre", centre, shape=(2,))
    bins = check_int("bins", bins, low=2)
    edges = np.linspace(-1.0, 1.0, bins + 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    inside = (mid[:, None] ** 2 + mid[None, :] ** 2) <= 1.0
    out = np.zeros(2)
    for j in range(2):
        u = (q[:, j] - centre[j]) / q_max[j]
        v = qd[:, j] / qd_max[j]
        hist, _, _ = np.histogram2d(u, v, bins=[edges, edges])
        out[j] = float(np.mean(hist[inside] > 0))
    return out
