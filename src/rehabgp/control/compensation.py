"""Compensation sources: where the controller's estimate of h comes from.

Each is a :class:`~rehabgp.core.components.Compensation` component whose ``value`` kernel fills
``out = [c1, c2, std1, std2]`` at every control tick: nothing, the estimator's raw output, the
learned GP's mean at the measured state (through its allocation-free compiled predictor), the
GP's mean guarded by its confidence and the identified envelope (``gp_confident``, which
cannot make the tracking worse than no compensation under stated assumptions; ``gp_online`` is
the same law on a model
that keeps learning between segments of the run, see
:func:`rehabgp.experiments.pipeline.run_online`), or the true unknown dynamics of the previous
tick (an oracle, for reference only).

The built-ins share one kernel, :func:`builtin_value`, which picks the source from its
parameters (:class:`BuiltinParams`) at run time: every built-in compensation then runs in the same
compiled loop (one compile per dynamics and estimator instead of one per compensation too); the
branch, taken once per control tick and always the same way, is inlined into the loop.
"""

from __future__ import annotations

import inspect
import math
import warnings
from typing import ClassVar, NamedTuple

import numpy as np
from numba import njit

from rehabgp._deprecation import UNRELEASED, warn_deprecated
from rehabgp._validation import as_array, check_choice, check_int, check_real, describe
from rehabgp.core.components import Compensation
from rehabgp.gp.point import PointModel, point_mean, point_mean_std, point_workspace

__all__ = [
    "BACKOFF_LEVEL",
    "COMPENSATIONS",
    "GP_COMPENSATIONS",
    "GP_FEATURES",
    "RENAMED_COMPENSATIONS",
    "BuiltinParams",
    "BuiltinState",
    "ConfidentGPCompensation",
    "EstimatorCompensation",
    "GPCompensation",
    "NoCompensation",
    "OnlineGPCompensation",
    "OracleCompensation",
    "builtin_value",
    "check_features",
    "compensation_name",
    "edge_extension",
    "envelope_distance",
    "feature_value",
    "guard_batch",
    "guarded_value",
    "make_compensation",
    "noise_std",
]

#: inputs a GP compensation can be evaluated on: time and the measured state
GP_FEATURES = ("t", "q1", "q2", "qd1", "qd2")


@njit(cache=True, error_model="numpy")
def _none_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    out[0], out[1], out[2], out[3] = 0.0, 0.0, math.nan, math.nan


@njit(cache=True, error_model="numpy")
def _estimator_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    out[0], out[1], out[2], out[3] = est[0], est[1], math.nan, math.nan


@njit(cache=True, error_model="numpy")
def _oracle_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    # h: h_true of the previous tick; s.last = [h_true two ticks back (2), ticks seen]
    last = s.last
    lead = p.lead if last[2] >= 2.0 else 0.0  # extrapolate once two known values exist
    for j in range(2):
        out[j] = h[j] + lead * (h[j] - last[j])
        out[2 + j] = 0.0
        last[j] = h[j]
    last[2] += 1.0


@njit(cache=True, error_model="numpy")
def feature_value(code, t, q1, q2, qd1, qd2):  # pragma: no cover - compiled
    """The GP input of feature ``code`` (the index in :data:`GP_FEATURES`)."""
    if code == 0:
        return t
    if code == 1:
        return q1
    if code == 2:
        return q2
    return qd1 if code == 3 else qd2


@njit(cache=True, error_model="numpy")
def _gp_input(t, y, p, s):  # pragma: no cover - compiled
    """The tick's GP input written into the scratch ``s.z``."""
    feat, z = p.features, s.z
    for j in range(feat.shape[0]):
        z[j] = feature_value(feat[j], t, y[0], y[1], y[2], y[3])


@njit(cache=True, error_model="numpy")
def gp_point(t, y, p, s):  # pragma: no cover - compiled
    """GP mean (and std when ``p.with_std``) at the tick's input; returns ``(s.mean, s.std)``.

    ``s`` is the scratch of :meth:`GPCompensation.initial_state` (a :class:`BuiltinState`):
    the input point ``z``, the predictor's workspace ``work``, the two means and two stds.
    """
    _gp_input(t, y, p, s)
    if p.with_std:
        point_mean_std(p.model, s.z, s.work, s.mean, s.std)
    else:
        point_mean(p.model, s.z, s.work, s.mean)
        s.std[0], s.std[1] = math.nan, math.nan
    return s.mean, s.std


@njit(cache=True, error_model="numpy")
def _gp_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    mean, std = gp_point(t, y, p, s)
    out[0], out[1], out[2], out[3] = mean[0], mean[1], std[0], std[1]


@njit(cache=True, error_model="numpy")
def _legacy_confidence_weight(mean, std, k_min, k_max):  # pragma: no cover - compiled
    # the law before 0.5, relative to |mean| (see the module's __getattr__)
    a = abs(mean)
    if not a > 0.0:
        return 0.0
    w = (k_max * a - std) / ((k_max - k_min) * a)
    return min(1.0, max(0.0, w))


