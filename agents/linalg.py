"""Numerically safe linear algebra shared by the estimators and the control laws."""

from __future__ import annotations

import math

import numpy as np

try:  # the LAPACK gufuncs behind numpy.linalg's svd and solve (see `stacked_svd`)
    from numpy.linalg import _umath_linalg
except ImportError:  # pragma: no cover - a numpy without them: the public functions
    _umath_linalg = None

try:  # np.einsum without `optimize` calls this C function: the same computation, without the dispatch wrapper
    from numpy._core.multiarray import c_einsum as einsum
except ImportError:  # pragma: no cover
    einsum = np.einsum

#: Singular values below this fraction of the largest are treated as zero.
DEFAULT_RCOND = 1e-6


def all_finite(values: np.ndarray) -> bool:
    """Whether every entry of the float array ``values`` is finite, by one dot product, for fast paths.

    A sum of squares: NaN or inf anywhere makes it so, it never computes inf - inf (so never
    warns), and it is one BLAS call. Entries beyond about 1e154 overflow it: False then means
    "maybe not", and a caller takes its exact (slower) path.
    """
    return math.isfinite(np.vdot(values, values))


def any_true(mask: np.ndarray) -> bool:
    """``mask.any()`` by one C call (``np.count_nonzero``), for the small masks of a control step.

    ``ndarray.any`` and ``ndarray.all`` go through numpy's Python-level reduction wrappers,
    which cost several times more than counting on arrays of a few envs.
    """
    return np.count_nonzero(mask) > 0


def all_true(mask: np.ndarray) -> bool:
    """``mask.all()`` by one C call, as :func:`any_true`."""
    return np.count_nonzero(mask) == mask.size


def _raise_not_converged(error, flag):
    raise np.linalg.LinAlgError("SVD did not converge")


def _raise_singular(error, flag):
    raise np.linalg.LinAlgError("Singular matrix")


