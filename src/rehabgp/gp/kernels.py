"""Compiled squared-exponential correlation kernels (SPEC section 5, paper eq. 8).

``k(a, b) = exp(-sum_k omega_k (a_k - b_k)^2)``, evaluated in the model's internal (scaled)
units. Every kernel is built on the one helper :func:`wsqdist`; none checks its arguments (the
public classes validate before calling in). :func:`exp_neg` is an exponential that LLVM can
vectorise, for the compiled point predictors: numba's ``math.exp`` is a scalar libm call unless
llvmlite was built with Intel SVML support, which the PyPI llvmlite (0.50, numba 0.68) is not
(``llvmlite.binding.targets.has_svml()`` is False; loading Intel's ``libsvml.so`` from the
``icc_rt`` wheel leaves ``numba.config.USING_SVML`` False: measured).
"""

from __future__ import annotations

import math

import numba
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

__all__ = ["corr_cross", "corr_sym", "exp_neg", "grad_cross", "grad_log_omega", "wsqdist",
           "wsqdist_t"]

_LOG2E = 1.4426950408889634
#: ln 2 split in two (Cody-Waite): k * _LN2_HI is exact for |k| < 2^20
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
#: adding 1.5 * 2^52 rounds a double of magnitude < 2^51 to an integer held in the low mantissa bits
_SHIFTER = 6755399441055744.0
#: below this exp underflows to a subnormal: :func:`exp_neg` returns 0 (absolute error < 2.3e-308)
EXP_NEG_MIN = -708.39
#: degree-11 Chebyshev fit of exp on [-ln2/2, ln2/2] (highest degree first; mpmath.chebyfit,
#: 40 digits): fit error 3e-18, far below the 1.1e-16 of rounding
_EXP_POLY = (2.5110037605963777e-08, 2.763263963904103e-07, 2.755724091857897e-06,
             2.4801485482328494e-05, 0.00019841269890047113, 0.0013888888952314775,
             0.008333333333319601, 0.0416666666664881, 0.1666666666666668, 0.5000000000000019,
             1.0, 1.0)


@intrinsic
def _int_as_float(typingctx, i):
    """Reinterpret the bits of an int64 as a float64 (an LLVM bitcast: vectorises)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())
    return types.float64(types.int64), codegen


@intrinsic
def _float_as_int(typingctx, f):
    """Reinterpret the bits of a float64 as an int64."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))
    return types.int64(types.float64), codegen


@numba.njit(cache=True, fastmath={"contract"})
def exp_neg(x):  # pragma: no cover - compiled
    """``exp(x)`` for ``x <= 0`` without a libm call, so that loops over it vectorise.

    ``x = k ln2 + r`` with ``k`` the nearest integer to ``x / ln2`` (rounded by adding
    1.5 * 2^52) and ``|r| <= ln2 / 2`` (Cody-Waite, two-part ln 2); ``exp(r)`` by a degree-11
    polynomial (Horner, fused multiply-adds); the scale ``2^k`` built from its exponent bits.
    Within 1 ulp of ``math.exp`` on ``[EXP_NEG_MIN, 0]`` (tested); 0 below (the true value is a
    subnormal < 2.3e-308); NaN stays NaN. Only the ``contract`` fast-math flag is set: no
    reassociation, which would break the range reduction.
    """
    xc = max(x, EXP_NEG_MIN)
    t = xc * _LOG2E + _SHIFTER
    k = t - _SHIFTER
    r = (xc - k * _LN2_HI) - k * _LN2_LO
    c = _EXP_POLY
    p = c[0]
    p = p * r + c[1]
    p = p * r + c[2]
    p = p * r + c[3]
    p = p * r + c[4]
    p = p * r + c[5]
    p = p * r + c[6]
    p = p * r + c[7]
    p = p * r + c[8]
    p = p * r + c[9]
    p = p * r + c[10]
    p = p * r + c[11]
    # the low 12 bits of t's pattern are k's (those of 1.5 * 2^52 are 0): shifted by 52,
    # bits + 1023 is the pattern of 2^k (biased exponent k + 1023, zero mantissa)
    y = p * _int_as_float((_float_as_int(t) + 1023) << 52)
    if x >= EXP_NEG_MIN:
        return y
    return 0.0 if x < EXP_NEG_MIN else x