@njit(cache=True, error_model="numpy")
def envelope_distance(z, lo, hi, slope, zc, dist):  # pragma: no cover - compiled
    """``zc <- clip(z, lo, hi)`` (the input held to the identified box) and, per output ``j``,
    ``dist[j] = sum_k slope[j, k] |z_k - zc_k|``: how far outside the box ``z`` is, weighted by
    the fade slopes (0 inside the box)."""
    d = z.shape[0]
    for k in range(d):
        zc[k] = min(max(z[k], lo[k]), hi[k])
    for j in range(dist.shape[0]):
        acc = 0.0
        for k in range(d):
            acc += slope[j, k] * abs(z[k] - zc[k])
        dist[j] = acc


@njit(cache=True, error_model="numpy")
def edge_extension(model, z, zc, lo, hi, ext, work, mean, tz, tm, acc):  # pragma: no cover
    """``mean`` (the GP mean at the clamped input ``zc``) extended to ``z`` to first order:
    ``+= sum_k clip(g_jk, -ext_jk, ext_jk) (z_k - zc_k)`` over the inputs where ``z`` is
    outside the box, ``g_jk`` the mean's one-sided slope inward from the box's face (a step of
    1e-3 of the box's width). ``tz`` (d,), ``tm`` and ``acc`` (2,) are scratch."""
    d = z.shape[0]
    acc[0], acc[1] = 0.0, 0.0
    for k in range(d):
        dz = z[k] - zc[k]
        step = 1e-3 * (hi[k] - lo[k])
        if dz == 0.0 or not step > 0.0:
            continue
        if dz < 0.0:
            step = -step
        for i in range(d):
            tz[i] = zc[i]
        tz[k] -= step
        point_mean(model, tz, work, tm)
        for j in range(2):
            g = (mean[j] - tm[j]) / step
            acc[j] += min(max(g, -ext[j, k]), ext[j, k]) * dz
    mean[0] += acc[0]
    mean[1] += acc[1]


@njit(cache=True, error_model="numpy")
def guarded_value(mean, std, dist, beta, c_max):  # pragma: no cover - compiled
    """The guarded compensation of one output: ``sign(m) min(max(|m| - beta std - dist, 0),
    c_max)``, the mean soft-thresholded toward zero by its confidence bound ``beta std``
    plus the envelope distance ``dist``, and capped at ``c_max``. 0 when anything is NaN."""
    r = abs(mean) - beta * std - dist
    if not r > 0.0:
        return 0.0
    r = min(r, c_max)
    return r if mean > 0.0 else -r


@njit(cache=True, error_model="numpy")
def _guarded_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    # the mean at every tick at the input clamped to the box, extended to first order; the
    # std (O(n^2)) every p.std_every ticks, held in between (s.held)
    g = p.gp
    _gp_input(t, y, g, s)
    z, work, mean, std, zc, dist, held = s.z, s.work, s.mean, s.std, s.zc, s.dist, s.held
    envelope_distance(z, p.lo, p.hi, p.slope, zc, dist)
    if held[0] <= 0.0:
        point_mean_std(g.model, zc, work, mean, std)
        held[1], held[2] = std[0], std[1]
        held[0] = p.std_every
    else:
        point_mean(g.model, zc, work, mean)
    held[0] -= 1.0
    edge_extension(g.model, z, zc, p.lo, p.hi, p.ext, work, mean, s.tz, s.tm, s.acc)
    for j in range(2):
        out[j] = guarded_value(mean[j], held[1 + j], dist[j], p.beta, p.c_max[j])
        out[2 + j] = held[1 + j]


@njit(cache=True, error_model="numpy")
def guard_batch(model, lo, hi, slope, ext, beta, c_max, X, work, out):  # pragma: no cover
    """The guarded law at every row of ``X`` (n, d), the std at every point: fills ``out``
    (n, 4, 2) with per output the compensation, the extended mean, the latent std at the
    clamped input, and the envelope distance (the kernel's law, for a run's trace and the
    tests); ``work`` is :func:`~rehabgp.gp.point.point_workspace`'s buffer."""
    n, d = X.shape
    zc, dist, tz = np.empty(d), np.empty(2), np.empty(d)
    mean, std, tm, acc = np.empty(2), np.empty(2), np.empty(2), np.empty(2)
    for i in range(n):
        envelope_distance(X[i], lo, hi, slope, zc, dist)
        point_mean_std(model, zc, work, mean, std)
        edge_extension(model, X[i], zc, lo, hi, ext, work, mean, tz, tm, acc)
        for j in range(2):
            out[i, 0, j] = guarded_value(mean[j], std[j], dist[j], beta, c_max[j])
            out[i, 1, j], out[i, 2, j], out[i, 3, j] = mean[j], std[j], dist[j]


#: source codes of :func:`builtin_value` (``BuiltinParams.source``)
SOURCE_NONE, SOURCE_ESTIMATOR, SOURCE_ORACLE, SOURCE_GP, SOURCE_CONFIDENT = range(5)


