"""Knee-patient model: the physical content of the unknown dynamics h (SPEC section 9).

The patient adds joint torques to the robot; their sum ``tau_patient`` (hip = joint 1, knee =
joint 2, N m, positive in the direction of increasing ``q``) enters the plant as
``h = M_true(q)^-1 tau_patient``, with the *true* plant's inertia (so a ``[plant] mass_scale``
mismatch composes with it). Each term is a small validated object; :class:`PatientDynamics`
sums the terms it is given in one compiled kernel (:mod:`rehabgp.dynamics.patient_kernels`).

Angle conventions (see the kernels' module): knee flexion ``phi_K = -q2`` (0 = extended), hip
flexion ``phi_H = hip_offset + q1`` (seated patient, trunk upright, thigh horizontal at
``q1 = 0``: ``phi_H = 90 deg``).

Terms and sources:

- :class:`PassiveMoment`: Riener & Edrich, *Identification of passive elastic joint moments in
  the lower extremities*, J. Biomech. 32 (1999) 539-544: double-exponential moments with the
  coupling of the bi-articular muscles (knee moment depends on hip and ankle angles, hip moment
  on the knee angle), mean of ten healthy adults; plus viscous damping.
- :class:`StretchReflex`: velocity-dependent stretch reflex of the knee extensors, zero below a
  stretch-velocity threshold and proportional to the excess above it, optionally delayed and
  scaled by stretch, as in pendulum-test models of the spastic knee and stretch-reflex-threshold
  theory (Jobin & Levin, Dev. Med. Child Neurol. 42 (2000) 531-540).
- :class:`VoluntaryEffort`: net flexor-extensor torque ``g_e a_e - g_f a_f`` from muscle
  activations (for example from :mod:`rehabgp.emg`), or a torque profile.
- :class:`Fatigue`: three-compartment motor-unit model of Xia & Frey Law, J. Biomech. 41 (2008)
  3046-3052, scaling the voluntary activations.
- :class:`JointFriction`: the viscous and Coulomb friction of the ``friction`` scenario.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np

from rehabgp._validation import as_array, check_real, describe
from rehabgp.core.components import Dynamics, LoopContext
from rehabgp.dynamics import patient_kernels as PK
from rehabgp.robot.params import RobotParams
from rehabgp.signals import MultiSine

__all__ = [
    "RIENER_HIP",
    "RIENER_KNEE",
    "TERMS",
    "Fatigue",
    "JointFriction",
    "PassiveMoment",
    "PatientDynamics",
    "StretchReflex",
    "VoluntaryEffort",
    "patient",
]

#: Riener & Edrich (1999) knee moment (N m, flexion positive; angles in degrees):
#: (a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, d) of ``PK.passive_moments``
RIENER_KNEE = (1.800, -0.0352, -0.0460, 0.0217, -3.971, -0.0004, 0.0495, -0.0128,
               2.220, -0.150, -4.820)
#: Riener & Edrich (1999) hip moment: (e0, e1, e2, f0, f1, f2, g)
RIENER_HIP = (1.4655, -0.0034, -0.0750, 1.3403, -0.0226, 0.0305, 8.072)


def _pair(name: str, value, low: float = 0.0) -> tuple[float, float]:
    arr = np.broadcast_to(as_array(name, value, ndim=(0, 1)), (2,)) if np.ndim(value) == 0 \
        else as_array(name, value, shape=(2,))
    if np.any(arr < low):
        raise ValueError(f"{name} must be >= {low}, got {np.asarray(arr).tolist()}")
    return float(arr[0]), float(arr[1])


@dataclass(frozen=True)
class PassiveMoment:
    """Passive elastic joint moments (Riener & Edrich 1999) plus viscous damping.

    Parameters
    ----------
    scale : float
        Multiplies the published moments (>= 0); 1 is the mean healthy adult of the source
        (ten subjects, about 75 kg), > 1 a stiffer joint.
    damping : float or (2,)
        Viscous damping (hip, knee) in N m s/rad (>= 0); defaults 1.0 and 0.5, the order of
        pendulum-test estimates for the knee.
    hip : bool
        Include the hip moment ``M_H`` on joint 1 (the source gives it); the knee moment is
        always included.
    ankle_deg : float
        Ankle dorsiflexion in degrees (the ankle is not modelled; held at this angle).
    hip_offset_deg : float
        Hip flexion at ``q1 = 0`` in degrees (90: seated, trunk upright).
    knee, hip_coeffs : tuple
        The coefficients (:data:`RIENER_KNEE`, :data:`RIENER_HIP`).
    """

    scale: float = 1.0
    damping: tuple = (1.0, 0.5)
    hip: bool = True
    ankle_deg: float = 0.0
    hip_offset_deg: float = 90.0
    knee: tuple = RIENER_KNEE
    hip_coeffs: tuple = RIENER_HIP

    def __post_init__(self) -> None:
        object.__setattr__(self, "scale", check_real("scale", self.scale, low=0.0))
        object.__setattr__(self, "damping", _pair("damping", self.damping))
        if not isinstance(self.hip, bool):
            raise TypeError(f"hip must be true or false, got {describe(self.hip)}")
        object.__setattr__(self, "ankle_deg", check_real("ankle_deg", self.ankle_deg))
        object.__setattr__(self, "hip_offset_deg",
                           check_real("hip_offset_deg", self.hip_offset_deg))
        object.__setattr__(self, "knee", tuple(as_array("knee", self.knee, shape=(11,))))
        object.__setattr__(self, "hip_coeffs",
                           tuple(as_array("hip_coeffs", self.hip_coeffs, shape=(7,))))

    def coeffs(self) -> np.ndarray:
        """Kernel layout of ``PK.passive_moments`` (after the on flag)."""
        return np.array([self.scale, self.ankle_deg, self.hip_offset_deg, *self.damping,
                         float(self.hip), *self.knee, *self.hip_coeffs])


@dataclass(frozen=True)
class StretchReflex:
    """Velocity-dependent stretch reflex of the knee extensors (spasticity).

    ``tau2 = gain max(0, v - threshold) (1 + stretch_gain max(0, theta - stretch_ref))`` with the
    quadriceps' stretch velocity ``v = -qd2`` (knee flexion rate) and stretch ``theta = -q2``,
    both taken ``delay`` earlier. The torque extends the knee, resisting the flexion that
    stretches the muscle.

    Parameters
    ----------
    gain : float
        Reflex gain in N m s/rad (>= 0); the default 3 gives about 7.5 N m at a 3 rad/s stretch,
        the order of the resisting torques of a spastic knee in a pendulum test.
    threshold : float
        Stretch-velocity threshold in rad/s (>= 0).
    delay : float
        Reflex delay in s (>= 0; tens of ms for the spinal loop), rounded to whole control
        periods: the reflex sees the stretch at the control tick ``delay / control_dt`` ticks
        before the current one (a ring buffer in the component state).
    stretch_gain : float
        Increase of the reflex per rad of stretch beyond ``stretch_ref``, 1/rad (>= 0; 0 = no
        length dependence).
    stretch_ref : float
        Knee flexion in rad beyond which the length dependence acts.
    """

    gain: float = 3.0
    threshold: float = 0.5
    delay: float = 0.04
    stretch_gain: float = 0.0
    stretch_ref: float = 0.0

    def __post_init__(self) -> None:
        for name in ("gain", "threshold", "delay", "stretch_gain"):
            object.__setattr__(self, name, check_real(name, getattr(self, name), low=0.0))
        object.__setattr__(self, "stretch_ref", check_real("stretch_ref", self.stretch_ref))

    def delay_ticks(self, control_dt: float) -> int:
        """The delay in whole control periods."""
        return round(self.delay / control_dt)

    def coeffs(self, ctx: LoopContext) -> np.ndarray:
        return np.array([self.gain, self.threshold, self.stretch_gain, self.stretch_ref,
                         float(self.delay_ticks(ctx.control_dt)), ctx.t0, ctx.control_dt])


def _uniform_table(name: str, t, a, b) -> np.ndarray:
    t = as_array(f"{name} t", t, ndim=1)
    a = as_array(f"{name} values", a, shape=t.shape)
    b = as_array(f"{name} values", b, shape=t.shape)
    if t.size < 2:
        raise ValueError(f"{name} needs at least 2 samples, got {t.size}")
    step = np.diff(t)
    if np.any(step <= 0) or np.ptp(step) > 1e-6 * step.mean():
        raise ValueError(f"{name} t must be uniformly spaced and increasing")
    return np.ascontiguousarray(np.stack([t, a, b], axis=1))


@dataclass(frozen=True, eq=False)
class VoluntaryEffort:
    """The patient's voluntary torque, from muscle activations or as a torque profile.

    Build it with :meth:`from_activations` (``tau2 = g_e a_e - g_f a_f``, linearly interpolated
    between samples) or :meth:`from_profile` / :meth:`from_multisine` (joint torques directly).
    Outside the sampled interval the first or last value is held.
    """

    mode: int
    table: np.ndarray
    gains: tuple = (0.0, 0.0)

    @classmethod
    def from_activations(cls, t, flexor, extensor, gains=(20.0, 20.0)) -> VoluntaryEffort:
        """Activations ``a in [0, 1]`` of the knee flexors and extensors sampled at times ``t``
        (s, uniform), with peak torques ``gains = (g_f, g_e)`` in N m (>= 0; 20 N m each by
        default, about a tenth of a healthy adult's knee strength: a weak patient)."""
        tab = _uniform_table("activation", t, flexor, extensor)
        if np.any(tab[:, 1:] < 0) or np.any(tab[:, 1:] > 1):
            raise ValueError("activations must lie in [0, 1]")
        return cls(2, tab, _pair("gains", gains))

    @classmethod
    def from_profile(cls, t, hip, knee) -> VoluntaryEffort:
        """A piecewise-linear torque profile (hip, knee) in N m at uniform times ``t`` (s)."""
        return cls(1, _uniform_table("profile", t, hip, knee))

    @classmethod
    def from_multisine(cls, signal: MultiSine, T: float, rate: float = 1000.0) -> VoluntaryEffort:
        """A multi-sine torque (hip, knee) in N m, tabulated over ``[0, T]`` at ``rate`` Hz."""
        if not isinstance(signal, MultiSine):
            raise TypeError(f"signal must be a MultiSine, got {describe(signal)}")
        T = check_real("T", T, low=0.0, low_inclusive=False)
        rate = check_real("rate", rate, low=0.0, low_inclusive=False)
        t = np.linspace(0.0, T, max(2, round(T * rate) + 1))
        y = signal(t)[0]
        return cls.from_profile(t, y[:, 0], y[:, 1])

    def coeffs(self, fatigue: bool) -> np.ndarray:
        return np.array([float(self.mode), *self.gains, float(fatigue and self.mode == 2)])


@dataclass(frozen=True)
class Fatigue:
    """Three-compartment fatigue of the voluntary activations (Xia & Frey Law 2008).

    Parameters
    ----------
    F, R : float
        Fatigue and recovery rates in 1/s (>= 0). The defaults 0.01 and 0.002 are of the order
        the model's authors report for sustained contractions; raise ``F`` to see fatigue within
        a short run.
    L_D, L_R : float
        Gains of the activation and relaxation drive in 1/s (> 0; 10 in the source).
    """

    F: float = 0.01
    R: float = 0.002
    L_D: float = 10.0
    L_R: float = 10.0

    def __post_init__(self) -> None:
        for name in ("F", "R"):
            object.__setattr__(self, name, check_real(name, getattr(self, name), low=0.0))
        for name in ("L_D", "L_R"):
            object.__setattr__(self, name, check_real(name, getattr(self, name), low=0.0,
                                                      low_inclusive=False))

    def coeffs(self) -> np.ndarray:
        return np.array([self.F, self.R, self.L_D, self.L_R])


@dataclass(frozen=True)
class JointFriction:
    """Joint friction ``-(b qd + fc tanh(qd / smoothing))`` (the ``friction`` scenario's law).

    Parameters
    ----------
    viscous : float or (2,)
        b in N m s/rad (>= 0).
    coulomb : float or (2,)
        fc in N m (>= 0).
    smoothing : float
        Velocity scale in rad/s (>= 0; 0 = exact sign).
    """

    viscous: tuple = (0.5, 0.3)
    coulomb: tuple = (0.4, 0.2)
    smoothing: float = 0.01

    def __post_init__(self) -> None:
        object.__setattr__(self, "viscous", _pair("viscous", self.viscous))
        object.__setattr__(self, "coulomb", _pair("coulomb", self.coulomb))
        object.__setattr__(self, "smoothing", check_real("smoothing", self.smoothing, low=0.0))

    def coeffs(self) -> np.ndarray:
        return np.array([*self.viscous, *self.coulomb, self.smoothing])


#: term name -> class, the keys of ``[dynamics.options]`` of ``name = "patient"``
TERMS = {"passive": PassiveMoment, "spasticity": StretchReflex, "voluntary": VoluntaryEffort,
         "fatigue": Fatigue, "friction": JointFriction}


@dataclass(eq=False)
class PatientDynamics(Dynamics):
    """The patient's torques as unknown dynamics: ``h = M_true^-1 (sum of the terms)``.

    Parameters
    ----------
    passive, spasticity, voluntary, fatigue, friction : term or None
        The terms to include (``None`` leaves one out). ``fatigue`` acts on the activations of a
        ``voluntary`` term built from activations.
    plant_params : RobotParams, optional
        Plant used when the model is evaluated from Python (:meth:`__call__`,
        :meth:`torque`); in a simulation the run's true plant is used.
    """

    passive: PassiveMoment | None = None
    spasticity: StretchReflex | None = None
    voluntary: VoluntaryEffort | None = None
    fatigue: Fatigue | None = None
    friction: JointFriction | None = None
    plant_params: RobotParams = field(default_factory=RobotParams.default)

    def __post_init__(self) -> None:
        for f in fields(self)[:5]:
            value = getattr(self, f.name)
            if value is not None and not isinstance(value, TERMS[f.name]):
                raise TypeError(f"{f.name} must be a {TERMS[f.name].__name__} or None, got "
                                f"{describe(value)}")
        if self.fatigue is not None and (self.voluntary is None or self.voluntary.mode != 2):
            raise ValueError("fatigue needs a voluntary term built from activations "
                             "(VoluntaryEffort.from_activations)")
        self.plant_params = RobotParams.coerce(self.plant_params, "params")

    name = "patient"

    @property
    def has_memory(self) -> bool:
        """Fatigue and a delayed reflex make h depend on the run's past."""
        return self.fatigue is not None or (self.spasticity is not None
                                            and self.spasticity.delay > 0)

    def kernels(self):
        return {"h": PK.patient_h, "update": PK.patient_update}

    def params(self, ctx: LoopContext) -> tuple:
        def block(term, coeffs, size):
            return np.concatenate([[1.0], coeffs]) if term is not None else np.zeros(size + 1)

        vol = self.voluntary
        reflex_ctx = block(self.spasticity, self.spasticity.coeffs(ctx)
                           if self.spasticity else None, 7)
        if self.fatigue is not None and self.fatigue.L_D * ctx.control_dt >= 1.0:
            raise ValueError(f"fatigue L_D * control_dt must be < 1 for the explicit update, "
                             f"got {self.fatigue.L_D * ctx.control_dt}")
        return (ctx.true_params.packed(),
                block(self.passive, self.passive.coeffs() if self.passive else None, 23),
                reflex_ctx,
                vol.coeffs(self.fatigue is not None) if vol else np.zeros(4),
                vol.table if vol else np.zeros((1, 3)),
                self.fatigue.coeffs() if self.fatigue else np.zeros(4),
                block(self.friction, self.friction.coeffs() if self.friction else None, 5))

    def initial_state(self, ctx: LoopContext) -> np.ndarray:
        """Fatigue compartments fully rested (``MR = 1``), the reflex buffer filled with the
        initial stretch ``(-qd2, -q2)`` of ``ctx.x0``."""
        n = self.spasticity.delay_ticks(ctx.control_dt) + 1 if self.spasticity else 0
        s = np.zeros(PK.FATIGUE_SIZE + 2 * n)
        s[2] = s[5] = 1.0
        s[PK.FATIGUE_SIZE::2] = -ctx.x0[3]
        s[PK.FATIGUE_SIZE + 1::2] = -ctx.x0[1]
        return s

    def _context(self, q, qd, control_dt: float) -> LoopContext:
        x0 = np.concatenate([as_array("q", q, shape=(2,)), as_array("qd", qd, shape=(2,))])
        p = self.plant_params
        return LoopContext(p, p, control_dt, control_dt, 0.0, x0)

    def torque(self, t, q, qd, control_dt: float = 1e-4) -> np.ndarray:
        """The patient's joint torques (hip, knee) in N m at ``t`` (s), ``q`` (rad), ``qd``
        (rad/s), for a patient whose past was this state (reflex buffer) and who is rested."""
        ctx = self._context(q, qd, control_dt)
        t = check_real("t", t)
        return np.array(PK.patient_torque(t, ctx.x0, self.params(ctx), self.initial_state(ctx)))

    def __call__(self, t, q, qd) -> np.ndarray:
        """h in rad/s^2 at ``t``, ``q``, ``qd`` (as :meth:`torque`), on :attr:`plant_params`."""
        ctx = self._context(q, qd, 1e-4)
        t = check_real("t", t)
        return np.array(PK.patient_h(t, ctx.x0, self.params(ctx), self.initial_state(ctx)))

    def with_params(self, params: RobotParams) -> PatientDynamics:
        """The same patient evaluated on another plant from Python."""
        terms = {f.name: getattr(self, f.name) for f in fields(self)[:5]}
        return PatientDynamics(**terms, plant_params=params)

    def to_dict(self) -> dict:
        out = {"name": "patient", "terms": {}}
        for f in fields(self)[:5]:
            term = getattr(self, f.name)
            if term is None:
                continue
            if isinstance(term, VoluntaryEffort):
                out["terms"][f.name] = {"mode": ["profile", "activation"][term.mode - 1],
                                        "gains": list(term.gains),
                                        "n_samples": int(term.table.shape[0])}
            else:
                out["terms"][f.name] = {k.name: _plain(getattr(term, k.name))
                                        for k in fields(term)}
        return out

    def __repr__(self) -> str:
        on = [f.name for f in fields(self)[:5] if getattr(self, f.name) is not None]
        return f"PatientDynamics({', '.join(on)})"


def _plain(v):
    return list(v) if isinstance(v, tuple) else v


#: terms included when their options table is absent
DEFAULT_TERMS = ("passive", "spasticity")


def _term(name: str, options) -> object:
    cls = TERMS[name]
    if options is True:
        options = {}
    if not isinstance(options, Mapping):
        raise TypeError(f"options.{name} must be a table, got {describe(options)}")
    options = dict(options)
    if options.pop("enabled", True) is False:
        return None
    if name == "voluntary":
        return _voluntary(options)
    allowed = [f.name for f in fields(cls)]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(f"options.{name}: unknown key(s) {unknown}; allowed: "
                         f"{', '.join(['enabled', *allowed])}")
    try:
        return cls(**options)
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"options.{name}.{exc}") from None