def stacked_svd(matrices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.linalg.svd(matrices, full_matrices=False)`` of a float64 stack (..., k, n): ``u, s, vt``.

    The same LAPACK gufunc with the same error handling (``LinAlgError`` when it does not
    converge), so the same bits, without the public function's checks and conversions: for
    the small stacks of a control step (a 20 x 3 Jacobian, ten 3-joint moves) those cost as
    much as the decomposition itself.
    """
    if _umath_linalg is None:  # pragma: no cover
        return tuple(np.linalg.svd(matrices, full_matrices=False))
    with np.errstate(call=_raise_not_converged, invalid="call", over="ignore", divide="ignore", under="ignore"):
        return _umath_linalg.svd_s(matrices, signature="d->ddd")


def stacked_singular_values(matrices: np.ndarray) -> np.ndarray:
    """``np.linalg.svd(matrices, compute_uv=False)`` of a float64 stack (..., k, n), as :func:`stacked_svd`."""
    if _umath_linalg is None:  # pragma: no cover
        return np.linalg.svd(matrices, compute_uv=False)
    with np.errstate(call=_raise_not_converged, invalid="call", over="ignore", divide="ignore", under="ignore"):
        return _umath_linalg.svd(matrices, signature="d->d")


def stacked_solve(matrices: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``np.linalg.solve(matrices, rhs)`` of float64 stacks (..., k, k), (..., k, p), as :func:`stacked_svd`.

    ``LinAlgError`` for a singular matrix, as ``np.linalg.solve``.
    """
    if _umath_linalg is None:  # pragma: no cover
        return np.linalg.solve(matrices, rhs)
    with np.errstate(call=_raise_singular, invalid="call", over="ignore", divide="ignore", under="ignore"):
        return _umath_linalg.solve(matrices, rhs, signature="dd->d")


def batched_safe_solve(
    matrices: np.ndarray, rhs: np.ndarray, rcond: float = DEFAULT_RCOND, prior: np.ndarray | None = None
) -> np.ndarray:
    """Least-squares solutions of ``matrices[b] @ x = rhs[b]`` by a truncated SVD, for a batch.

    Directions whose singular value is below ``rcond`` times the largest are dropped, so a
    rank-deficient or ill-conditioned system never produces a huge or NaN solution. Without a
    ``prior`` the dropped directions are zero (the minimum-norm solution in the well-determined
    subspace). With a ``prior`` (same shape as the solution), the solution is
    ``prior + truncated_solve(matrix, rhs - matrix @ prior)``: the dropped directions keep the
    prior's value. An estimator passes its last good estimate, so that moves that all point
    one way update the Jacobian along that way only, instead of zeroing it elsewhere. When the
    system is well determined the prior has no effect. Rows of zeros in a system (the padding
    of a move set with fewer moves than the others) change nothing.

    Parameters
    ----------
    matrices : ndarray, shape (B, k, n)
    rhs : ndarray, shape (B, k, p)
    rcond : float
        Relative singular-value cut-off.
    prior : ndarray, shape (B, n, p), optional
        Value kept in the directions the system does not determine.

    Returns
    -------
    ndarray, shape (B, n, p)
        NaN for a system whose inputs (or prior) are not finite; for a zero matrix the prior
        (NaN without one), so that callers keep their last good value.
    """
    matrices, rhs = np.asarray(matrices, dtype=float), np.asarray(rhs, dtype=float)
    # One dot product per input when all is well; otherwise (or if one overflows) the per-system
    # path below, which gives finite systems the same values.
    usable = all_finite(matrices) and all_finite(rhs) and (prior is None or all_finite(prior))
    if not usable:
        finite = np.isfinite(matrices.sum(axis=(1, 2))) & np.isfinite(rhs.sum(axis=(1, 2)))
        if prior is not None:
            finite &= np.isfinite(prior.sum(axis=(1, 2)))
            prior = np.where(finite[:, None, None], prior, 0.0)
        matrices, rhs = np.where(finite[:, None, None], matrices, 0.0), np.where(finite[:, None, None], rhs, 0.0)
    if prior is not None:
        rhs = rhs - matrices @ prior
    u, singular_values, vt = stacked_svd(matrices)
    largest = singular_values[:, :1]
    # 1 / s where s is kept, 0 where it is dropped (1 / inf), without a division by zero.
    inverse = 1.0 / np.where(singular_values > rcond * largest, singular_values, np.inf)
    solution = vt.transpose(0, 2, 1) @ (inverse[:, :, None] * (u.transpose(0, 2, 1) @ rhs))
    if prior is not None:
        solution = prior + solution
    elif largest.size and not largest.min() > 0.0:  # never NaN: the SVD raises instead
        solution = np.where((largest > 0)[:, :, None], solution, np.nan)
    return solution if usable else np.where(finite[:, None, None], solution, np.nan)


def safe_solve(
    matrix: np.ndarray, rhs: np.ndarray, rcond: float = DEFAULT_RCOND, prior: np.ndarray | None = None
) -> np.ndarray | None:
    """:func:`batched_safe_solve` of one system: ``matrix`` (k, n), ``rhs`` (k,) or (k, p).

    Returns None when the inputs (or the prior) are not finite or the matrix is zero without a
    prior, so that callers keep their last good value.
    """
    matrix, rhs = np.asarray(matrix, dtype=float), np.asarray(rhs, dtype=float)
    if not (math.isfinite(matrix.sum()) and math.isfinite(rhs.sum())):
        return None
    vector = rhs.ndim == 1
    columns = rhs[:, None] if vector else rhs
    if prior is not None:
        prior = np.asarray(prior, dtype=float)
        prior = (prior[:, None] if vector else prior)[None]
    solution = batched_safe_solve(matrix[None], columns[None], rcond, prior)[0]
    if not np.isfinite(solution).all():
        return None
    return solution[:, 0] if vector else solution
