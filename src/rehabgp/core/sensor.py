"""Sensor model and safety envelopes of a simulation."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rehabgp._deprecation import deprecated_alias
from rehabgp._validation import as_array, check_real

__all__ = ["JointLimits", "Sensor"]


def _pair(name: str, value, *, low: float | None = None, allow_inf: bool = False) -> tuple:
    arr = np.broadcast_to(as_array(name, value, ndim=(0, 1), allow_nonfinite=True), (2,))
    out = tuple(check_real(f"{name}[{i}]", float(v), low=low, allow_inf=allow_inf)
                for i, v in enumerate(arr))
    return out


@dataclass(frozen=True)
class Sensor:
    """Joint sensors: additive Gaussian noise and quantisation of the measured state.

    The measurement is ``y = round((x + n) / r) * r`` per channel, with ``n ~ N(0, std^2)``
    drawn from the simulation's seeded generator, and no quantisation where ``r = 0``.

    Parameters
    ----------
    noise_q : float or (2,)
        Standard deviation of the angle noise in rad (>= 0).
    noise_qd : float or (2,)
        Standard deviation of the velocity noise in rad/s (>= 0).
    resolution_q : float or (2,)
        Encoder quantisation step in rad (>= 0; for example 2 pi / 4096 for a 12-bit encoder).
    resolution_qd : float or (2,)
        Quantisation step of the velocity signal in rad/s (>= 0).
    """

    noise_q: tuple = (0.0, 0.0)
    noise_qd: tuple = (0.0, 0.0)
    resolution_q: tuple = (0.0, 0.0)
    resolution_qd: tuple = (0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("noise_q", "noise_qd", "resolution_q", "resolution_qd"):
            object.__setattr__(self, name, _pair(name, getattr(self, name), low=0.0))

    @property
    def noisy(self) -> bool:
        """Whether any noise is drawn."""
        return any(v > 0 for v in self.noise_q + self.noise_qd)

    def std(self) -> np.ndarray:
        """Noise standard deviations ``[q1, q2, qd1, qd2]``."""
        return np.array(self.noise_q + self.noise_qd)

    def resolution(self) -> np.ndarray:
        """Quantisation steps ``[q1, q2, qd1, qd2]``."""
        return np.array(self.resolution_q + self.resolution_qd)

    def to_dict(self) -> dict:
        """JSON-serialisable description for metadata."""
        return {k: list(getattr(self, k)) for k in
                ("noise_q", "noise_qd", "resolution_q", "resolution_qd")}

    describe = deprecated_alias("to_dict", "0.5.0", method=True)  # the 0.1 name


@dataclass(frozen=True)
class JointLimits:
    """Envelope of admissible states; a run that leaves it stops with an error.

    The defaults are a numerical safety envelope, wider than a knee's range of motion, that
    catches a diverging simulation: |q_i| <= 2 pi rad and |qd_i| <= 50 rad/s.

    Parameters
    ----------
    q_min, q_max : float or (2,)
        Joint angle limits in rad.
    qd_max : float or (2,)
        Joint speed limit in rad/s (> 0).
    """

    q_min: tuple = (-2.0 * math.pi, -2.0 * math.pi)
    q_max: tuple = (2.0 * math.pi, 2.0 * math.pi)
    qd_max: tuple = (50.0, 50.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "q_min", _pair("q_min", self.q_min, allow_inf=True))
        object.__setattr__(self, "q_max", _pair("q_max", self.q_max, allow_inf=True))
        object.__setattr__(self, "qd_max", _pair("qd_max", self.qd_max, low=0.0,
                                                  allow_inf=True))
        for i in range(2):
            if not self.q_min[i] < self.q_max[i]:
                raise ValueError(
                    f"q_min[{i}] must be < q_max[{i}], got {self.q_min[i]} and {self.q_max[i]}"
                )

    def to_dict(self) -> dict:
        """JSON-serialisable description for metadata."""
        return {k: list(getattr(self, k)) for k in ("q_min", "q_max", "qd_max")}

    describe = deprecated_alias("to_dict", "0.5.0", method=True)  # the 0.1 name
