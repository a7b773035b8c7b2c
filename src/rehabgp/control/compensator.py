"""A deployable GP compensator for a user's own controller.

``Compensator.load("gp.npz").step(t, q, qd)`` returns the torque to *add* to the user's
torque, ``tau_comp = -M(q) c`` with ``c`` the learned unknown dynamics h at (t, q, qd)
(rad/s^2: the GP mean in the "mean" mode, the guarded law of
:func:`~rehabgp.control.compensation.guarded_value` in the "confident" mode) and ``M`` the
nominal inertia matrix. It is the compensation term of the feedback linearisation
``tau = M (u - p - c)`` (SPEC section 6): with the plant ``qdd = p + M^-1 tau + h``, adding
``-M c`` cancels ``h`` where ``c = h``.

Everything is evaluated by the compiled, allocation-free point predictor of
:mod:`rehabgp.gp.point`; :func:`compensator_step` is the one kernel, callable from a user's
numba loop with :attr:`Compensator.model`. The model's arrays are packed once into one
read-only float64 array, so that the Python-level :meth:`Compensator.step` passes two arrays
and four values to the compiled code (numba resolves the types of a named tuple of 20 arrays
on every call from Python, which alone costs about 20 us).

docs/compensator.md documents the API, the export format and the measured latencies.
"""

from __future__ import annotations

import inspect
import json
import math
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import carray, njit, types
from numba.extending import intrinsic

from rehabgp._io import FormatError, atomic_write, write_npz
from rehabgp._validation import check_choice, describe
from rehabgp.control.compensation import (
    GP_FEATURES,
    ConfidentGPCompensation,
    check_features,
    edge_extension,
    envelope_distance,
    feature_value,
    guarded_value,
)
from rehabgp.gp.point import PointModel, point_mean, point_mean_std, point_workspace
from rehabgp.gp.sparse import load_gp
from rehabgp.gp.trend import TREND_CODES
from rehabgp.robot import RobotParams
from rehabgp.robot import kernels as K

__all__ = ["EXPORT_FORMAT", "INFO_KEY", "MODES", "OUT_FIELDS", "Compensator",
           "CompensatorModel", "compensator_info", "compensator_step"]

#: the compensation laws: the GP mean, or the mean guarded by the GP's confidence and envelope
MODES = ("mean", "confident")
#: the entries of the ``out`` buffer of :func:`compensator_step`, in order
OUT_FIELDS = ("tau1", "tau2", "std1", "std2", "mean1", "mean2", "w1", "w2")
#: key of the compensator's table in the ``info`` of a saved GP (``gp.save(path, info=...)``)
INFO_KEY = "compensator"
#: name and version of :meth:`Compensator.export` files
EXPORT_FORMAT, EXPORT_VERSION = "rehabgp.compensator", 2
_INFO_FIELDS = ("features", "robot_params", "confidence", "guard")
_GUARD_KEYS = ("beta", "slope_margin", "gains")
_DEFAULT_GUARD = {k: inspect.signature(ConfidentGPCompensation.__init__).parameters[k].default
                  for k in _GUARD_KEYS}
_OUT = len(OUT_FIELDS)
_HEADER = 8  # [1 (tag), m, d, p, m2, trend_code, confident, with_std]
_TREND_NAMES = {v: k for k, v in TREND_CODES.items()}
_UNITS = {"t": "s", "q1": "rad", "q2": "rad", "qd1": "rad/s", "qd2": "rad/s"}