@numba.njit(cache=True, inline="always")
def wsqdist(a, b, w):  # pragma: no cover - compiled
    """Scaled squared distance ``sum_k w_k (a_k - b_k)^2`` of two (d,) vectors."""
    s = 0.0
    for k in range(a.shape[0]):
        t = a[k] - b[k]
        s += w[k] * t * t
    return s


@numba.njit(cache=True)
def wsqdist_t(At, w, z, out):  # pragma: no cover - compiled
    """``out[i] = sum_k w_k (At[k, i] - z_k)^2`` for the first ``out.size`` columns of ``At``.

    ``At`` (d, >= m) holds points as columns: the distances are accumulated per dimension over
    contiguous rows (the loops vectorise), in the order of :func:`wsqdist`, so with the same
    rounding.
    """
    m = out.shape[0]
    for k in range(At.shape[0]):
        wk, zk, row = w[k], z[k], At[k]
        if k == 0:
            for i in range(m):
                t = row[i] - zk
                out[i] = wk * t * t
        else:
            for i in range(m):
                t = row[i] - zk
                out[i] += wk * t * t


@numba.njit(cache=True)
def corr_cross(A, B, w, out):  # pragma: no cover - compiled
    """Fill ``out`` (na, nb) with ``k(A[i], B[j])``."""
    for i in range(A.shape[0]):
        for j in range(B.shape[0]):
            out[i, j] = math.exp(-wsqdist(A[i], B[j], w))


@numba.njit(cache=True)
def corr_sym(X, w, diag, out, full):  # pragma: no cover - compiled
    """Fill ``out`` (n, n) with ``k(X[i], X[j]) + diag * [i == j]``.

    Row-major writes only: with ``full=False`` just the upper triangle ``j >= i`` is written,
    which is the lower triangle of the Fortran-ordered ``out.T`` that LAPACK factorises in place.
    """
    n = X.shape[0]
    for i in range(n):
        out[i, i] = 1.0 + diag
        for j in range(i + 1, n):
            out[i, j] = math.exp(-wsqdist(X[i], X[j], w))
    if full:
        for i in range(n):
            for j in range(i):
                out[i, j] = out[j, i]


@numba.njit(cache=True)
def grad_log_omega(X, w, kinv_t, alpha, inv_sigma2, g):  # pragma: no cover - compiled
    """Omega part of the concentrated log-likelihood gradient, w.r.t. ``log omega``.

    With ``W = alpha alpha^T / sigma2 - K^-1`` and ``dK/dlog omega_k = -omega_k D_k o R``
    (``D_k[i, j] = (x_ik - x_jk)^2``), ``g_k = -(omega_k / 2) sum_ij W_ij R_ij D_k,ij``: the trace
    term ``sum(K^-1 o dK)`` and the data term in one pass, ``R`` recomputed (cheaper than storing
    it). ``kinv_t`` holds ``K^-1`` in its upper triangle (row-major reads; the lower triangle of
    LAPACK ``potri``'s Fortran-ordered output); ``g`` (d,) is overwritten.
    """
    n, d = X.shape
    for k in range(d):
        g[k] = 0.0
    for i in range(n):
        ai = alpha[i] * inv_sigma2
        for j in range(i + 1, n):
            c = (alpha[j] * ai - kinv_t[i, j]) * math.exp(-wsqdist(X[i], X[j], w))
            for k in range(d):
                t = X[i, k] - X[j, k]
                g[k] += c * t * t
    for k in range(d):
        g[k] *= -w[k]


@numba.njit(cache=True)
def grad_cross(A, B, w, K, W, g):  # pragma: no cover - compiled
    """Add ``sum_ij W_ij dK_ij / dlog omega_k`` to ``g`` (d,), ``K = k(A_i, B_j)`` given.

    ``dK/dlog omega_k = -omega_k D_k o K`` with ``D_k[i, j] = (A_ik - B_jk)^2``.
    """
    d = A.shape[1]
    for i in range(A.shape[0]):
        for j in range(B.shape[0]):
            c = W[i, j] * K[i, j]
            for k in range(d):
                t = A[i, k] - B[j, k]
                g[k] -= w[k] * c * t * t
