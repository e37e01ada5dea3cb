"""Numerically safe linear algebra shared by the estimators and the control laws."""

from __future__ import annotations

import math

import numpy as np

#: Singular values below this fraction of the largest are treated as zero.
DEFAULT_RCOND = 1e-6


def safe_solve(
    matrix: np.ndarray, rhs: np.ndarray, rcond: float = DEFAULT_RCOND, prior: np.ndarray | None = None
) -> np.ndarray | None:
    """Least-squares solution of ``matrix @ x = rhs`` by a truncated SVD.

    Directions whose singular value is below ``rcond`` times the largest are dropped, so a
    rank-deficient or ill-conditioned system never produces a huge or NaN solution. Without a
    ``prior`` the dropped directions are zero (the minimum-norm solution in the well-determined
    subspace). With a ``prior`` (same shape as the solution), the solution is
    ``prior + truncated_solve(matrix, rhs - matrix @ prior)``: the dropped directions keep the
    prior's value. An estimator passes its last good estimate, so that moves that all point
    one way update the Jacobian along that way only, instead of zeroing it elsewhere. When the
    system is well determined the prior has no effect.

    Returns None when the inputs (or the prior) are not finite or the matrix is zero, so that
    callers keep their last good value.

    Parameters
    ----------
    matrix : ndarray, shape (k, n)
    rhs : ndarray, shape (k,) or (k, p)
    rcond : float
        Relative singular-value cut-off.
    prior : ndarray, shape (n,) or (n, p), optional
        Value kept in the directions the system does not determine.
    """
    # One reduction per input: a NaN or inf anywhere makes the sum non-finite (so would an
    # overflow of the sum, and such a system is not usable either).
    matrix, rhs = np.asarray(matrix, dtype=float), np.asarray(rhs, dtype=float)
    if not (math.isfinite(matrix.sum()) and math.isfinite(rhs.sum())):
        return None
    if prior is not None:
        if not math.isfinite(np.asarray(prior, dtype=float).sum()):
            return None
        rhs = rhs - matrix @ prior
    u, singular_values, vt = np.linalg.svd(matrix, full_matrices=False)
    if singular_values.size == 0 or singular_values[0] <= 0:
        return None if prior is None else np.array(prior, dtype=float)
    keep = singular_values > rcond * singular_values[0]
    inverse = np.zeros_like(singular_values)
    inverse[keep] = 1.0 / singular_values[keep]
    projected = u.T @ rhs
    solution = vt.T @ (inverse[:, None] * projected if rhs.ndim > 1 else inverse * projected)
    return solution if prior is None else prior + solution