class CompensatorModel(NamedTuple):
    """What :func:`compensator_step` evaluates (views of one read-only float64 array)."""

    gp: PointModel  #: the GP's compiled point model (latent std)
    features: np.ndarray  #: (d,) GP input codes: index in GP_FEATURES (as floats)
    mv: np.ndarray  #: (8,) nominal robot model vector (RobotParams.packed)
    lo: np.ndarray  #: (d,) lower corner of the identified box (confident mode)
    hi: np.ndarray  #: (d,) upper corner
    slope: np.ndarray  #: (2, d) fade slopes outside the box
    ext: np.ndarray  #: (2, d) caps on the first-order extension's slopes outside the box
    c_max: np.ndarray  #: (2,) magnitude cap
    beta: np.ndarray  #: (1,) width of the confidence bound in latent stds
    flags: np.ndarray  #: (2,) [confident mode, with std] as 0.0 / 1.0


@njit(cache=True, nogil=True, error_model="numpy")
def compensator_step(model, work, t, q1, q2, qd1, qd2, out):  # pragma: no cover - compiled
    """The compensation torque at (t, q, qd), allocation-free; fills ``out`` (8,).

    ``out = [tau1, tau2, std1, std2, mean1, mean2, w1, w2]``: ``tau = -M(q) c`` in N m is
    what to add to the controller's torque, ``c = w * mean``; ``mean`` and ``std`` (latent)
    are the GP's prediction of h in rad/s^2 (std NaN without ``with_std``), in the "confident"
    mode at the input clamped to the identified box; ``w`` is 1 in the "mean" mode and
    ``c / mean`` of the guarded law (0 where the mean is 0) in the "confident" one. ``work``
    is the buffer of :meth:`Compensator.workspace` (overwritten).
    """
    gp = model.gp
    feat = model.features
    d = feat.shape[0]
    z, zc, dist = work[:d], work[d:2 * d], work[2 * d:2 * d + 2]
    tz, tm, acc = work[2 * d + 2:3 * d + 2], work[3 * d + 2:3 * d + 4], work[3 * d + 4:3 * d + 6]
    w = work[3 * d + 6:]
    for j in range(d):
        z[j] = feature_value(feat[j], t, q1, q2, qd1, qd2)
    confident = model.flags[0] != 0.0
    if confident:
        envelope_distance(z, model.lo, model.hi, model.slope, zc, dist)
    else:
        zc[:] = z
    std, mean = out[2:4], out[4:6]
    if model.flags[1] != 0.0:
        point_mean_std(gp, zc, w, mean, std)
    else:
        point_mean(gp, zc, w, mean)
        std[0], std[1] = math.nan, math.nan
    c1, c2, out[6], out[7] = mean[0], mean[1], 1.0, 1.0
    if confident:
        edge_extension(gp, z, zc, model.lo, model.hi, model.ext, w, mean, tz, tm, acc)
        c1 = guarded_value(mean[0], std[0], dist[0], model.beta[0], model.c_max[0])
        c2 = guarded_value(mean[1], std[1], dist[1], model.beta[0], model.c_max[1])
        out[6] = c1 / mean[0] if mean[0] != 0.0 else 0.0
        out[7] = c2 / mean[1] if mean[1] != 0.0 else 0.0
    m1, m2 = K.mass_times(model.mv, q2, c1, c2)
    out[0], out[1] = -m1, -m2


@intrinsic
def _address(typingctx, arr, offset):
    """Pointer to ``arr[offset]`` (for :func:`numba.carray`)."""
    sig = types.CPointer(arr.dtype)(arr, offset)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        return builder.gep(ary.data, [args[1]])

    return sig, codegen


@njit(inline="always")
def _slice_view(mb, o, shape):  # pragma: no cover - compiled
    """``mb[o:o + prod(shape)]`` reshaped: a view that holds a reference to ``mb``."""
    size = 1
    for s in shape:
        size *= s
    return mb[o:o + size].reshape(shape)


@njit(inline="always")
def _raw_view(mb, o, shape):  # pragma: no cover - compiled
    """The same view without a reference (no reference counting): valid only while ``mb``
    is alive, so only inside one call."""
    return carray(_address(mb, o), shape)


