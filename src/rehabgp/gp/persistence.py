"""Saving and loading a fitted kriging model (one npz container per model, atomically).

Format 3 (this release) stores every fitted array and copies it back on load, so a loaded
model predicts bit for bit what the saved one predicts. The older formats each have one
reader: format 2 (rehabgp 0.2-0.4: the shared container with the data, the scaling and the
hyperparameters) by :meth:`Persistence._restore_refactorised`, and format 1 (rehabgp 0.1:
a plain npz with ``theta`` names, exact model only) by :func:`read_format_1`, which turns it
into format 2's metadata and arrays. Both refactorise at the stored hyperparameters.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from numbers import Integral

import numpy as np

from .._io import FormatError, load_container, save_container
from .._validation import as_array, describe
from .factor import _blas_threads
from .trend import TREND_CODES, polynomial_basis

__all__ = ["MAX_LOAD_FACTOR_BYTES", "Persistence", "read_format_1"]


class Persistence:
    """``save``/``load`` of :class:`~rehabgp.gp.base.KrigingBase`; each model supplies its
    own arrays through the hooks ``_model_state``, ``_model_shapes``, ``_restore_model``
    (format 3) and ``_restore_extra`` (format 2)."""

    _FORMAT = ""
    _FORMAT_VERSION = 3

    def _meta(self) -> dict:
        meta = {}
        for k in self._PARAMS:
            v = getattr(self, k)
            if isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, tuple):
                v = list(v)
            elif k == "random_state" and not (v is None or isinstance(v, Integral)):
                v = None  # a Generator is not serialisable
            elif isinstance(v, np.generic):
                v = v.item()
            meta[k] = v
        return {"params": meta, "y1d": bool(self._y1d)}

    def save(self, path, info: dict | None = None):
        """Save the fitted model to ``path`` (an npz container, exactly that name), atomically.

        The file (format version 3) holds the format name and version, the constructor
        arguments and every fitted array that :meth:`predict`, ``update`` and
        :meth:`point_model` use, as they are in memory (the data, the scaling, the
        hyperparameters, the factors and weights, the fitted attributes), with a SHA-256
        digest of them: :meth:`load` copies them back and recomputes nothing, so the loaded
        model predicts bit for bit what this one predicts, on any CPU. A
        ``numpy.random.Generator`` random_state is stored as None. Missing parent folders are
        created; the file is written to a temporary file in the same folder and moved into
        place.

        Parameters
        ----------
        path : str or Path
        info : dict, optional
            JSON-serialisable description of how the model is meant to be used, stored in the
            metadata and returned by :meth:`read_info` (the pipeline stores what
            :class:`rehabgp.Compensator` needs: the GP's input features, the nominal robot
            parameters and the confidence thresholds). Files without it stay readable.

        Raises
        ------
        ValueError
            Unfitted model, callable trend (not serialisable), or ``info`` not a JSON table.
        """
        self._check_fitted()
        if self._trend_code < 0:
            raise ValueError("save() needs a named trend; a callable trend cannot be saved")
        meta = self._meta()
        if info is not None:
            if not isinstance(info, dict):
                raise TypeError(f"info must be a dict, got {describe(info)}")
            try:
                meta["info"] = json.loads(json.dumps(info, allow_nan=False))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"info must be JSON-serialisable: {exc}") from None
        arrays = self._state()
        meta["digest"] = _digest(meta, arrays)
        # stored, not deflated: factors are noise-like bits (deflate saved 4 % of 8 MB at
        # n = 1000 and took 30 times as long, 0.73 s against 0.024 s, measured)
        return save_container(path, self._FORMAT, self._FORMAT_VERSION, meta, arrays,
                              compress=False)

    @classmethod
    def read_info(cls, path) -> dict:
        """The ``info`` table stored by :meth:`save` (empty if none was given)."""
        meta = cls._read(path)[0]
        info = meta.get("info", {})
        if not isinstance(info, dict):
            raise FormatError(f"{path}: the stored info is not a table")
        return info

    @classmethod
    def load(cls, path):
        """Load a model written by :meth:`save` (any format version).

        Version 3 (this release): the stored arrays are checked (names, shapes, finiteness,
        digest) and copied back, nothing is recomputed. Versions 1 and 2 stored only the data,
        the scaling and the hyperparameters: the model is refactorised at those
        hyperparameters (as ``fit(optimize=False)`` would) and its log-likelihood checked
        against the stored one to within the round-off of a refactorisation (see
        ``_restore_refactorised``), so it predicts what the saved model predicted to
        round-off, not bit for bit.

        Raises
        ------
        rehabgp._io.FormatError
            (a ``ValueError``) The file is missing, corrupt, of another kind, of an unknown
            format version, or internally inconsistent.
        """
        meta, arrays, version = cls._read(path)
        need = cls._factor_bytes(arrays)
        if need > MAX_LOAD_FACTOR_BYTES:
            raise FormatError(
                f"{path}: rebuilding this model's factorisation needs {need / 2**30:.3g} GiB "
                f"(X of shape {np.shape(arrays.get('X'))}), more than load() allocates "
                f"({MAX_LOAD_FACTOR_BYTES / 2**30:g} GiB); a model this large is a forged "
                f"file or needs the sparse GP")
        try:
            params = {k: (tuple(v) if isinstance(v, list) and k.endswith("bounds") else v)
                      for k, v in meta["params"].items()}
            model = cls(**params)
            model._check_hyper()
            y1d = bool(meta["y1d"])
            if version >= 3:
                if meta.get("digest") != _digest(meta, arrays):
                    raise ValueError("the stored arrays do not match their digest (the file "
                                     "was altered after it was saved)")
                model._restore(arrays, y1d)
            else:
                model._restore_refactorised(arrays, y1d)
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            raise FormatError(f"{path}: not a valid {cls._FORMAT} file: {exc}") from None
        return model

    @classmethod
    def _read(cls, path):
        """``(metadata, arrays, format_version)`` of a saved model."""
        return load_container(path, cls._FORMAT, cls._FORMAT_VERSION, with_version=True)

    # format 3: every fitted array, copied back by _restore
    def _state(self) -> dict:
        """Every fitted array (format 3): the shared ones here, the model's own from
        :meth:`_model_state`; the fitted attributes under their own names."""
        state = {"X": self.X_train_, "Y": self.y_train_, "Xs": self._Xs, "B": self._B,
                 "Ys": self._Ys, "x_shift": self._x_shift, "x_scale": self._x_scale,
                 "y_shift": self._y_shift, "y_scale": self._y_scale, "omega_s": self._omega_s,
                 "lam_s": self._lam, "jitter_s": self._jitter, "sigma2_s": self._sigma2_s}
        state.update({k: np.asarray(getattr(self, k)) for k in _FITTED})
        state.update(self._model_state())
        return state

    def _state_shapes(self, n, d, m, p, y1d, data) -> dict:
        """The shape of every array of :meth:`_state` (sizes from ``n, d, m, p`` and, for the
        model's own, from ``data``)."""
        one = (lambda *s: s) if y1d else (lambda *s: (m, *s))
        return {"X": (n, d), "Y": (n, m), "Xs": (n, d), "B": (n, p), "Ys": (n, m),
                "x_shift": (d,), "x_scale": (d,), "y_shift": (m,), "y_scale": (m,),
                "omega_s": (m, d), "lam_s": (m,), "jitter_s": (m,), "sigma2_s": (m,),
                "omega_": one(d), "nugget_": one(), "jitter_": one(), "mu_": one(p),
                "sigma2_": one(), "log_likelihood_": one(), **self._model_shapes(n, d, m, p, data)}

    @classmethod
    def _factor_bytes(cls, arrays: dict) -> int:
        """Bytes of the matrices :meth:`load` rebuilds from ``arrays``, known before it builds
        them: n x n per output for the exact model."""
        n, outputs = _rows(arrays, "X"), _cols(arrays, "Y")
        return 8 * outputs * n * n

    def _restore(self, data: dict, y1d: bool) -> None:
        """Copy back the arrays of :meth:`_state` after checking their names and shapes."""
        n, d = np.shape(data["X"]) if np.ndim(data["X"]) == 2 else (-1, -1)
        m = np.shape(data["Y"])[1] if np.ndim(data["Y"]) == 2 else -1
        p = np.shape(data["B"])[1] if np.ndim(data["B"]) == 2 else -1
        if min(n, d, m, p) < 1:
            raise ValueError("X, Y and B must be non-empty 2-D arrays")
        shapes = self._state_shapes(n, d, m, p, y1d, data)
        if set(data) != set(shapes):
            raise ValueError(f"arrays missing: {sorted(set(shapes) - set(data))}, unknown: "
                             f"{sorted(set(data) - set(shapes))}")
        arr = {k: np.require(as_array(k, data[k], shape=s,
                                      allow_nonfinite=k == "log_likelihood_"), requirements="C")
               for k, s in shapes.items()}
        if np.any(arr["x_scale"] <= 0) or np.any(arr["y_scale"] <= 0):
            raise ValueError("scales must be > 0")
        self._y1d = y1d
        self._trend_code = TREND_CODES[self.trend]
        if polynomial_basis(np.zeros((1, d)), self._trend_code).shape[1] != p:
            raise ValueError(f"B must have as many columns as the {self.trend} trend has "
                             f"basis functions for d={d}, got {p}")
        self._x_shift, self._x_scale = arr["x_shift"], arr["x_scale"]
        self._y_shift, self._y_scale = arr["y_shift"], arr["y_scale"]
        self._Xs, self._B, self._p, self._Ys = arr["Xs"], arr["B"], p, arr["Ys"]
        self.X_train_, self.y_train_ = arr["X"], arr["Y"]
        self.n_features_in_, self.n_outputs_ = d, m
        fitted = {k: float(arr[k]) if arr[k].ndim == 0 else arr[k] for k in _FITTED}
        fitted["sigma2_s"] = arr["sigma2_s"]
        self._restore_model(arr, fitted)

    # formats 1 and 2: data, scaling and hyperparameters only
    def _restore_refactorised(self, data: dict, y1d: bool) -> None:
        """Rebuild a format-1 or -2 model: refactorise at the stored hyperparameters.

        Those files hold the data, the scaling, the hyperparameters (the nugget without the
        jitter, which the factorisation finds again) and the log-likelihood, which is checked.
        """
        X = as_array("X", data["X"], ndim=2)
        Y = as_array("Y", data["Y"], ndim=2)
        n, d = X.shape
        m = Y.shape[1]
        shapes = {"Y": (n, m), "x_shift": (d,), "x_scale": (d,), "y_shift": (m,),
                  "y_scale": (m,), "omega_s": (m, d), "lam": (m,), "log_likelihood": (m,)}
        arr = {k: as_array(k, data[k], shape=s, allow_nonfinite=k == "log_likelihood")
               for k, s in shapes.items()}
        if np.any(arr["x_scale"] <= 0) or np.any(arr["y_scale"] <= 0):
            raise ValueError("scales must be > 0")
        self._y1d = y1d
        self._trend_code = TREND_CODES[self.trend]
        self._set_data(X, Y, arr["x_shift"], arr["x_scale"], arr["y_shift"], arr["y_scale"])
        self._restore_extra(data)
        with _blas_threads(), warnings.catch_warnings():  # BLAS threads as at fit
            warnings.simplefilter("ignore", RuntimeWarning)  # jitter, if any, was warned at fit
            self._finalize(arr["omega_s"], arr["lam"])
        # The refactorisation reproduces the fit's log-likelihood only to round-off, which
        # grows with the conditioning: two backward-stable Cholesky factorisations of
        # K = R + lam I (another BLAS blocking, SIMD width or FMA) differ by |dK| ~ n eps |K|,
        # |K| <= n + lam, which moves log|K| and n log sigma2_hat by up to about
        # n kappa n eps with kappa(K) <= (n + lam) / lam (R is positive semi-definite with
        # entries <= 1; the sparse model's lam I + A A^T has the same bound). So a file saved
        # with a tiny nugget (jitter) is checked loosely, as its numbers allow; 1e-8 relative
        # covers the rest.
        ll_new = np.atleast_1d(self.log_likelihood_)
        lam = np.maximum(self._lam, 1e-300)
        tol = 1e-8 * (1.0 + np.abs(arr["log_likelihood"])) + \
            n * n * (n + lam) / lam * np.finfo(float).eps
        same = (ll_new == arr["log_likelihood"]) | (np.abs(ll_new - arr["log_likelihood"])
                                                   <= tol)
        if not np.all(same):
            raise ValueError("stored log-likelihood does not match the stored data")

    def _restore_extra(self, data: dict) -> None:
        """The model's own arrays of a format-1 or -2 file, before the refactorisation."""

    def _model_state(self) -> dict:  # pragma: no cover - every model defines it
        raise NotImplementedError

    def _model_shapes(self, n, d, m, p, data) -> dict:  # pragma: no cover - every model has it
        raise NotImplementedError

    def _restore_model(self, arr: dict, fitted: dict) -> None:  # pragma: no cover
        raise NotImplementedError


#: the fitted attributes, stored under their own names
_FITTED = ("omega_", "nugget_", "jitter_", "mu_", "sigma2_", "log_likelihood_")


def _digest(meta: dict, arrays: dict) -> str:
    """SHA-256 of the constructor arguments and of every array's name, dtype, shape and bytes."""
    h = hashlib.sha256(json.dumps([meta["params"], meta["y1d"]], sort_keys=True).encode())
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


#: the largest factorisation :meth:`Persistence.load` rebuilds, in bytes (1 GiB: an exact model of
#: 8192 training points with two outputs); checked from the arrays' shapes before any is built
MAX_LOAD_FACTOR_BYTES = 2**30


def _rows(arrays: dict, key: str) -> int:
    shape = np.shape(arrays.get(key, ()))
    return int(shape[0]) if len(shape) >= 1 else 0


def _cols(arrays: dict, key: str) -> int:
    shape = np.shape(arrays.get(key, ()))
    return int(shape[1]) if len(shape) >= 2 else 1



def read_format_1(path, format_name: str):
    """``(metadata, arrays)`` of a format-1 file (plain npz, ``theta`` names), else None.

    The metadata are those of format 2 (the 0.1 keywords under their names of today), so the
    file is then read as a format-2 one (:meth:`Persistence._restore_refactorised`).
    """
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception:
        return None
    if str(data.get("format", "")) != format_name or int(data.get("format_version", -1)) != 1:
        return None
    try:
        t0, tb = data["theta0"], data["theta_bounds"]
        nug, rs = float(data["nugget"]), int(data["random_state"])
        params = {
            "trend": str(data["trend"]),
            "omega0": None if np.all(np.isnan(t0)) else (float(t0) if t0.ndim == 0
                                                         else t0.tolist()),
            "omega_bounds": None if np.all(np.isnan(tb)) else [float(v) for v in tb],
            "nugget": "estimate" if nug < 0 else nug,
            "nugget_bounds": [float(v) for v in data["nugget_bounds"]],
            "optimize": bool(data["optimize"]), "n_restarts": int(data["n_restarts"]),
            "normalize": bool(data["normalize"]), "random_state": None if rs < 0 else rs,
        }
        return {"params": params, "y1d": bool(data["y1d"])}, data
    except (KeyError, ValueError, TypeError):
        return None
