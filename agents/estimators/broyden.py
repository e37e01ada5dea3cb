"""BROYDEN: the rank-one secant update of the image Jacobian (paper eq. 3)."""

from __future__ import annotations

import numpy as np

from agents.estimators.base import MIN_JOINT_STEP, JacobianEstimator, Move
from agents.linalg import all_true
from vs_gym.validation import check_number


class BroydenEstimator(JacobianEstimator):
    """Broyden's update, eq. 3::

        J_k = J_{k-1} + alpha (ds_k - J_{k-1} dq_k) dq_k^T / (dq_k^T dq_k)

    The paper writes it with the feature error and the target's own motion (Piepmeier's
    dynamic Broyden); with fixed cameras and a given reference that term cancels and what is
    left is the feature change caused by the joint move (paper.md section 2). With
    ``alpha = 1`` the new estimate satisfies the secant condition ``J_k dq_k = ds_k``.

    Parameters
    ----------
    alpha : float
        Step of the update, in (0, 1]. Default 1 (the classic form).

    Notes
    -----
    Moves shorter than :data:`agents.estimators.base.MIN_JOINT_STEP` are skipped (the
    division by ``dq^T dq`` would amplify pure noise).
    """

    def __init__(self, alpha: float = 1.0):
        self.alpha = check_number("alpha", alpha, 0.0, 1.0, low_open=True)

    def update(self, move: Move, envs=None) -> np.ndarray:
        """Apply eq. 3 for ``move`` in each env of ``envs`` (skipped where the move is tiny)."""
        jacobian = self.rows("J", envs)
        joint_step = move.joint_step[:, :, None]  # (k, n, 1)
        squared_norm = (move.joint_step * move.joint_step).sum(axis=1)
        moved = squared_norm >= MIN_JOINT_STEP**2
        residual = move.feature_step[:, :, None] - jacobian @ joint_step  # (k, m, 1)
        if all_true(moved):  # the common case: no env skips the move
            scale = self.alpha / squared_norm
        else:
            scale = np.where(moved, self.alpha, 0.0) / np.where(moved, squared_norm, 1.0)
        self.put("J", envs, jacobian + (scale[:, None, None] * residual) * joint_step.transpose(0, 2, 1))
        return self.J