@njit(inline="always")
def _layout(mb, view):  # pragma: no cover - compiled
    """The :class:`CompensatorModel` of ``view``s into the packed array ``mb`` (the one
    layout: the header, then the PointModel fields in order, then the compensator's)."""
    m, d, p, m2, n = int(mb[1]), int(mb[2]), int(mb[3]), int(mb[4]), 2
    o = _HEADER
    centers = view(mb, o, (m, d))
    o += m * d
    x_shift, x_scale = view(mb, o, (d,)), view(mb, o + d, (d,))
    o += 2 * d
    omega = view(mb, o, (n, d))
    o += n * d
    alpha = view(mb, o, (n, m))
    o += n * m
    beta = view(mb, o, (n, p))
    o += n * p
    y_shift, y_scale = view(mb, o, (n,)), view(mb, o + n, (n,))
    o += 2 * n
    L1 = view(mb, o, (n, m, m))
    o += n * m * m
    L2 = view(mb, o, (n, m2, m2))
    o += n * m2 * m2
    c2 = view(mb, o, (n,))
    o += n
    Ft = view(mb, o, (n, m, p))
    o += n * m * p
    G = view(mb, o, (n, p, p))
    o += n * p * p
    sigma2, noise = view(mb, o, (n,)), view(mb, o + n, (n,))
    o += 2 * n
    centers_t = view(mb, o, (d, m))
    o += d * m
    gp = PointModel(centers, x_shift, x_scale, omega, alpha, beta, int(mb[5]), y_shift,
                    y_scale, L1, L2, c2, Ft, G, sigma2, noise, centers_t)
    features, mv = view(mb, o, (d,)), view(mb, o + d, (8,))
    o += d + 8
    lo, hi, slope = view(mb, o, (d,)), view(mb, o + d, (d,)), view(mb, o + 2 * d, (2, d))
    ext = view(mb, o + 4 * d, (2, d))
    o += 6 * d
    return CompensatorModel(gp, features, mv, lo, hi, slope, ext, view(mb, o, (2,)),
                            view(mb, o + 2, (1,)), view(mb, 6, (2,)))


@njit(cache=True)
def _unpack(mb):  # pragma: no cover - compiled
    """:func:`_layout` with views that keep ``mb`` alive (for :attr:`Compensator.model`)."""
    return _layout(mb, _slice_view)


@njit(cache=True, nogil=True)
def _packed_step(mb, sb, t, q, qd):  # pragma: no cover - compiled
    """:func:`compensator_step` on the packed model ``mb`` and state ``sb = [out, work]``.

    The model's views are made without reference counting (``mb`` outlives the call):
    about 0.7 us less per call than :func:`_unpack`'s. Returns 0, or 1 when q or qd does not
    have 2 entries, 2 when an input is not finite (nothing is computed then).
    """
    if len(q) != 2 or len(qd) != 2:
        return 1
    if not (math.isfinite(t) and math.isfinite(q[0]) and math.isfinite(q[1])
            and math.isfinite(qd[0]) and math.isfinite(qd[1])):
        return 2
    compensator_step(_layout(mb, _raw_view), sb[_OUT:], t, q[0], q[1], qd[0], qd[1],
                     sb[:_OUT])
    return 0


def _ready_step(mb, sb) -> None:
    """Compile (or load from the cache) :func:`_packed_step` for float64 arrays, then forbid
    any further compilation: a call with other types (int arrays, lists, tuples) raises
    TypeError at once, which :meth:`Compensator.step` answers by converting, instead of
    compiling a new specialisation for seconds inside the user's control loop."""
    if not _STEP_READY:
        _packed_step(mb, sb, 0.0, np.zeros(2), np.zeros(2))
        _packed_step(mb, sb, 0.0, (0.0, 0.0), (0.0, 0.0))  # tuples of floats, documented
        _packed_step.disable_compile()
        _STEP_READY.append(True)


_STEP_READY: list = []