@njit(inline="always", error_model="numpy")
def builtin_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    """The ``value`` kernel of every built-in compensation: the source ``p.source`` picks.

    Inlined, so that the loop passes only the chosen source's parameters to a call (the whole
    bundle, copied at every tick, cost 8 % of the steps per second)."""
    src = p.source
    if src == SOURCE_CONFIDENT:
        _guarded_value(t, y, est, h, p, s, out)
    elif src == SOURCE_GP:
        _gp_value(t, y, est, h, p.gp, s, out)
    elif src == SOURCE_ESTIMATOR:
        _estimator_value(t, y, est, h, p, s, out)
    elif src == SOURCE_ORACLE:
        _oracle_value(t, y, est, h, p, s, out)
    else:
        _none_value(t, y, est, h, p, s, out)


def check_features(features, name: str = "gp_features") -> tuple[str, ...]:
    """``features`` checked: distinct names of :data:`GP_FEATURES`, at least one."""
    if isinstance(features, str) or not hasattr(features, "__iter__"):
        raise TypeError(f"{name} must be a sequence of names from {GP_FEATURES}, got "
                        f"{describe(features)}")
    features = tuple(features)
    for f in features:
        check_choice(f"{name} entry", f, GP_FEATURES)
    if not features or len(set(features)) != len(features):
        raise ValueError(f"{name} must be distinct names, got {features}")
    return features


class GPParams(NamedTuple):
    """Parameters of a GP compensation kernel."""

    features: np.ndarray  #: (d,) int64: 0 for t, 1..4 for the measured q1, q2, qd1, qd2
    model: PointModel
    n_work: int  #: size of the predictor's workspace
    with_std: bool  #: also evaluate the predictive std (O(n^2) exact, O(m^2) sparse)


class BuiltinParams(NamedTuple):
    """Parameters of :func:`builtin_value`: one type for every source, so one compiled loop
    (a source leaves the fields it does not use empty)."""

    source: int  #: SOURCE_NONE, SOURCE_ESTIMATOR, SOURCE_ORACLE, SOURCE_GP or SOURCE_CONFIDENT
    gp: GPParams  #: the GP's (empty arrays for a source without one)
    lo: np.ndarray  #: confident: (d,) lower corner of the identified box of the GP inputs
    hi: np.ndarray  #: confident: (d,) upper corner
    slope: np.ndarray  #: confident: (2, d) fade slope per output and input outside the box
    ext: np.ndarray  #: confident: (2, d) cap on the first-order extension's slope outside
    beta: float  #: confident: width of the confidence bound in latent stds
    c_max: np.ndarray  #: confident: (2,) magnitude cap per output
    std_every: float  #: confident: control ticks between evaluations of the std
    lead: float  #: oracle: ticks of extrapolation past the last known h_true


# the GP parameters of a source without a GP: empty arrays of the ranks of a fitted model's
_NO_GP = GPParams(np.zeros(0, dtype=np.int64), PointModel(
    centers=np.zeros((0, 0)), x_shift=np.zeros(0), x_scale=np.zeros(0), omega=np.zeros((0, 0)),
    alpha=np.zeros((0, 0)), beta=np.zeros((0, 0)), trend_code=0, y_shift=np.zeros(0),
    y_scale=np.zeros(0), L1=np.zeros((0, 0, 0)), L2=np.zeros((0, 0, 0)), c2=np.zeros(0),
    Ft=np.zeros((0, 0, 0)), G=np.zeros((0, 0, 0)), sigma2=np.zeros(0), noise=np.zeros(0),
    centers_t=np.zeros((0, 0))), 0, False)


def _builtin_params(source: int, gp: GPParams = _NO_GP, **fields) -> BuiltinParams:
    """:class:`BuiltinParams` of ``source``, the fields it does not use empty."""
    empty = {"lo": np.zeros(0), "hi": np.zeros(0), "slope": np.zeros((0, 0)),
             "ext": np.zeros((0, 0)), "beta": 0.0, "c_max": np.zeros(0), "std_every": 0.0,
             "lead": 0.0}
    return BuiltinParams(source, gp, **{**empty, **fields})


class BuiltinState(NamedTuple):
    """Carried state and scratch of :func:`builtin_value`: one type for every source, so one
    compiled loop (a source leaves the fields it does not use empty)."""

    z: np.ndarray  #: GP: (d,) the tick's GP input
    work: np.ndarray  #: GP: the predictor's workspace
    mean: np.ndarray  #: GP: (2,) the mean at the input
    std: np.ndarray  #: GP: (2,) the std at the input
    zc: np.ndarray  #: confident: (d,) the input clamped to the identified box
    dist: np.ndarray  #: confident: (2,) the weighted distance outside the box
    held: np.ndarray  #: confident: [ticks until the next std, std1, std2], the held std
    tz: np.ndarray  #: confident: (d,) the edge extension's scratch input
    tm: np.ndarray  #: confident: (2,) the edge extension's scratch mean
    acc: np.ndarray  #: confident: (2,) the edge extension's increments
    last: np.ndarray  #: oracle: [h_true two ticks back (2), ticks seen]


