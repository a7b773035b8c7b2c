"""Constant physical parameters of the 2-DoF knee rehabilitation robot (SPEC section 1)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from rehabgp._validation import check_real

__all__ = ["RobotParams"]

# Winter, D. A., "Biomechanics and Motor Control of Human Movement", 4th ed. (2009), Table 4.1:
# segment mass as a fraction of body mass, centre of mass from the proximal joint as a fraction
# of segment length, radius of gyration about the centre of mass as a fraction of segment length.
_WINTER_THIGH = (0.100, 0.433, 0.323)
_WINTER_LEG_AND_FOOT = (0.061, 0.606, 0.416)

# Indices into the packed model vector used by the compiled kernels (see ``packed``).
PACKED_SIZE = 8

#: plausibility bounds of a knee robot with a leg attached, by the parameter's first letter:
#: masses up to 1000 kg (a leg is about 10 kg), lengths up to 10 m (about 0.4 m), inertias up
#: to 10^4 kg m^2 (about 0.1) and g up to 100 m/s^2. They catch wrong units (g for kg, mm for
#: m) and corrupt values (1e300), which would otherwise give torques of 1e299 N m.
PLAUSIBLE = {"m": 1e3, "l": 10.0, "I": 1e4, "g": 100.0}


@dataclass(frozen=True)
class RobotParams:
    """Frozen, validated physical parameters of the two-link robot with the leg attached.

    Parameters
    ----------
    m1, m2 : float
        Link masses in kg (> 0). Link 1 is the thigh segment, link 2 the shank.
    l1, l2 : float
        Link lengths in m (> 0).
    lc1, lc2 : float
        Distance of each link's centre of mass from its proximal joint in m, ``0 <= lc_i <= l_i``.
    I1, I2 : float
        Moment of inertia of each link about its centre of mass, out of the plane, in kg m^2 (> 0).
    g : float, default 9.81
        Gravitational acceleration in m/s^2 (>= 0), acting along -y.

    Notes
    -----
    Every value must also be plausible in SI units (:data:`PLAUSIBLE`: masses up to 1000 kg,
    lengths up to 10 m, inertias up to 10^4 kg m^2, g up to 100 m/s^2).

    Instances are immutable; use :meth:`replace` to derive a perturbed copy (for example a true
    plant that differs from the controller's nominal model).
    """

    m1: float
    m2: float
    l1: float
    l2: float
    lc1: float
    lc2: float
    I1: float
    I2: float
    g: float = 9.81

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            low_inclusive = f.name in ("lc1", "lc2", "g")
            x = check_real(f.name, value, low=0.0, low_inclusive=low_inclusive)
            high = PLAUSIBLE[f.name[0]]
            if x > high:
                raise ValueError(f"{f.name} must be at most {high:g} (a plausible value for a "
                                 f"knee robot in SI units: kg, m, kg m^2, m/s^2), got {x!r}")
            object.__setattr__(self, f.name, x)
        for i in (1, 2):
            lc, l_ = getattr(self, f"lc{i}"), getattr(self, f"l{i}")
            if lc > l_:
                raise ValueError(f"lc{i} must satisfy 0 <= lc{i} <= l{i} = {l_}, got {lc}")

    @classmethod
    def default(cls) -> RobotParams:
        """Human leg of a 75 kg subject (0.42 m thigh, 0.43 m shank) from Winter's tables.

        Link 1 carries the thigh: m1 = 0.100 * 75 kg, lc1 = 0.433 * l1, radius of gyration
        0.323 * l1. Link 2 carries leg and foot together: m2 = 0.061 * 75 kg, lc2 = 0.606 * l2,
        radius of gyration 0.416 * l2. Inertias are m * (k * l)^2 about the centre of mass.
        The robot's own link masses are neglected (SPEC section 7).
        """
        return cls.from_anthropometry(body_mass=75.0, thigh_length=0.42, leg_length=0.43)

    @classmethod
    def from_anthropometry(
        cls, body_mass: float, thigh_length: float, leg_length: float, g: float = 9.81
    ) -> RobotParams:
        """Build parameters for a subject from Winter's segment fractions.

        Parameters
        ----------
        body_mass : float
            Body mass in kg (> 0).
        thigh_length, leg_length : float
            Segment lengths in m (> 0): hip to knee, and knee to ankle.
        g : float, default 9.81
            Gravitational acceleration in m/s^2.
        """
        body_mass = check_real("body_mass", body_mass, low=0.0, low_inclusive=False)
        thigh_length = check_real("thigh_length", thigh_length, low=0.0, low_inclusive=False)
        leg_length = check_real("leg_length", leg_length, low=0.0, low_inclusive=False)
        (f1, c1, k1), (f2, c2, k2) = _WINTER_THIGH, _WINTER_LEG_AND_FOOT
        m1, m2 = f1 * body_mass, f2 * body_mass
        return cls(
            m1=m1,
            m2=m2,
            l1=thigh_length,
            l2=leg_length,
            lc1=c1 * thigh_length,
            lc2=c2 * leg_length,
            I1=m1 * (k1 * thigh_length) ** 2,
            I2=m2 * (k2 * leg_length) ** 2,
            g=g,
        )

    @classmethod
    def coerce(cls, value, name: str = "params") -> RobotParams:
        """``value`` itself if it is a RobotParams, the default preset if it is None."""
        if value is None:
            return cls.default()
        if not isinstance(value, cls):
            raise TypeError(f"{name} must be a RobotParams, got {type(value).__name__}")
        return value

    def replace(self, **changes: float) -> RobotParams:
        """Return a validated copy with some fields changed."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ValueError(
                f"unknown RobotParams field(s) {sorted(unknown)}; known: "
                f"{[f.name for f in dataclasses.fields(self)]}"
            )
        return dataclasses.replace(self, **changes)

    def scaled(self, factor: float) -> RobotParams:
        """Copy with masses and inertias multiplied by ``factor`` (a simple model mismatch)."""
        factor = check_real("factor", factor, low=0.0, low_inclusive=False)
        return self.replace(
            m1=self.m1 * factor, m2=self.m2 * factor, I1=self.I1 * factor, I2=self.I2 * factor
        )

    def theta(self) -> np.ndarray:
        """Base dynamic parameters of the linear parameterisation (eq. 2), shape (5,).

        ``[m1 lc1^2 + m2 l1^2 + I1, m2 lc2^2 + I2, m2 l1 lc2, m1 lc1 + m2 l1, m2 lc2]`` in
        kg m^2, kg m^2, kg m^2, kg m, kg m.
        """
        return np.array(
            [
                self.m1 * self.lc1**2 + self.m2 * self.l1**2 + self.I1,
                self.m2 * self.lc2**2 + self.I2,
                self.m2 * self.l1 * self.lc2,
                self.m1 * self.lc1 + self.m2 * self.l1,
                self.m2 * self.lc2,
            ]
        )

    def packed(self) -> np.ndarray:
        """Model vector for the compiled kernels: ``[theta (5), g, l1, l2]``, shape (8,)."""
        return np.concatenate([self.theta(), [self.g, self.l1, self.l2]])

    def to_dict(self) -> dict[str, float]:
        """Plain dictionary of the fields (JSON-serialisable)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> RobotParams:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        if not isinstance(data, dict):
            raise TypeError(f"RobotParams data must be a dict, got {type(data).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = set(data) - set(names)
        if unknown:
            raise ValueError(f"unknown RobotParams field(s) {sorted(unknown)}; known: {names}")
        missing = [n for n in names if n not in data and n != "g"]
        if missing:
            raise ValueError(f"RobotParams is missing field(s) {missing}")
        return cls(**data)

    def __repr__(self) -> str:
        body = ", ".join(
            f"{f.name}={_short(getattr(self, f.name))}" for f in dataclasses.fields(self)
        )
        return f"RobotParams({body})"


def _short(x: float) -> str:
    return f"{x:.6g}" if math.isfinite(x) else str(x)
