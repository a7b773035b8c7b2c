"""The paper's "transformer" (section 4.4): processed EMG -> desired knee angle, and the
EMG-driven reference the controller tracks (SPEC section 10).

Model (:class:`EMGTransformer`): a regularised linear map from the flexor and extensor
activations to the knee flexion angle, followed by a low-pass::

    theta_hat = LP( w0 + w_f a_f + w_e a_e )      (rad of knee flexion, -q2)

fitted by ridge regression (the intercept unpenalised) on a calibration trial that records the
activations together with a known movement; the low-pass (2nd-order Butterworth) is applied to
the features in the fit, so the fitted map is the one used in prediction. ``fit_stats`` reports
the fit's R^2, RMSE (rad) and the number of samples.

:func:`emg_reference` chains it all: EMG -> envelope -> activation dynamics -> transformer ->
:class:`~rehabgp.signals.SampledReference` ``q_d = [hip, -theta_hat]``.
:func:`synthetic_trials` makes the calibration and exercise recordings of a synthetic subject
whose flexor activation rises with the intended knee flexion and extensor activation with the
intended extension.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
from scipy import signal

from rehabgp._validation import as_array, check_int, check_real, describe
from rehabgp.emg.processing import (
    RECTIFIED_GAUSSIAN_MEAN,
    EMGRecording,
    activation_dynamics,
    envelope,
    synthesize_emg,
)
from rehabgp.signals import SampledReference

__all__ = ["EMGPipeline", "EMGReference", "EMGTransformer", "emg_reference", "synthetic_trials"]


class EMGTransformer:
    """Calibrated map from flexor/extensor activations to knee flexion (rad).

    Parameters
    ----------
    ridge : float
        Ridge penalty on the two activation weights, relative to the number of samples (>= 0).
    cutoff : float
        Low-pass cut-off of the output in Hz (> 0).
    zero_phase : bool
        Zero-phase (offline) or causal low-pass.
    """

    def __init__(self, ridge: float = 1e-3, cutoff: float = 2.0, zero_phase: bool = True) -> None:
        self.ridge = check_real("ridge", ridge, low=0.0)
        self.cutoff = check_real("cutoff", cutoff, low=0.0, low_inclusive=False)
        if not isinstance(zero_phase, bool):
            raise TypeError(f"zero_phase must be true or false, got {describe(zero_phase)}")
        self.zero_phase = zero_phase
        self.weights: np.ndarray | None = None
        self.fit_stats: dict | None = None

    def _features(self, activation, fs: float) -> np.ndarray:
        a = as_array("activation", activation, shape=(None, 2))
        fs = check_real("fs", fs, low=2 * self.cutoff, low_inclusive=False)
        sos = signal.butter(2, self.cutoff, btype="lowpass", fs=fs, output="sos")
        filt = signal.sosfiltfilt if self.zero_phase else signal.sosfilt
        lp = filt(sos, a, axis=0) if a.shape[0] > 15 else a
        return np.column_stack([np.ones(a.shape[0]), lp])

    def fit(self, activation, knee, fs: float) -> EMGTransformer:
        """Fit on a calibration trial: activations (n, 2) and the knee flexion (n,) in rad."""
        X = self._features(activation, fs)
        y = as_array("knee", knee, shape=(X.shape[0],))
        n = X.shape[0]
        pen = np.diag([0.0, 1.0, 1.0]) * self.ridge * n
        self.weights = np.linalg.solve(X.T @ X + pen, X.T @ y)
        resid = y - X @ self.weights
        ss = float(np.sum((y - y.mean()) ** 2))
        self.fit_stats = {"r2": 1.0 - float(resid @ resid) / ss if ss > 0 else float("nan"),
                          "rmse": float(np.sqrt(np.mean(resid**2))), "n_samples": int(n),
                          "weights": self.weights.tolist()}
        return self

    def predict(self, activation, fs: float) -> np.ndarray:
        """Knee flexion in rad from activations (n, 2) sampled at ``fs`` Hz."""
        if self.weights is None:
            raise ValueError("the transformer must be fitted (fit) before predict")
        return self._features(activation, fs) @ self.weights


@dataclass(frozen=True)
class EMGPipeline:
    """Settings of the EMG front end (the keys of ``[reference.emg]``).

    Attributes
    ----------
    band : (2,)
        Band-pass in Hz. ``envelope_cutoff``: envelope low-pass in Hz.
    tau_act, tau_deact : float
        Activation dynamics time constants in s.
    transformer_cutoff, ridge : float
        Of :class:`EMGTransformer`.
    zero_phase : bool
        Offline (zero-phase) filtering throughout, or causal.
    hip : float
        Hip reference q1_d in rad (held while the knee follows the EMG).
    reference_rate : float
        Rate in Hz at which the derived angle is sampled into the spline reference.
    """

    band: tuple = (20.0, 450.0)
    envelope_cutoff: float = 4.0
    tau_act: float = 0.015
    tau_deact: float = 0.05
    transformer_cutoff: float = 2.0
    ridge: float = 1e-3
    zero_phase: bool = True
    hip: float = 0.0
    reference_rate: float = 100.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "band", tuple(as_array("band", self.band, shape=(2,))))
        for name in ("envelope_cutoff", "tau_act", "tau_deact", "transformer_cutoff",
                     "reference_rate"):
            object.__setattr__(self, name, check_real(name, getattr(self, name), low=0.0,
                                                      low_inclusive=False))
        object.__setattr__(self, "ridge", check_real("ridge", self.ridge, low=0.0))
        object.__setattr__(self, "hip", check_real("hip", self.hip))
        if not isinstance(self.zero_phase, bool):
            raise TypeError(f"zero_phase must be true or false, got {describe(self.zero_phase)}")

    def activation(self, rec: EMGRecording, mvc) -> np.ndarray:
        """EMG -> normalised envelope -> activation (n, 2)."""
        env = envelope(rec.emg, rec.fs, band=self.band, cutoff=self.envelope_cutoff, mvc=mvc,
                       zero_phase=self.zero_phase)
        return activation_dynamics(env, rec.fs, tau_act=self.tau_act, tau_deact=self.tau_deact)


@dataclass(eq=False)
class EMGReference:
    """Everything the EMG front end derived for one exercise trial.

    ``t`` (s), ``emg`` (n, 2) raw, ``envelope`` and ``activation`` (n, 2, MVC-normalised),
    ``knee`` the derived knee flexion (rad), ``reference`` the controller's
    :class:`SampledReference`, ``calibration`` the transformer's fit statistics, ``intended`` the
    intended knee flexion when known (synthetic trial), and ``fs`` in Hz.
    """

    t: np.ndarray
    fs: float
    emg: np.ndarray
    envelope: np.ndarray
    activation: np.ndarray
    knee: np.ndarray
    reference: SampledReference
    calibration: dict
    intended: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def tracking_of_intent(self, after: float = 0.5) -> dict | None:
        """RMS and max error (rad) of the derived knee flexion against the intended one after
        ``after`` s (None when the intent is unknown)."""
        if self.intended is None:
            return None
        late = self.t >= after
        err = self.knee[late] - self.intended[late]
        return {"rms": float(np.sqrt(np.mean(err**2))), "max": float(np.max(np.abs(err)))}


def emg_reference(trial: EMGRecording, calibration: EMGRecording, *, mvc=None,
                  pipeline: EMGPipeline | None = None, intended=None) -> EMGReference:
    """Derive the knee reference from an exercise trial with a transformer calibrated on
    ``calibration`` (which must carry ``knee``).

    Parameters
    ----------
    trial, calibration : EMGRecording
        Exercise and calibration recordings (same channels and units).
    mvc : float or (2,), optional
        MVC envelope level per channel (:func:`~rehabgp.emg.mvc_level`); by default the 99th
        percentile of the calibration trial's envelope (the trial spans the range of motion).
    pipeline : EMGPipeline, optional
        Processing settings.
    intended : array_like (n,), optional
        The intended knee flexion of the trial, if known
        (:meth:`EMGReference.tracking_of_intent`).
    """
    pipeline = EMGPipeline() if pipeline is None else pipeline
    for name, rec in (("trial", trial), ("calibration", calibration)):
        if not isinstance(rec, EMGRecording):
            raise TypeError(f"{name} must be an EMGRecording, got {describe(rec)}")
    if calibration.knee is None:
        raise ValueError("calibration must record the knee angle (column knee)")
    if mvc is None:
        env = envelope(calibration.emg, calibration.fs, band=pipeline.band,
                       cutoff=pipeline.envelope_cutoff, zero_phase=pipeline.zero_phase)
        mvc = np.percentile(env, 99, axis=0)
    tr = EMGTransformer(pipeline.ridge, pipeline.transformer_cutoff, pipeline.zero_phase)
    tr.fit(pipeline.activation(calibration, mvc), calibration.knee, calibration.fs)
    env = envelope(trial.emg, trial.fs, band=pipeline.band, cutoff=pipeline.envelope_cutoff,
                   mvc=mvc, zero_phase=pipeline.zero_phase)
    act = activation_dynamics(env, trial.fs, tau_act=pipeline.tau_act,
                              tau_deact=pipeline.tau_deact)
    knee = tr.predict(act, trial.fs)
    t = trial.t
    every = max(1, round(trial.fs / pipeline.reference_rate))
    ts = t[::every]
    ref = SampledReference(ts, np.column_stack([np.full(ts.size, pipeline.hip),
                                                -knee[::every]]))
    intended = None if intended is None else as_array("intended", intended, shape=(t.size,))
    return EMGReference(t, trial.fs, trial.emg, env, act, knee, ref, tr.fit_stats, intended,
                        {"mvc": np.broadcast_to(mvc, (2,)).tolist()})


def _subject_activation(knee, flexion):
    lo, hi = flexion
    s = np.clip((knee - lo) / (hi - lo), 0.0, 1.0)
    return np.column_stack([0.05 + 0.55 * s, 0.05 + 0.55 * (1.0 - s)])


def synthetic_trials(T: float = 20.0, fs: float = 2000.0, *, seed: int = 0,
                     flexion=(0.35, 1.4), period: float = 5.0,
                     calibration_T: float = 20.0):
    """Calibration and exercise recordings of a synthetic subject, and the exercise intent.

    The intended knee flexion moves smoothly between ``flexion[0]`` and ``flexion[1]`` rad:
    a raised-cosine cycle of ``period`` s in the exercise trial (``T`` s) and a slow sweep
    (period ``calibration_T / 2``) in the calibration trial. The subject's activations are
    ``a_f = 0.05 + 0.55 s`` and ``a_e = 0.05 + 0.55 (1 - s)`` with ``s`` the normalised
    flexion; the EMG is :func:`~rehabgp.emg.synthesize_emg` of them (seeds ``seed`` and
    ``seed + 1``), scaled so that the MVC level is 1 (amplitude ``1 / sqrt(2 / pi)``).

    Returns
    -------
    trial, calibration : EMGRecording
    intended : ndarray (n,)
        The intended knee flexion of the exercise trial, rad.
    activation : ndarray (n, 2)
        The subject's true activations in the exercise trial.
    """
    T = check_real("T", T, low=0.0, low_inclusive=False)
    calibration_T = check_real("calibration_T", calibration_T, low=0.0, low_inclusive=False)
    period = check_real("period", period, low=0.0, low_inclusive=False)
    seed = check_int("seed", seed, low=0)
    lo, hi = (float(v) for v in as_array("flexion", flexion, shape=(2,)))
    if not 0.0 <= lo < hi:
        raise ValueError(f"flexion must satisfy 0 <= min < max (rad), got {[lo, hi]}")
    amp = 1.0 / RECTIFIED_GAUSSIAN_MEAN

    def record(knee, s):
        a = _subject_activation(knee, (lo, hi))
        return EMGRecording(float(fs), synthesize_emg(a, fs, seed=s, amplitude=amp), knee), a

    t = np.arange(round(T * fs)) / fs
    intended = lo + (hi - lo) * 0.5 * (1.0 - np.cos(2 * np.pi * t / period))
    tc = np.arange(round(calibration_T * fs)) / fs
    knee_c = lo + (hi - lo) * 0.5 * (1.0 - np.cos(4 * np.pi * tc / calibration_T))
    trial, act = record(intended, seed)
    calib, _ = record(knee_c, seed + 1)
    return EMGRecording(trial.fs, trial.emg), calib, intended, act


#: keys of [reference.emg] beyond those of EMGPipeline: the synthetic trial
SYNTHETIC_KEYS = ("T", "fs", "flexion", "period", "calibration_T")
#: keys of [reference.emg] that read recordings instead
CSV_KEYS = ("trial_csv", "calibration_csv", "mvc")


def pipeline_keys() -> tuple[str, ...]:
    """Every key ``[reference.emg]`` accepts."""
    return (*(f.name for f in fields(EMGPipeline)), *SYNTHETIC_KEYS, *CSV_KEYS)