def _builtin_state(**sizes: int) -> BuiltinState:
    """A zero :class:`BuiltinState` with the fields of ``sizes`` that long, the others empty."""
    return BuiltinState(**{f: np.zeros(sizes.get(f, 0)) for f in BuiltinState._fields})


class _BuiltinCompensation(Compensation):
    """A compensation computed by :func:`builtin_value` with the source :attr:`source`."""

    source: ClassVar[int] = SOURCE_NONE

    def kernels(self):
        return {"value": builtin_value}

    def params(self, ctx=None) -> BuiltinParams:
        return _builtin_params(self.source)

    def initial_state(self, ctx=None) -> BuiltinState:
        return _builtin_state(**self._state_sizes())

    def _state_sizes(self) -> dict[str, int]:
        """The sizes of the :class:`BuiltinState` fields this source uses (none by default)."""
        return {}


class NoCompensation(_BuiltinCompensation):
    """No compensation: ``c = 0``."""

    name = "none"


class EstimatorCompensation(_BuiltinCompensation):
    """The estimator's raw output ``h_hat``, whichever estimator runs (needs one in the loop).

    Its name was ``"fte"`` before 0.7.0, which is also the finite-time estimator's ``[estimator]
    type``; ``"fte"`` is still accepted as a compensation name, with a DeprecationWarning
    (:data:`RENAMED_COMPENSATIONS`)."""

    name = "estimate"
    source = SOURCE_ESTIMATOR
    needs_estimator = True


class OracleCompensation(_BuiltinCompensation):
    """The true unknown dynamics ``h_true``, known one control tick late and extrapolated
    (a reference that no real controller has).

    ``h_true = qdd - p(x) - M(q)^-1 tau`` is everything the nominal model lacks, from the
    plant's own acceleration (:attr:`rehabgp.SimulationResult.h_true`): with a model mismatch
    it includes the inertia and gravity error, which the scenario's h does not. A tick's own
    ``h_true`` depends on the acceleration its torque causes, so it is known only after the
    tick: at tick k the oracle has ``h_true`` up to tick k - 1 and compensates with
    ``h_k-1 + lead (h_k-1 - h_k-2)`` (zero at the first tick, ``h_0`` at the second).

    Parameters
    ----------
    lead : float, default 1.5
        Ticks of linear extrapolation past the last known value. The torque of tick k acts
        over the whole tick, so the value it needs is h_true at the tick's middle, 1.5 ticks
        after the last known one: with ``lead = 0`` (the plain one-tick-late value) the
        finite-time estimator, whose output is the mean of the last tick, tracks better than
        the oracle (``generalization_friction``: 3.4e-4 against 4.8e-4 rad on joint 2).
        Because ``h_true`` contains ``(M_true^-1 - M^-1) tau`` and the torque contains the
        compensation, the oracle feeds back on itself with the gain ``a = 1 - m / m_true`` per
        direction of inertia (``c_k+1 = a c_k + ...`` for ``lead = 0``): ``lead = 1.5`` is
        stable for ``-0.25 < a < 2/3`` (a plant 0.8 to 3 times as heavy as the nominal
        model), ``lead = 0`` for ``|a| < 1`` (more than half as heavy).
    """

    name = "oracle"
    source = SOURCE_ORACLE

    def __init__(self, lead: float = 1.5) -> None:
        self.lead = check_real("lead", lead, low=0.0)

    def params(self, ctx=None) -> BuiltinParams:
        return _builtin_params(self.source, lead=self.lead)

    def _state_sizes(self) -> dict[str, int]:
        return {"last": 3}

    def to_dict(self) -> dict:
        return {**super().to_dict(), "lead": self.lead}


class GPCompensation(_BuiltinCompensation):
    """The GP mean at the current time and measured state, through the compiled predictor.

    Parameters
    ----------
    gp : UniversalKriging or SparseUniversalKriging
        Fitted two-output GP whose inputs are ``features``.
    features : sequence of str
        GP inputs from :data:`GP_FEATURES`, in the order the GP was trained on.
    with_std : bool
        Evaluate the predictive std at every tick too (``out[2:4]``; NaN otherwise). The mean
        alone is what the "gp" compensation needs; the std costs O(n^2) per tick for the exact
        model and O(m^2) for the sparse one.
    """

    name = "gp"
    source = SOURCE_GP

    def __init__(self, gp, features=("t", "q1", "q2"), with_std: bool = False) -> None:
        features = check_features(features)
        if gp is None:
            raise ValueError(f"compensation={self.name!r} needs a fitted gp")
        if not isinstance(with_std, bool | np.bool_):
            raise TypeError(f"with_std must be a bool, got {describe(with_std)}")
        model = gp.point_model()
        d, n_out = model.centers.shape[1], model.alpha.shape[0]
        if d != len(features):
            raise ValueError(f"gp was trained on {d} input(s) but gp_features has "
                             f"{len(features)}: {features}")
        if n_out != 2:
            raise ValueError(f"gp must have 2 outputs, got {n_out}")
        self.gp = gp
        self.features = features
        self.with_std = bool(with_std)
        self._model = model
        self._n_work = point_workspace(model).shape[0]

    def gp_params(self) -> GPParams:
        """The GP's parameters of the kernel."""
        feat = np.array([GP_FEATURES.index(f) for f in self.features], dtype=np.int64)
        return GPParams(feat, self._model, self._n_work, self.with_std)

    def params(self, ctx=None) -> BuiltinParams:
        return _builtin_params(self.source, self.gp_params())

    def _state_sizes(self) -> dict[str, int]:
        # scratch: the input point, the predictor's workspace, two means, two stds
        return {"z": len(self.features), "work": self._n_work, "mean": 2, "std": 2}

    def to_dict(self) -> dict:
        return {"type": type(self).__name__, "name": self.name,
                "features": list(self.features), "with_std": self.with_std}