def _as_state(name: str, value) -> np.ndarray:
    """``value`` as the float64 array (2,) :func:`_packed_step` is compiled for."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be 2 numbers (a float64 array of shape (2,)), got "
                        f"{describe(value)}") from None
    if arr.shape != (2,):
        raise ValueError(f"{name} must have shape (2,), got shape {arr.shape}")
    return arr


def compensator_info(features, params: RobotParams, guard=None, confidence=None) -> dict:
    """The table a saved GP carries for :meth:`Compensator.load` (``info={INFO_KEY: ...}``).

    ``features``: the GP's inputs in training order; ``params``: the nominal robot model the
    torque is computed with; ``guard``: ``{"beta", "slope_margin", "gains"}`` of the
    "confident" mode (the guarded law, defaults of
    :class:`~rehabgp.control.compensation.ConfidentGPCompensation` for missing keys);
    ``confidence`` is deprecated and ignored.
    """
    if not isinstance(params, RobotParams):
        raise TypeError(f"params must be a RobotParams, got {describe(params)}")
    if confidence is not None:
        warnings.warn("compensator_info(confidence=...) is deprecated and ignored: pass "
                      "guard={'beta': ..., 'slope_margin': ..., 'gains': ...}",
                      DeprecationWarning, stacklevel=2)
    guard = _check_guard_table({} if guard is None else guard)
    return {"features": list(check_features(features, "features")),
            "robot_params": params.to_dict(), "guard": guard}


def _check_guard_table(guard) -> dict:
    """The guard table with defaults filled in, checked as ConfidentGPCompensation checks."""
    if not isinstance(guard, dict) or set(guard) - set(_GUARD_KEYS):
        raise ValueError(f"guard must be a table with keys from {_GUARD_KEYS}, got "
                         f"{describe(guard)}")
    g = {**_DEFAULT_GUARD, **guard}
    beta, margin = ConfidentGPCompensation.check_guard(g["beta"], g["slope_margin"])
    gains = np.asarray(g["gains"], float).reshape(-1)
    if gains.shape != (2,) or not np.all(gains > 0):
        raise ValueError(f"guard gains must be (k1, k2) > 0, got {g['gains']!r}")
    return {"beta": beta, "slope_margin": margin, "gains": gains.tolist()}


class Compensator:
    """GP compensation torque for a user's controller, evaluated allocation-free.

    ``step(t, q, qd)`` returns ``(tau_comp, std)``: ``tau_comp`` (2,) in N m, to be *added*
    to the controller's torque, is ``-M(q) (w * mean)`` with ``mean`` the GP's prediction of
    the unknown dynamics h (rad/s^2) at the GP inputs ``features`` of (t, q, qd), ``M`` the
    nominal inertia matrix of ``params`` and ``w`` 1 ("mean" mode) or, in the "confident"
    mode, ``w * mean = c`` the guarded law of
    :class:`~rehabgp.control.compensation.ConfidentGPCompensation` (the mean and std at the
    input clamped to the GP's training box, soft-thresholded by ``beta std`` and the
    distance outside the box, capped; here with the std of every call); ``std`` (2,) is the
    GP's latent predictive std of h in rad/s^2. Everything is
    checked here, once; ``step`` only checks that q and qd have two entries.

    Not thread-safe per instance: ``step`` writes the instance's buffers, and the two arrays
    it returns are those buffers (overwritten by the next call; copy them to keep them). The
    compiled code releases the GIL, so instances in different threads run concurrently: use
    one per thread (:meth:`copy` shares the read-only model and gives new buffers).

    Parameters
    ----------
    gp : UniversalKriging or SparseUniversalKriging
        Fitted two-output GP of h (named trend).
    features : sequence of str
        The GP's inputs from ``("t", "q1", "q2", "qd1", "qd2")`` in training order.
    params : RobotParams
        Nominal robot model for ``M(q)``.
    mode : {"mean", "confident"}
    confidence : optional
        Deprecated and ignored (the thresholds of the law before 0.5).
    with_std : bool
        Evaluate the std (O(m^2) sparse, O(n^2) exact); without it ``std`` is NaN, which the
        "confident" mode does not allow.
    guard : dict, optional
        ``{"beta", "slope_margin", "gains"}`` of the "confident" mode, as in ``gp_confident``
        (its defaults for missing keys; ``gains`` the controller's ``(k1, k2)``).
    """

    def __init__(self, gp, features=("t", "q1", "q2"), params: RobotParams | None = None,
                 mode: str = "mean", confidence=None, with_std: bool = True,
                 guard=None) -> None:
        if not hasattr(gp, "point_model"):
            raise TypeError(f"gp must be a fitted UniversalKriging or SparseUniversalKriging, "
                            f"got {describe(gp)}")
        if confidence is not None:
            warnings.warn("Compensator(confidence=...) is deprecated and ignored: the "
                          "confident mode takes guard={'beta', 'slope_margin', 'gains'}",
                          DeprecationWarning, stacklevel=2)
        info = compensator_info(features, params, guard)
        self.mode = check_choice("mode", mode, MODES)
        if not isinstance(with_std, bool | np.bool_):
            raise TypeError(f"with_std must be a bool, got {describe(with_std)}")
        if self.mode == "confident" and not with_std:
            raise ValueError("mode='confident' needs with_std=True (the weight is a function "
                             "of the std)")
        pm = gp.point_model()
        d, n_out = pm.centers.shape[1], pm.alpha.shape[0]
        if n_out != 2:
            raise ValueError(f"gp must have 2 outputs (h of joints 1 and 2), got {n_out}")
        if d != len(info["features"]):
            raise ValueError(f"gp was trained on {d} input(s) but features has "
                             f"{len(info['features'])}: {tuple(info['features'])}")
        self.gp, self.params, self.with_std = gp, params, bool(with_std)
        self.features = tuple(info["features"])
        self.guard = info["guard"]
        law = ConfidentGPCompensation(gp, self.features, self.guard["beta"],
                                      self.guard["slope_margin"], self.guard["gains"])
        self._guard = (law.lo, law.hi, law.slope, law.ext, law.c_max, np.array([law.beta]))
        self._mb = self._pack(pm)
        self._model = _unpack(self._mb)
        for name, want, got in zip(PointModel._fields, pm, self._model.gp):
            if not np.array_equal(want, got) or np.shape(want) != np.shape(got):
                raise AssertionError(f"packing of PointModel.{name} is inconsistent")
        self._new_buffers()
        _ready_step(self._mb, self._sb)  # no compilation later, on the real-time path
        self._sb.fill(0.0)

    def _pack(self, pm: PointModel) -> np.ndarray:
        m, d = pm.centers.shape
        head = [1.0, m, d, pm.beta.shape[1], pm.L2.shape[1], pm.trend_code,
                float(self.mode == "confident"), float(self.with_std)]
        codes = [float(GP_FEATURES.index(f)) for f in self.features]
        parts = [np.asarray(head, float)]
        parts += [np.ravel(a) for name, a in zip(PointModel._fields, pm) if name != "trend_code"]
        parts += [np.asarray(codes), self.params.packed()]
        parts += [np.ravel(a) for a in self._guard]
        mb = np.ascontiguousarray(np.concatenate(parts))
        if not np.all(np.isfinite(mb)):
            raise ValueError("the GP's arrays are not finite")
        mb.flags.writeable = False
        return mb

    def _new_buffers(self) -> None:
        d = len(self.features)
        # work: the input, the clamped input, the envelope distances, the edge extension's
        # scratch (d + 4), the predictor's
        self._sb = np.zeros(_OUT + 3 * d + 6 + point_workspace(self._model.gp).shape[0])
        self._result = (self._sb[0:2], self._sb[2:4])

    # ------------------------------------------------------------------ construction
    @classmethod
    def load(cls, path, *, features=None, params: RobotParams | None = None,
             mode: str = "mean", confidence=None, with_std: bool = True,
             guard=None) -> Compensator:
        """A compensator from a saved GP (``gp.npz`` of the pipeline, or any ``gp.save``).

        ``features``, ``params`` and ``guard`` default to those stored in the file's
        ``info`` (the pipeline stores them; see :func:`compensator_info`). Given ``features``
        must equal the stored ones; given ``params`` replace the stored nominal model (for
        example a calibrated one). A file without them (saved without ``info``) needs
        ``features`` and ``params``.

        Raises
        ------
        rehabgp._io.FormatError
            Missing, corrupt or foreign file, or a malformed compensator table.
        ValueError, TypeError
            Arguments (or what the file stores) that the constructor rejects.
        """
        gp, info = load_gp(path)
        stored = info.get(INFO_KEY, {})
        if not isinstance(stored, dict) or set(stored) - set(_INFO_FIELDS):
            raise FormatError(f"{path}: malformed {INFO_KEY!r} info (expected a table with "
                              f"{', '.join(_INFO_FIELDS)}), got {describe(stored)}")
        if features is None:
            features = stored.get("features")
            if features is None:
                raise ValueError(f"{path} does not store the GP's input features: pass "
                                 f"features=... (names from {GP_FEATURES})")
        elif "features" in stored and tuple(features) != tuple(stored["features"]):
            raise ValueError(f"features {tuple(features)} differ from those the GP in {path} "
                             f"was trained on: {tuple(stored['features'])}")
        if params is None:
            if "robot_params" not in stored:
                raise ValueError(f"{path} does not store the nominal robot parameters: pass "
                                 f"params=RobotParams(...)")
            try:
                params = RobotParams.from_dict(stored["robot_params"])
            except (TypeError, ValueError) as exc:
                raise FormatError(f"{path}: stored robot_params are invalid: {exc}") from None
        if "features" in stored:
            try:  # a bad stored value is the file's fault: name the file and its table
                check_features(stored["features"], "features")
            except (TypeError, ValueError) as exc:
                raise FormatError(f"{path}: the stored {INFO_KEY!r} table has invalid "
                                  f"features: {exc}") from None
        if guard is None:  # a file of the law before 0.5 has "confidence" instead
            guard = stored.get("guard")
        return cls(gp, features, params, mode, confidence, with_std, guard)

    def copy(self) -> Compensator:
        """The same compensator with its own buffers (shares the read-only model): one per
        thread."""
        other = object.__new__(type(self))
        other.__dict__.update(self.__dict__)
        other._new_buffers()
        return other

    # ------------------------------------------------------------------ evaluation
    def step(self, t, q, qd):
        """``(tau_comp, std)`` at time ``t`` (s) and measured ``q`` (rad), ``qd`` (rad/s).

        ``q`` and ``qd``: float64 arrays of shape (2,) (the fastest), or anything numpy converts
        to two floats (int arrays, lists, tuples: converted here, about 1 us more; nothing is
        ever compiled during a call). Returns two views (2,) of this instance's buffer,
        overwritten by the next call: the torque to add (N m) and the latent std of h
        (rad/s^2; NaN without ``with_std``). The full result of the call is :attr:`out`.

        Raises
        ------
        ValueError
            If an input is not finite (NaN or inf: a sensor fault must not become a torque) or
            ``q``, ``qd`` do not have 2 entries.
        TypeError
            If ``q`` or ``qd`` is not numeric.
        """
        try:
            code = _packed_step(self._mb, self._sb, t, q, qd)
        except TypeError:  # not float64 arrays: convert at the boundary
            try:
                t = float(t)
            except (TypeError, ValueError):
                raise TypeError(f"t must be a number, got {describe(t)}") from None
            code = _packed_step(self._mb, self._sb, t, _as_state("q", q), _as_state("qd", qd))
        if code == 1:
            raise ValueError(f"q and qd must have 2 entries, got {len(q)} and {len(qd)}")
        if code == 2:
            raise ValueError(f"t, q and qd must be finite, got t = {t!r}, q = {list(q)}, "
                             f"qd = {list(qd)}")
        return self._result

    @property
    def out(self) -> np.ndarray:
        """The last call's ``[tau1, tau2, std1, std2, mean1, mean2, w1, w2]`` (a view)."""
        return self._sb[:_OUT]

    @property
    def model(self) -> CompensatorModel:
        """The :class:`CompensatorModel` for :func:`compensator_step` in a numba loop."""
        return self._model

    @property
    def kernel(self):
        """:func:`compensator_step`, the compiled kernel (``kernel(model, work, t, q1, q2,
        qd1, qd2, out)``)."""
        return compensator_step

    def workspace(self) -> tuple[np.ndarray, np.ndarray]:
        """New ``(work, out)`` buffers for :func:`compensator_step` with :attr:`model`."""
        return np.zeros(self._sb.shape[0] - _OUT), np.zeros(_OUT)

    def __repr__(self) -> str:
        return (f"Compensator({type(self.gp).__name__}, features={self.features}, "
                f"mode={self.mode!r}, with_std={self.with_std})")

    # ------------------------------------------------------------------ export
    def export_dict(self) -> dict:
        """The parameters as documented in docs/compensator.md (arrays as ndarrays)."""
        gp = self._model.gp
        d = len(self.features)
        return {
            "format": EXPORT_FORMAT, "format_version": EXPORT_VERSION,
            "model": "sparse" if gp.L2.shape[1] else "exact",
            "kernel": "squared_exponential", "trend": _TREND_NAMES[gp.trend_code],
            "mode": self.mode, "with_std": self.with_std, "features": list(self.features),
            "units": {"inputs": [_UNITS[f] for f in self.features], "h": "rad/s^2",
                      "tau": "N m"},
            "n_outputs": 2, "n_inputs": d, "n_centers": gp.centers.shape[0],
            "n_trend": gp.beta.shape[1],
            "robot_params": self.params.to_dict(),
            "mass_theta": self.params.theta()[:3],
            **{k: np.array(getattr(gp, k)) for k in ("centers", "x_shift", "x_scale", "omega",
                                                     "alpha", "beta", "y_shift", "y_scale",
                                                     "sigma2", "noise", "c2", "L1", "L2", "Ft",
                                                     "G")},
            **{f"guard_{k}": np.array(v, float)
               for k, v in zip(("lo", "hi", "slope", "ext", "c_max", "beta"), self._guard)},
        }

    def export(self, path) -> Path:
        """Write the parameters to ``path`` (``.json`` or ``.npz``), atomically.

        The layout is documented in docs/compensator.md: enough for a C or C++ controller to
        evaluate the mean, the std and the torque. JSON keeps every float exactly (shortest
        round-trip repr); the npz holds each array as a member and the other fields as UTF-8
        JSON in the uint8 member ``header``.
        """
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in (".json", ".npz"):
            raise ValueError(f"path must end in .json or .npz, got {str(path)!r}")
        doc = self.export_dict()
        arrays = {k: v for k, v in doc.items() if isinstance(v, np.ndarray)}
        if suffix == ".json":
            text = json.dumps({k: (v.tolist() if isinstance(v, np.ndarray) else v)
                               for k, v in doc.items()}, allow_nan=False)
            return atomic_write(path, lambda tmp: tmp.write_text(text + "\n"))
        head = {k: v for k, v in doc.items() if k not in arrays}
        payload = {"header": np.frombuffer(json.dumps(head).encode(), dtype=np.uint8),
                   **arrays}

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                write_npz(fh, payload)

        return atomic_write(path, write)
