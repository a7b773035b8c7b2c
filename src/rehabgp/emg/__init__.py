"""EMG front end (paper section 4.4, SPEC section 10): synthetic EMG, envelope, activation
dynamics, the calibrated transformer to a desired knee angle, and the EMG-driven reference."""

from rehabgp.emg.processing import (
    EMGRecording,
    activation_dynamics,
    envelope,
    mvc_level,
    read_emg_csv,
    synthesize_emg,
)
from rehabgp.emg.transformer import (
    EMGPipeline,
    EMGReference,
    EMGTransformer,
    emg_reference,
    synthetic_trials,
)

__all__ = [
    "EMGPipeline",
    "EMGRecording",
    "EMGReference",
    "EMGTransformer",
    "activation_dynamics",
    "emg_reference",
    "envelope",
    "mvc_level",
    "read_emg_csv",
    "synthesize_emg",
    "synthetic_trials",
]