def noise_std(gp) -> np.ndarray:
    """Per-output std of the training targets' noise of a fitted GP, ``sqrt(sigma2 nugget)``,
    in the outputs' units (the scale of :class:`OnlineGPCompensation`'s admission threshold)."""
    if getattr(gp, "nugget_", None) is None:
        raise ValueError("gp must be fitted")
    return np.sqrt(np.asarray(gp.sigma2_, float) * np.asarray(gp.nugget_, float)).reshape(-1)


#: a weight ``|c| / |m|`` below this counts as the guard having backed off (metrics, figures)
BACKOFF_LEVEL = 0.9
#: the fade slopes are at least this share of their cap ``slope_margin`` times the gain, so
#: that the compensation reaches zero at a finite distance from the data
SLOPE_FLOOR = 0.1


class ConfidentGPCompensation(GPCompensation):
    """The GP mean, guarded so that it cannot make the tracking worse than no compensation.

    Per joint ``j``, at the tick's GP input ``z`` (time and measured state):

    ``c_j = sign(m_j) min(max(|m_j| - beta s_j - sum_k L_jk |z_k - zc_k|, 0), c_max_j)``

    where ``zc = clip(z, lo, hi)`` is the input held to the identified box (the training
    inputs' bounding box, or ``envelope``), ``s`` the GP's *latent* std at ``zc`` (times
    ``std_scale``) and ``m`` its mean at ``zc`` extended to ``z`` to first order with slopes
    capped: ``m_j = m_j(zc) + sum_k clip(g_jk, -E_k, E_k) (z_k - zc_k)``, ``g_jk`` the mean's
    slope at the box's face (:func:`edge_extension`). With ``cap_k = slope_margin gain_k``,
    ``gain_k = k1`` for a position input, ``k2`` for a rate input and 0 for ``t``
    (``(k1, k2) = gains``, the loop's): ``E_k = cap_k / 2`` and the fade slopes ``L_jk`` are
    the largest slope of ``m_j`` along input ``k`` over the training inputs (the rate at which
    the data say h changes) clipped to ``[SLOPE_FLOOR, 1] cap_k``, halved. ``c_max_j`` is the
    largest ``|y|`` of the training targets. The mean is shrunk toward zero by its confidence
    bound (a soft threshold), by the distance outside the box, and capped: ``c`` always lies
    between 0 and ``m``.

    Property (docs/generalization.md, "The guard"). With feedback linearisation on the plant's
    own inertia the tracking error obeys ``e'' + k2 e' + k1 e = h(x) - c(x)``. Assume

    - (A1) calibration: ``|h_j(y) - m_j(y)| <= beta s_j(y)`` at the points ``y`` of the box
      (the GP's uniform error bound, Srinivas et al. 2012, Lederer et al. 2019, which holds
      with probability ``1 - delta`` for a ``beta`` growing like ``sqrt(log(1 / delta))``;
      ``beta = 2`` is the 95 % interval of a calibrated std), and
    - (A2) outside the box h departs from the extension of its value at the box's edge by at
      most the fade slopes: ``|h_j(z) - h_j(zc) - (m_j(z) - m_j(zc))| <= sum_k L_jk |z_k -
      zc_k|``.

    Then ``|h_j - c_j| <= |h_j|`` at every state, and ``<= 2 beta s_j`` inside the box where
    the cap does not bind: the
    disturbance the loop sees is never larger than without compensation. For
    ``V = e^T P e`` (``A^T P + P A = -I`` of the error system ``(e, e')``),
    ``V' <= -|z|^2 + 2 |z| |P B| |h - c|``, so V decreases outside the ball of radius
    ``2 |P B| |h|``, the uncompensated loop's: the compensated ultimate bound is at most the
    uncompensated one's. Without (A1)-(A2), ``|c_j| <= min(|m_j|, c_max_j)``, ``c = 0`` exactly
    (the uncompensated law, bit for bit) once ``sum_k L_jk |z_k - zc_k| >= |m_j|``, and
    moving outward from the box along any input the slope of c is at most ``slope_margin``
    times the loop's gain of that input (the clamped mean is constant there; the extension
    and the fade move c by at most half of it each): the guard cannot take more than that
    share of the loop's stiffness k1 or damping k2 outside the data. Inside the box the slope is the
    GP's; (A1) is what protects the loop there. With a nominal inertia ``M0`` different from
    the plant's ``M`` the error equation has ``M^-1 M0 c``: the property holds while
    ``M^-1 M0`` shrinks c (``M >= M0``, a heavier plant), otherwise ``beta`` must absorb the
    overshoot. The std is evaluated every ``std_every`` ticks (O(n^2) exact, O(m^2) sparse)
    and held in between (10 ms by default: the state moves a small part of a length scale).

    Design (docs/generalization.md): the confidence enters as a bound subtracted from the
    mean, as in the robustifying terms sized by the GP variance (Beckers, Kulic and Hirche,
    Automatica 2019; Umlauft and Hirche, IEEE TAC 2020; Giacomuzzo et al. 2025), not as a
    ratio to ``|m|``, which is near 1 wherever h has a large offset.

    Parameters
    ----------
    gp, features
        As :class:`GPCompensation`.
    beta : float
        Width of the confidence bound in latent stds (>= 0).
    slope_margin : float
        Fade slopes outside the box as a share of the loop's gains, ``0 < slope_margin < 1``.
    gains : (float, float)
        The loop's ``(k1, k2)`` (> 0); :class:`FeedbackLinearization` checks they are its own.
    envelope : (array-like, array-like), optional
        ``(lo, hi)`` of the box over ``features``; the training inputs' bounding box by
        default.
    std_every : int
        Control ticks between evaluations of the std (>= 1).
    std_scale : array-like of shape (2,), optional
        Factors (> 0) on the GP's std per output, a calibration of it (for example
        :attr:`rehabgp.gp.ConformalScale.scale_`); applied in the compiled model and in
        :meth:`evaluate`. Default 1.
    confidence : optional
        Deprecated (the thresholds on ``std / |mean|`` of the law before 0.5): ignored
        with a DeprecationWarning.
    """

    name = "gp_confident"
    source = SOURCE_CONFIDENT

    def __init__(self, gp, features=("t", "q1", "q2"), beta: float = 0.5,
                 slope_margin: float = 0.5, gains=(30.0, 10.0), envelope=None,
                 std_every: int = 10, std_scale=None, confidence=None) -> None:
        super().__init__(gp, features, with_std=True)
        if confidence is not None:
            warnings.warn("confidence (the std / |mean| thresholds) is deprecated and ignored: "
                          "the guarded law uses beta and slope_margin", DeprecationWarning,
                          stacklevel=2)
        self.beta, self.slope_margin = self.check_guard(beta, slope_margin)
        k = as_array("gains", gains, shape=(2,))
        if not np.all(k > 0):
            raise ValueError(f"gains must be (k1, k2) > 0, got {k.tolist()}")
        self.gains = (float(k[0]), float(k[1]))
        self.std_every = check_int("std_every", std_every, low=1)
        scale = np.ones(2) if std_scale is None else as_array("std_scale", std_scale,
                                                                 shape=(2,))
        if not np.all(scale > 0):
            raise ValueError(f"std_scale must be > 0, got {scale.tolist()}")
        self.std_scale = scale
        if np.any(scale != 1.0):  # the std is y_scale sqrt(sigma2 (...)): only it changes
            self._model = self._model._replace(sigma2=self._model.sigma2 * scale**2)
        d = len(self.features)
        if envelope is None:
            X = np.asarray(gp.X_train_, float)
            lo, hi = X.min(axis=0), X.max(axis=0)
        else:
            if not isinstance(envelope, tuple | list) or len(envelope) != 2:
                raise TypeError(f"envelope must be (lo, hi), got {describe(envelope)}")
            lo, hi = (as_array(f"envelope[{i}]", e, shape=(d,)) for i, e in enumerate(envelope))
            if not np.all(lo <= hi):
                raise ValueError(f"envelope must have lo <= hi, got {lo.tolist()}, "
                                 f"{hi.tolist()}")
        self.lo, self.hi = np.array(lo, float), np.array(hi, float)
        gain = np.array([0.0 if f == "t" else self.gains[1] if f.startswith("qd")
                         else self.gains[0] for f in self.features])
        cap = self.slope_margin * gain  # outside the box: half to the extension, half to fade
        self.ext = np.tile(cap / 2, (2, 1))
        self.slope = np.clip(self._data_slopes(gp, self.lo, self.hi), SLOPE_FLOOR * cap,
                             cap) / 2
        self.c_max = np.abs(np.asarray(gp.y_train_, float).reshape(-1, 2)).max(axis=0)

    @staticmethod
    def _data_slopes(gp, lo, hi) -> np.ndarray:
        """(2, d) the largest slope of the GP mean along each input over its training inputs
        (central differences): the rate at which the data say h changes."""
        X = np.asarray(gp.X_train_, float)
        n, d = X.shape
        step = 1e-2 * np.maximum(hi - lo, 1e-6)  # the rate over 1 % of the box
        pts = np.repeat(X[None], 2 * d, axis=0)
        for k in range(d):
            pts[2 * k, :, k] += step[k]
            pts[2 * k + 1, :, k] -= step[k]
        m = np.asarray(gp.predict(pts.reshape(-1, d))).reshape(2 * d, n, 2)
        return np.stack([np.abs(m[2 * k] - m[2 * k + 1]).max(axis=0) / (2 * step[k])
                         for k in range(d)], axis=1)

    @staticmethod
    def check_guard(beta, slope_margin) -> tuple[float, float]:
        """``(beta, slope_margin)`` checked: ``beta >= 0``, ``0 < slope_margin < 1``."""
        beta = check_real("beta", beta, low=0.0)
        slope_margin = check_real("slope_margin", slope_margin, low=0.0, low_inclusive=False)
        if not slope_margin < 1.0:
            raise ValueError(f"slope_margin must be < 1 (a share of the loop's gains), got "
                             f"{slope_margin}")
        return beta, slope_margin

    def params(self, ctx=None) -> BuiltinParams:
        return _builtin_params(self.source, self.gp_params(), lo=self.lo, hi=self.hi,
                               slope=self.slope, ext=self.ext, beta=self.beta,
                               c_max=self.c_max, std_every=float(self.std_every))

    def _state_sizes(self) -> dict[str, int]:
        # the GP scratch, the clamped input, dist, [countdown, std1, std2] and the edge
        # extension's scratch
        d = len(self.features)
        return {**super()._state_sizes(), "zc": d, "dist": 2, "held": 3, "tz": d, "tm": 2,
                "acc": 2}

    def evaluate(self, X) -> dict:
        """The law at inputs ``X`` (n, d) (columns :attr:`features`; for a run: its logged
        time and measured state), the std at every point, by the compiled kernel's functions.

        Returns a dict of (n, 2) arrays: ``c`` the compensation, ``mean`` and ``std`` the GP's
        at the clamped input, ``dist`` the weighted distance outside the box and ``weight``
        ``c / mean`` (0 where the mean is 0).
        """
        X = np.ascontiguousarray(as_array("X", X, shape=(None, len(self.features))))
        out = np.empty((X.shape[0], 4, 2))
        guard_batch(self._model, self.lo, self.hi, self.slope, self.ext, self.beta,
                    self.c_max, X, point_workspace(self._model), out)
        c, mean = out[:, 0], out[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            weight = np.where(mean != 0.0, c / mean, 0.0)
        return {"c": c, "mean": mean, "std": out[:, 2], "dist": out[:, 3], "weight": weight}

    def weights(self, X) -> tuple[np.ndarray, np.ndarray]:
        """``(weight, std)`` (n, 2) at inputs ``X``: the share ``c / mean`` of the mean the
        guard applies and the latent std (:meth:`evaluate`)."""
        ev = self.evaluate(X)
        return ev["weight"], ev["std"]

    def to_dict(self) -> dict:
        return {**super().to_dict(), "beta": self.beta, "slope_margin": self.slope_margin,
                "gains": list(self.gains), "envelope": [self.lo.tolist(), self.hi.tolist()],
                "c_max": self.c_max.tolist(), "std_every": self.std_every,
                "std_scale": self.std_scale.tolist()}


class OnlineGPCompensation(ConfidentGPCompensation):
    """:class:`ConfidentGPCompensation` on a GP that keeps learning during the exercise.

    The kernel and its guard are the confident one's, on the current model: the identified
    box is that of the model's training inputs, so it grows with the samples the exercise
    adds (the guard compensates only where the data are). The learning happens between
    segments of the run
    (:func:`rehabgp.experiments.pipeline.run_online`): the estimator and the sampler keep running,
    and after each segment of ``segment`` s its integrate-and-dump samples are *admitted* where
    the GP is unsure or wrong, ``|y - mean| > admit_error * sigma_pred`` (``sigma_pred`` the
    predictive std of a new sample, noise included) or ``std > admit_std * sigma_n`` (latent std
    against the training noise), and added with :meth:`UniversalKriging.update` at fixed
    hyperparameters. The model keeps at most ``max_samples`` samples: beyond that the oldest are
    dropped first (the identification data go first, so the model follows the exercise being
    done). With ``refit_every > 0`` the hyperparameters are re-estimated after every
    ``refit_every``-th segment, between segments (seeded, so deterministic); 0 never refits.

    Parameters
    ----------
    gp : UniversalKriging
        The fitted exact GP (``update`` needs it); it is copied, the caller's model is not
        changed.
    features, beta, slope_margin, gains, confidence
        As :class:`ConfidentGPCompensation`.
    segment : float
        Length of a learning segment in s (> 0).
    max_samples : int
        Data budget of the model (>= 2).
    admit_error, admit_std : float
        Admission thresholds (> 0), in predictive stds and in noise stds.
    refit_every : int
        Segments between hyperparameter refits (>= 0; 0: never).
    """

    name = "gp_online"
    #: the online-learning settings (``[control] online_<name>`` in a configuration)
    OPTIONS = ("segment", "max_samples", "admit_error", "admit_std", "refit_every")

    def __init__(self, gp, features=("t", "q1", "q2"), beta: float = 0.5,
                 slope_margin: float = 0.5, gains=(30.0, 10.0), segment: float = 0.5,
                 max_samples: int = 600, admit_error: float = 2.0, admit_std: float = 1.0,
                 refit_every: int = 0, confidence=None) -> None:
        if gp is not None and not hasattr(gp, "update"):
            raise TypeError(f"compensation 'gp_online' needs a GP with update() "
                            f"(UniversalKriging, [gp] model = 'exact'), got {describe(gp)}")
        super().__init__(gp, features, beta, slope_margin, gains, confidence=confidence)
        opts = self.check_options(segment, max_samples, admit_error, admit_std, refit_every)
        self.segment, self.max_samples, self.admit_error, self.admit_std, \
            self.refit_every = opts

    @staticmethod
    def check_options(segment, max_samples, admit_error, admit_std, refit_every) -> tuple:
        """The online-learning settings checked (ValueError / TypeError naming the argument)."""
        return (check_real("segment", segment, low=0.0, low_inclusive=False),
                check_int("max_samples", max_samples, low=2),
                check_real("admit_error", admit_error, low=0.0, low_inclusive=False),
                check_real("admit_std", admit_std, low=0.0, low_inclusive=False),
                check_int("refit_every", refit_every, low=0))

    def with_gp(self, gp) -> OnlineGPCompensation:
        """The same settings on another fitted model (the next segment's)."""
        return OnlineGPCompensation(gp, self.features, self.beta, self.slope_margin,
                                    self.gains, self.segment, self.max_samples,
                                    self.admit_error, self.admit_std, self.refit_every)

    def admit(self, X, Y) -> np.ndarray:
        """Boolean mask (n,) of the samples ``(X, Y)`` worth adding: unsure or wrong there."""
        X = as_array("X", X, shape=(None, len(self.features)))
        Y = as_array("Y", Y, shape=(X.shape[0], 2))
        mean, sd_new = self.gp.predict(X, return_std=True, include_noise=True)
        _, sd = self.gp.predict(X, return_std=True)
        wrong = np.abs(Y - mean) > self.admit_error * sd_new
        unsure = sd > self.admit_std * noise_std(self.gp)
        return np.any(wrong | unsure, axis=1)

    def to_dict(self) -> dict:
        return {**super().to_dict(), "segment": self.segment, "max_samples": self.max_samples,
                "admit_error": self.admit_error, "admit_std": self.admit_std,
                "refit_every": self.refit_every}


#: registry of the compensation names accepted by FeedbackLinearization and the config
COMPENSATIONS = {"none": NoCompensation, "estimate": EstimatorCompensation,
                 "gp": GPCompensation, "gp_confident": ConfidentGPCompensation,
                 "gp_online": OnlineGPCompensation, "oracle": OracleCompensation}
#: old compensation name -> its name now (accepted with a DeprecationWarning until 0.9.0)
RENAMED_COMPENSATIONS = {"fte": "estimate"}
#: the names whose component needs a fitted GP
GP_COMPENSATIONS = tuple(n for n, c in COMPENSATIONS.items() if issubclass(c, GPCompensation))


def compensation_name(name, where: str = "compensation"):
    """``name`` with an old spelling of :data:`RENAMED_COMPENSATIONS` replaced by the new one
    (with a DeprecationWarning naming it, ``where`` saying where it was given); anything else
    unchanged (a wrong name is refused by whoever checks it against :data:`COMPENSATIONS`)."""
    if isinstance(name, str) and name in RENAMED_COMPENSATIONS:
        new = RENAMED_COMPENSATIONS[name]
        warn_deprecated(f"{where} {name!r}", f"{new!r} (the same compensation: the output of "
                        f"whichever estimator runs)", UNRELEASED, stacklevel=4)
        return new
    return name


def make_compensation(spec, gp=None, features=("t", "q1", "q2"), **options) -> Compensation:
    """A :class:`Compensation` from a component or a name of :data:`COMPENSATIONS`.

    ``options`` go to the constructor (``beta``, ``slope_margin`` and ``gains`` of
    "gp_confident"; also ``segment``, ``max_samples``, ``admit_error``, ``admit_std``,
    ``refit_every`` of "gp_online"; ``lead`` of "oracle").
    """
    if isinstance(spec, Compensation):
        return spec
    name = check_choice("compensation", compensation_name(spec), tuple(COMPENSATIONS))
    if name in GP_COMPENSATIONS:
        return COMPENSATIONS[name](gp, features, **options)
    if options and not inspect.signature(COMPENSATIONS[name]).parameters:
        raise TypeError(f"compensation {name!r} takes no options, got {sorted(options)}")
    return COMPENSATIONS[name](**options)


def __getattr__(name):
    if name == "confidence_weight":  # the law before 0.5, kept for old code
        warnings.warn("confidence_weight (relative to |mean|) is deprecated: the guarded law "
                      "is guarded_value", DeprecationWarning, stacklevel=2)
        return _legacy_confidence_weight
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
