"""Surface-EMG signals: a synthetic generator, the standard pre-processing, activation dynamics
and a CSV reader (SPEC section 10).

Processing chain (e.g. Merletti & Parker, *Electromyography*, 2004; De Luca 1997): band-pass
about 20-450 Hz (Butterworth, 4th order), full-wave rectification, low-pass of a few Hz for the
linear envelope (Butterworth, 2nd order), normalisation by the envelope of a maximum voluntary
contraction (MVC). The envelope drives first-order activation dynamics with an activation time
constant of 10-20 ms and a deactivation time constant of 40-60 ms (Zajac 1989).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import signal

from rehabgp._validation import as_array, check_int, check_real, describe

__all__ = [
    "EMGRecording",
    "activation_dynamics",
    "envelope",
    "mvc_level",
    "read_emg_csv",
    "synthesize_emg",
]

#: expected mean of |x| for a unit-variance Gaussian x: the envelope of activation a is a * this
RECTIFIED_GAUSSIAN_MEAN = math.sqrt(2.0 / math.pi)


def _rate(fs) -> float:
    fs = check_real("fs", fs, low=0.0, low_inclusive=False)
    return fs


def _band(band, fs: float) -> tuple[float, float]:
    lo, hi = as_array("band", band, shape=(2,))
    if not 0 < lo < hi < fs / 2:
        raise ValueError(f"band must satisfy 0 < low < high < fs / 2 = {fs / 2:g} Hz, got "
                         f"{[float(lo), float(hi)]}")
    return float(lo), float(hi)


def synthesize_emg(activation, fs: float = 2000.0, *, seed: int = 0, amplitude: float = 1.0,
                   band=(20.0, 450.0), noise_floor: float = 0.01) -> np.ndarray:
    """Synthetic surface EMG: band-limited Gaussian noise whose amplitude follows an activation.

    ``emg = amplitude * a(t) * n1(t) + noise_floor * amplitude * n2(t)`` with ``n1, n2``
    independent unit-variance Gaussian noise band-limited to ``band`` (4th-order Butterworth,
    zero phase), so the rectified signal's mean is ``amplitude * a * sqrt(2 / pi)``: the
    envelope's relation to the activation is known.

    Parameters
    ----------
    activation : array_like, shape (n,) or (n, c)
        Activation in [0, 1] at each sample (one column per channel).
    fs : float
        Sampling rate in Hz (surface EMG: 1-2 kHz).
    seed : int
        Seed of the noise.
    amplitude : float
        EMG standard deviation at full activation, in the unit of the signal (e.g. mV).
    band : (2,)
        Pass band of the noise in Hz.
    noise_floor : float
        Standard deviation of the activation-independent noise, relative to ``amplitude``.

    Returns
    -------
    ndarray, the shape of ``activation``
    """
    a = as_array("activation", activation, ndim=(1, 2))
    if np.any(a < 0) or np.any(a > 1):
        raise ValueError("activation must lie in [0, 1]")
    fs = _rate(fs)
    sos = signal.butter(4, _band(band, fs), btype="bandpass", fs=fs, output="sos")
    amplitude = check_real("amplitude", amplitude, low=0.0, low_inclusive=False)
    noise_floor = check_real("noise_floor", noise_floor, low=0.0)
    rng = np.random.default_rng(check_int("seed", seed, low=0))
    n = rng.standard_normal((2, *a.shape))
    n = signal.sosfiltfilt(sos, n, axis=1)
    n /= n.std(axis=1, keepdims=True)
    return amplitude * (a * n[0] + noise_floor * n[1])


def envelope(emg, fs: float, *, band=(20.0, 450.0), cutoff: float = 4.0, mvc=None,
             zero_phase: bool = True) -> np.ndarray:
    """Linear envelope of raw EMG: band-pass, full-wave rectification, low-pass, MVC scaling.

    Parameters
    ----------
    emg : array_like, shape (n,) or (n, c)
        Raw EMG, one column per channel.
    fs : float
        Sampling rate in Hz.
    band : (2,)
        Band-pass in Hz (4th-order Butterworth).
    cutoff : float
        Low-pass cut-off of the envelope in Hz (2nd-order Butterworth).
    mvc : float or array_like (c,), optional
        Envelope level of a maximum voluntary contraction per channel (:func:`mvc_level`); the
        envelope is divided by it (then 1 = MVC). Raw units when omitted.
    zero_phase : bool
        Filter forwards and backwards (no lag; an offline trial) or causally (as in real time).

    Returns
    -------
    ndarray, the shape of ``emg``, >= 0
    """
    x = as_array("emg", emg, ndim=(1, 2))
    fs = _rate(fs)
    cutoff = check_real("cutoff", cutoff, low=0.0, low_inclusive=False, high=fs / 2,
                        high_inclusive=False)
    if x.shape[0] < 64:
        raise ValueError(f"emg needs at least 64 samples, got {x.shape[0]}")
    filt = signal.sosfiltfilt if zero_phase else signal.sosfilt
    bp = signal.butter(4, _band(band, fs), btype="bandpass", fs=fs, output="sos")
    lp = signal.butter(2, cutoff, btype="lowpass", fs=fs, output="sos")
    env = np.maximum(filt(lp, np.abs(filt(bp, x, axis=0)), axis=0), 0.0)
    if mvc is not None:
        level = np.broadcast_to(as_array("mvc", mvc, ndim=(0, 1)), env.shape[1:])
        if np.any(level <= 0):
            raise ValueError(f"mvc must be > 0, got {np.asarray(mvc).tolist()}")
        env = env / level
    return env


def mvc_level(emg_mvc, fs: float, **options) -> np.ndarray:
    """Envelope level of a maximum-voluntary-contraction trial: the median of its envelope
    (:func:`envelope` with the same ``options``), per channel."""
    return np.median(envelope(emg_mvc, fs, **options), axis=0)


def activation_dynamics(u, fs: float, *, tau_act: float = 0.015,
                        tau_deact: float = 0.05) -> np.ndarray:
    """First-order activation dynamics from neural excitation ``u`` (the normalised envelope).

    ``da/dt = (u - a) / tau`` with ``tau = tau_act`` while ``u > a`` (activation) and
    ``tau_deact`` otherwise (Zajac 1989: 10-20 ms and 40-60 ms), integrated exactly over each
    sample for ``u`` held; ``u`` is clipped to [0, 1] and ``a(0) = u(0)``.

    Parameters
    ----------
    u : array_like, shape (n,) or (n, c)
    fs : float
        Sampling rate in Hz.
    tau_act, tau_deact : float
        Time constants in s (> 0).
    """
    x = np.clip(as_array("u", u, ndim=(1, 2)), 0.0, 1.0)
    fs = _rate(fs)
    ka = 1.0 - math.exp(-1.0 / (fs * check_real("tau_act", tau_act, low=0.0,
                                                low_inclusive=False)))
    kd = 1.0 - math.exp(-1.0 / (fs * check_real("tau_deact", tau_deact, low=0.0,
                                                low_inclusive=False)))
    a = np.empty_like(x)
    a[0] = x[0]
    for k in range(1, x.shape[0]):
        du = x[k] - a[k - 1]
        a[k] = a[k - 1] + np.where(du > 0, ka, kd) * du
    return a


@dataclass(frozen=True, eq=False)
class EMGRecording:
    """A two-channel (knee flexor, knee extensor) EMG recording.

    Attributes
    ----------
    fs : float
        Sampling rate in Hz.
    emg : ndarray, shape (n, 2)
        Raw EMG, columns flexor and extensor.
    knee : ndarray, shape (n,) or None
        Knee flexion in rad (``-q2``) recorded with it, for a calibration trial.
    """

    fs: float
    emg: np.ndarray
    knee: np.ndarray | None = None

    @property
    def t(self) -> np.ndarray:
        """Sample times in s, from 0."""
        return np.arange(self.emg.shape[0]) / self.fs


#: columns of an EMG CSV file (``knee`` only in a calibration trial)
CSV_COLUMNS = ("t", "flexor", "extensor", "knee")


def read_emg_csv(path: str | Path) -> EMGRecording:
    """Read a recording from CSV.

    The file has a header row naming the columns ``t`` (time in s, uniformly spaced),
    ``flexor`` and ``extensor`` (raw EMG of the knee flexors and extensors, any one unit such as
    mV) and, for a calibration trial, ``knee`` (knee flexion in rad, 0 = extended). The sampling
    rate is ``1 / dt`` of the ``t`` column and must exceed 900 Hz (the 450 Hz band edge).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such EMG file")
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader, [])]
        rows = [r for r in reader if r]
    missing = [c for c in CSV_COLUMNS[:3] if c not in header]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; the header must name "
                         f"t, flexor, extensor (and knee for a calibration trial), got {header}")
    try:
        data = np.array(rows, dtype=float)
    except ValueError as exc:
        raise ValueError(f"{path}: not numeric ({exc})") from None
    if data.ndim != 2 or data.shape[1] != len(header) or data.shape[0] < 64:
        raise ValueError(f"{path}: needs at least 64 complete rows of {len(header)} values, "
                         f"got {describe(data)}")
    col = {name: data[:, header.index(name)] for name in CSV_COLUMNS if name in header}
    step = np.diff(col["t"])
    if np.any(step <= 0) or np.ptp(step) > 1e-3 * step.mean():
        raise ValueError(f"{path}: column t must be uniformly spaced and increasing")
    fs = 1.0 / step.mean()
    if fs <= 900.0:
        raise ValueError(f"{path}: sampling rate {fs:.1f} Hz is too low for the 20-450 Hz "
                         f"band (needs > 900 Hz)")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{path}: contains non-finite values")
    emg = np.stack([col["flexor"], col["extensor"]], axis=1)
    return EMGRecording(float(fs), emg, col.get("knee"))
