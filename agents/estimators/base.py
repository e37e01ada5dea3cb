"""What every image-Jacobian estimator shares: the move it learns from and its interface."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Move:
    """One performed joint move and what the cameras saw of it.

    Attributes
    ----------
    joint_step : ndarray, shape (n,)
        ``dq_k = q_k - q_{k-1}`` from the encoders ``(mm, deg, deg)``.
    feature_step : ndarray, shape (m,)
        ``ds_k = s_k - s_{k-1}`` of the measured features (px).
    joints_before, joints_after : ndarray, shape (n,)
        ``q_{k-1}`` and ``q_k``.
    features_before, features_after : ndarray, shape (m,)
        ``s_{k-1}`` and ``s_k`` (px).
    """

    joint_step: np.ndarray
    feature_step: np.ndarray
    joints_before: np.ndarray
    joints_after: np.ndarray
    features_before: np.ndarray
    features_after: np.ndarray

    @classmethod
    def between(cls, joints_before, features_before, joints_after, features_after) -> Move:
        """The move from one observation ``(q, s)`` to the next."""
        joints_before, joints_after = np.asarray(joints_before, float), np.asarray(joints_after, float)
        features_before, features_after = np.asarray(features_before, float), np.asarray(features_after, float)
        return cls(
            joints_after - joints_before,
            features_after - features_before,
            joints_before,
            joints_after,
            features_before,
            features_after,
        )


class JacobianEstimator:
    """Interface of an online image-Jacobian estimator (filterpy style: state is visible).

    An estimator sees only what a real controller sees: encoder readings, measured features
    and, for FUNDMAT, the weakly calibrated fundamental matrix. Its current estimate is the
    attribute ``J`` (m x n; px/mm, px/deg).

    Lifecycle: :meth:`initialize` with the initial Jacobian of the exploratory moves (and those
    moves), then :meth:`update` after every further move.
    """

    #: Current estimate of the image Jacobian, shape (m, n), or None before initialisation.
    J: np.ndarray | None = None

    def initialize(self, jacobian: np.ndarray, moves: list[Move]) -> None:
        """Start from ``jacobian`` (m x n), estimated from the exploratory ``moves``."""
        self.J = np.array(jacobian, dtype=float)

    def update(self, move: Move) -> np.ndarray:
        """Learn from one more move and return the new estimate ``J``."""
        raise NotImplementedError

    def reset(self) -> None:
        """Forget everything, as at the start of an episode."""
        self.J = None
