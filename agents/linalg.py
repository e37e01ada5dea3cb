"""Numerically safe linear algebra shared by the estimators and the control laws."""

from __future__ import annotations

import numpy as np

#: Singular values below this fraction of the largest are treated as zero.
DEFAULT_RCOND = 1e-6


def safe_solve(matrix: np.ndarray, rhs: np.ndarray, rcond: float = DEFAULT_RCOND) -> np.ndarray | None:
    """Least-squares solution of ``matrix @ x = rhs`` by a truncated SVD.

    Directions whose singular value is below ``rcond`` times the largest are dropped (the
    minimum-norm solution in the well-determined subspace), so a rank-deficient or
    ill-conditioned system never produces a huge or NaN solution. Returns None when the
    inputs are not finite or the matrix is zero, so that callers keep their last good value.
    """
    if not (np.isfinite(matrix).all() and np.isfinite(rhs).all()):
        return None
    u, singular_values, vt = np.linalg.svd(matrix, full_matrices=False)
    if singular_values.size == 0 or singular_values[0] <= 0:
        return None
    keep = singular_values > rcond * singular_values[0]
    inverse = np.where(keep, 1.0 / np.where(keep, singular_values, 1.0), 0.0)
    return vt.T @ (inverse[:, None] * (u.T @ rhs)) if rhs.ndim > 1 else vt.T @ (inverse * (u.T @ rhs))