_VOLUNTARY_KEYS = ("t", "flexor", "extensor", "gains", "hip", "knee")


def _voluntary(options: dict) -> VoluntaryEffort:
    unknown = sorted(set(options) - set(_VOLUNTARY_KEYS))
    if unknown:
        raise ValueError(f"options.voluntary: unknown key(s) {unknown}; allowed: enabled, "
                         f"{', '.join(_VOLUNTARY_KEYS)}")
    try:
        if "flexor" in options or "extensor" in options:
            return VoluntaryEffort.from_activations(
                options.get("t"), options.get("flexor"), options.get("extensor"),
                options.get("gains", (20.0, 20.0)))
        if "knee" in options:
            t = options.get("t")
            return VoluntaryEffort.from_profile(t, options.get("hip", np.zeros(np.size(t))),
                                                options["knee"])
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"options.voluntary.{exc}") from None
    raise ValueError("options.voluntary needs t with flexor and extensor activations, or t "
                     "with a knee (and optionally hip) torque profile")


def patient(params: RobotParams, **options) -> PatientDynamics:
    """The ``"patient"`` scenario: a knee patient from per-term option tables.

    Each keyword is a term of :data:`TERMS` with a table of that term's parameters (``{}`` for
    its defaults, ``{"enabled": False}`` to leave it out). Without a table, ``passive`` and
    ``spasticity`` are included with their defaults and the other terms are left out.
    ``voluntary`` takes ``t`` with ``flexor`` and ``extensor`` activations (and ``gains``) or
    with a ``knee`` (and ``hip``) torque profile.
    """
    unknown = sorted(set(options) - set(TERMS))
    if unknown:
        raise ValueError(f"unknown patient term(s) {unknown}; known: {', '.join(TERMS)}")
    terms = {name: _term(name, options.get(name, {}))
             for name in TERMS if name in options or name in DEFAULT_TERMS}
    return PatientDynamics(**terms, plant_params=params)
