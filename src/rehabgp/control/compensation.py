"""Compensation sources: where the controller's estimate of h comes from.

Each is a :class:`~rehabgp.sim.components.Compensation` component whose ``value`` kernel fills
``out = [c1, c2, std1, std2]`` at every control tick: nothing, the estimator's raw output, the
learned GP's mean at the measured state (through its allocation-free compiled predictor), the
GP's mean weighted by its confidence (``gp_confident``; ``gp_online`` is the same law on a model
that keeps learning between segments of the run, see
:func:`rehabgp.experiments.pipeline.run_online`), or the true h (an oracle, for reference only).

The built-ins share one kernel, :func:`builtin_value`, which picks the source from its
parameters (:class:`BuiltinParams`) at run time: every built-in compensation then runs in the same
compiled loop (one compile per dynamics and estimator instead of one per compensation too); the
branch, taken once per control tick and always the same way, is inlined into the loop.
"""

from __future__ import annotations

import math
from typing import ClassVar, NamedTuple

import numpy as np
from numba import njit

from rehabgp._validation import as_array, check_choice, check_int, check_real, describe
from rehabgp.gp.point import PointModel, point_mean, point_mean_std, point_workspace
from rehabgp.sim.components import Compensation

__all__ = [
    "COMPENSATIONS",
    "GP_COMPENSATIONS",
    "GP_FEATURES",
    "BuiltinParams",
    "ConfidentGPCompensation",
    "EstimatorCompensation",
    "GPCompensation",
    "NoCompensation",
    "OnlineGPCompensation",
    "OracleCompensation",
    "builtin_value",
    "check_features",
    "confidence_weight",
    "feature_value",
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
    out[0], out[1], out[2], out[3] = h[0], h[1], 0.0, 0.0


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
    """The tick's GP input written into the scratch ``s``; returns (z, work, mean, std) views."""
    feat = p.features
    d, nw = feat.shape[0], p.n_work
    z, work = s[:d], s[d:d + nw]
    for j in range(d):
        z[j] = feature_value(feat[j], t, y[0], y[1], y[2], y[3])
    return z, work, s[d + nw:d + nw + 2], s[d + nw + 2:d + nw + 4]


@njit(cache=True, error_model="numpy")
def gp_point(t, y, p, s):  # pragma: no cover - compiled
    """GP mean (and std when ``p.with_std``) at the tick's input; returns (mean, std) views.

    ``s`` is the scratch laid out by :meth:`GPCompensation.state_size`: the input point, the
    predictor's workspace, the two means and the two stds.
    """
    z, work, mean, std = _gp_input(t, y, p, s)
    if p.with_std:
        point_mean_std(p.model, z, work, mean, std)
    else:
        point_mean(p.model, z, work, mean)
        std[0], std[1] = math.nan, math.nan
    return mean, std


@njit(cache=True, error_model="numpy")
def _gp_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    mean, std = gp_point(t, y, p, s)
    out[0], out[1], out[2], out[3] = mean[0], mean[1], std[0], std[1]


@njit(cache=True, error_model="numpy")
def confidence_weight(mean, std, k_min, k_max):  # pragma: no cover - compiled
    """``clip((k_max |m| - std) / ((k_max - k_min) |m|), 0, 1)``: 1 where the std is at most
    ``k_min |m|``, 0 where it is at least ``k_max |m|`` (and at ``m = 0``)."""
    a = abs(mean)
    if not a > 0.0:
        return 0.0
    w = (k_max * a - std) / ((k_max - k_min) * a)
    return min(1.0, max(0.0, w))


@njit(cache=True, error_model="numpy")
def _confident_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    # the mean at every tick; the std (O(n^2)) every p.std_every ticks, held in between in
    # the last 5 floats of s: [ticks until the next std, w1, w2, std1, std2]
    z, work, mean, std = _gp_input(t, y, p.gp, s)
    held = s[s.shape[0] - 5:]
    if held[0] <= 0.0:
        point_mean_std(p.gp.model, z, work, mean, std)
        for j in range(2):
            held[1 + j] = confidence_weight(mean[j], std[j], p.k_min, p.k_max)
            held[3 + j] = std[j]
        held[0] = p.std_every
    else:
        point_mean(p.gp.model, z, work, mean)
    held[0] -= 1.0
    for j in range(2):
        out[j] = held[1 + j] * mean[j]
        out[2 + j] = held[3 + j]


#: source codes of :func:`builtin_value` (``BuiltinParams.source``)
SOURCE_NONE, SOURCE_ESTIMATOR, SOURCE_ORACLE, SOURCE_GP, SOURCE_CONFIDENT = range(5)


@njit(inline="always", error_model="numpy")
def builtin_value(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    """The ``value`` kernel of every built-in compensation: the source ``p.source`` picks.

    Inlined, so that the loop passes only the chosen source's parameters to a call (the whole
    bundle, copied at every tick, cost 8 % of the steps per second)."""
    src = p.source
    if src == SOURCE_CONFIDENT:
        _confident_value(t, y, est, h, p, s, out)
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
    """Parameters of :func:`builtin_value`: one type for every source, so one compiled loop."""

    source: int  #: SOURCE_NONE, SOURCE_ESTIMATOR, SOURCE_ORACLE, SOURCE_GP or SOURCE_CONFIDENT
    gp: GPParams  #: the GP's (empty arrays for a source without one)
    k_min: float  #: confident source: std / |mean| at and below which the mean is applied in full
    k_max: float  #: confident source: std / |mean| at and above which nothing is applied
    std_every: float  #: confident source: control ticks between evaluations of the std


# the GP parameters of a source without a GP: empty arrays of the ranks of a fitted model's
_NO_GP = GPParams(np.zeros(0, dtype=np.int64), PointModel(
    centers=np.zeros((0, 0)), x_shift=np.zeros(0), x_scale=np.zeros(0), omega=np.zeros((0, 0)),
    alpha=np.zeros((0, 0)), beta=np.zeros((0, 0)), trend_code=0, y_shift=np.zeros(0),
    y_scale=np.zeros(0), L1=np.zeros((0, 0, 0)), L2=np.zeros((0, 0, 0)), c2=np.zeros(0),
    Ft=np.zeros((0, 0, 0)), G=np.zeros((0, 0, 0)), sigma2=np.zeros(0), noise=np.zeros(0),
    centers_t=np.zeros((0, 0))), 0, False)


class _BuiltinCompensation(Compensation):
    """A compensation computed by :func:`builtin_value` with the source :attr:`source`."""

    source: ClassVar[int] = SOURCE_NONE

    def kernels(self):
        return {"value": builtin_value}

    def params(self, ctx=None) -> BuiltinParams:
        return BuiltinParams(self.source, _NO_GP, 0.0, 0.0, 0.0)


class NoCompensation(_BuiltinCompensation):
    """No compensation: ``c = 0``."""

    name = "none"


class EstimatorCompensation(_BuiltinCompensation):
    """The estimator's raw output ``h_hat`` (needs an estimator in the loop)."""

    name = "fte"
    source = SOURCE_ESTIMATOR
    needs_estimator = True


class OracleCompensation(_BuiltinCompensation):
    """The true h at the tick (a reference that no real controller has)."""

    name = "oracle"
    source = SOURCE_ORACLE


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
        return BuiltinParams(self.source, self.gp_params(), 0.0, 0.0, 0.0)

    def state_size(self) -> int:
        # scratch: the input point, the predictor's workspace, two means, two stds
        return len(self.features) + self._n_work + 4

    def to_dict(self) -> dict:
        return {"type": type(self).__name__, "name": self.name,
                "features": list(self.features), "with_std": self.with_std}


def noise_std(gp) -> np.ndarray:
    """Per-output std of the training targets' noise of a fitted GP, ``sqrt(sigma2 nugget)``,
    in the outputs' units (the scale of :class:`ConfidentGPCompensation`'s thresholds)."""
    if getattr(gp, "nugget_", None) is None:
        raise ValueError("gp must be fitted")
    return np.sqrt(np.asarray(gp.sigma2_, float) * np.asarray(gp.nugget_, float)).reshape(-1)


class ConfidentGPCompensation(GPCompensation):
    """The GP mean weighted by the GP's confidence in it at the current state, per joint.

    ``c_j = w_j m_j`` with ``w_j = clip((k_max |m_j| - std_j) / ((k_max - k_min) |m_j|), 0, 1)``
    (0 at ``m_j = 0``), where ``m`` and ``std`` are the predictive mean and latent std at the
    tick's input and ``(k_min, k_max) = confidence``. ``out[2:4]`` is the std, so the weight can
    be recomputed from a run (:meth:`weights`). The mean is evaluated at every tick (O(n d));
    the std, which costs O(n^2) for the exact model and changes on the scale of the length
    scales, every ``std_every`` ticks, the weight held in between.

    Why this law. The GP's posterior says h is ``m +- std``; the compensation is worth
    applying where that interval is clear of zero, i.e. where the model is sure that there is
    something to cancel and of its sign. With the default ``(0.5, 1.0)`` the mean is applied in
    full while it is at least two stds from zero (its 95 % interval, 1.96 std, excludes "no
    compensation") and not at all once zero is within one std; in between the blend is
    continuous in the state (also through ``m = 0``, where ``c = w m`` is 0 either way), so the
    torque has no jumps. With ``w = 0`` the law is *exactly* the uncompensated feedback
    linearisation of the nominal model, whose closed loop ``e'' + k2 e' + k1 e = h`` is the
    baseline being compared against. Far from the data the std rises to the prior std (plus
    the trend's uncertainty) and the term is removed unless the mean stands out of it; where
    ``w < 1`` near a zero of h the term given up is at most ``k_max std``, the model's own
    error scale. The thresholds are relative to the mean, not to the targets' noise: with
    accurate targets (``IntegrateAndDump(target="corrected")``) the noise std is tiny and a
    noise-relative threshold would back off everywhere but on the training points. The law is
    only as good as the std's calibration (checked by the coverage95 of unseen exercises).

    Parameters
    ----------
    gp, features
        As :class:`GPCompensation`.
    confidence : (float, float)
        ``(k_min, k_max)`` with ``0 <= k_min < k_max``: the thresholds on ``std / |mean|``.
    std_every : int
        Control ticks between evaluations of the std (>= 1).
    std_scale : array-like of shape (2,), optional
        Factors (> 0) on the GP's std per output, a calibration of it (for example
        :attr:`rehabgp.gp.ConformalScale.scale_`); applied in the compiled model and in
        :meth:`weights`. Default 1.
    """

    name = "gp_confident"
    source = SOURCE_CONFIDENT

    def __init__(self, gp, features=("t", "q1", "q2"), confidence=(0.5, 1.0),
                 std_every: int = 10, std_scale=None) -> None:
        super().__init__(gp, features, with_std=True)
        self.confidence = self.check_confidence(confidence)
        self.std_every = check_int("std_every", std_every, low=1)
        scale = np.ones(2) if std_scale is None else as_array("std_scale", std_scale,
                                                                 shape=(2,))
        if not np.all(scale > 0):
            raise ValueError(f"std_scale must be > 0, got {scale.tolist()}")
        self.std_scale = scale
        if np.any(scale != 1.0):  # the std is y_scale sqrt(sigma2 (...)): only it changes
            self._model = self._model._replace(sigma2=self._model.sigma2 * scale**2)

    @staticmethod
    def check_confidence(confidence) -> tuple[float, float]:
        """``confidence`` checked: ``(k_min, k_max)`` with ``0 <= k_min < k_max``."""
        k = as_array("confidence", confidence, shape=(2,))
        if not 0 <= k[0] < k[1]:
            raise ValueError(f"confidence must be (k_min, k_max) with 0 <= k_min < k_max, "
                             f"got {k.tolist()}")
        return float(k[0]), float(k[1])

    def params(self, ctx=None) -> BuiltinParams:
        return BuiltinParams(self.source, self.gp_params(), *self.confidence,
                             float(self.std_every))

    def state_size(self) -> int:
        # the GP scratch, then the held [countdown, w1, w2, std1, std2]
        return super().state_size() + 5

    def weights(self, X) -> tuple[np.ndarray, np.ndarray]:
        """The weights ``w`` (n, 2) and latent std (n, 2) the kernel applies at inputs ``X``.

        ``X`` has one row per point and the columns :attr:`features` (for a run: the measured
        state and time of its logged ticks).
        """
        X = as_array("X", X, shape=(None, len(self.features)))
        mean, std = self.gp.predict(X, return_std=True)
        mean, std = (np.asarray(a).reshape(X.shape[0], 2) for a in (mean, std))
        std = std * self.std_scale
        k_min, k_max = self.confidence
        a = np.abs(mean)
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(a > 0, np.clip((k_max * a - std) / ((k_max - k_min) * a), 0, 1), 0.0)
        return w, std

    def to_dict(self) -> dict:
        return {**super().to_dict(), "confidence": list(self.confidence),
                "std_every": self.std_every, "std_scale": self.std_scale.tolist()}


class OnlineGPCompensation(ConfidentGPCompensation):
    """:class:`ConfidentGPCompensation` on a GP that keeps learning during the exercise.

    The kernel is the confident one; the learning happens between segments of the run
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
    features, confidence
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

    def __init__(self, gp, features=("t", "q1", "q2"), confidence=(0.5, 1.0),
                 segment: float = 0.5, max_samples: int = 600, admit_error: float = 2.0,
                 admit_std: float = 1.0, refit_every: int = 0) -> None:
        if gp is not None and not hasattr(gp, "update"):
            raise TypeError(f"compensation 'gp_online' needs a GP with update() "
                            f"(UniversalKriging, [gp] method = 'exact'), got {describe(gp)}")
        super().__init__(gp, features, confidence)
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
        return OnlineGPCompensation(gp, self.features, self.confidence, self.segment,
                                    self.max_samples, self.admit_error, self.admit_std,
                                    self.refit_every)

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
COMPENSATIONS = {"none": NoCompensation, "fte": EstimatorCompensation, "gp": GPCompensation,
                 "gp_confident": ConfidentGPCompensation, "gp_online": OnlineGPCompensation,
                 "oracle": OracleCompensation}
#: the names whose component needs a fitted GP
GP_COMPENSATIONS = tuple(n for n, c in COMPENSATIONS.items() if issubclass(c, GPCompensation))


def make_compensation(spec, gp=None, features=("t", "q1", "q2"), **options) -> Compensation:
    """A :class:`Compensation` from a component or a name of :data:`COMPENSATIONS`.

    ``options`` go to the constructor of a GP compensation (``confidence`` of "gp_confident";
    also ``segment``, ``max_samples``, ``admit_error``, ``admit_std``, ``refit_every`` of
    "gp_online").
    """
    if isinstance(spec, Compensation):
        return spec
    name = check_choice("compensation", spec, tuple(COMPENSATIONS))
    if name in GP_COMPENSATIONS:
        return COMPENSATIONS[name](gp, features, **options)
    if options:
        raise TypeError(f"compensation {name!r} takes no options, got {sorted(options)}")
    return COMPENSATIONS[name]()
