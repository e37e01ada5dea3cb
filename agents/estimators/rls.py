"""RLS: recursive least squares with exponential forgetting (paper eqs. 4-5)."""

from __future__ import annotations

import numpy as np

from agents.estimators.base import MIN_JOINT_STEP, JacobianEstimator, Move
from agents.linalg import all_finite, all_true, einsum
from vs_gym.validation import check_number

#: Default bound on the eigenvalues of P ((mm or deg)^-2): see :class:`RLSEstimator`.
DEFAULT_MAX_COVARIANCE = 100.0


class RLSEstimator(JacobianEstimator):
    """Recursive least squares, eqs. 4-5, with forgetting factor ``lambda``::

        J_k = J_{k-1} + (ds_k - J_{k-1} dq_k) dq_k^T P_{k-1} / (lambda + dq_k^T P_{k-1} dq_k)
        P_k = (P_{k-1} - P_{k-1} dq_k dq_k^T P_{k-1} / (lambda + dq_k^T P_{k-1} dq_k)) / lambda

    ``P`` (n x n) is the inverse of the (discounted) information ``sum lambda^(k-i) dq_i dq_i^T``.
    Started from the exploratory moves' ``J_0 = dS dQ^-1`` with ``P_0 = (dQ^T dQ)^-1`` (the
    default), RLS with ``lambda = 1`` gives after every move exactly the batch least-squares
    solution of eq. 2 over all moves so far, exploration included; with a given
    ``initial_covariance`` ``P_0 = p_0 I`` it gives the batch solution regularised towards
    ``J_0``: ``J_k = (J_0 P_0^-1 + sum ds_i dq_i^T) (P_0^-1 + sum dq_i dq_i^T)^-1``.

    Parameters
    ----------
    forgetting_factor : float
        lambda, in (0, 1]. Default 0.9 (the paper's value under moderate noise).
    initial_covariance : float or None
        ``p_0 > 0`` for ``P_0 = p_0 I``, or None (default) for ``P_0 = (dQ^T dQ)^-1`` from the
        exploratory moves (falling back to ``I`` if they are degenerate).
    max_covariance : float
        Bound on the eigenvalues of ``P`` (> 0). Default 100.

    Notes
    -----
    With ``lambda < 1`` and moves that keep one direction for a while (a trajectory), ``P``
    grows as ``lambda^-k`` along the unexcited directions ("covariance wind-up") until one
    noisy move in such a direction swings J wildly. Clipping ``P``'s eigenvalues at
    ``max_covariance`` bounds the gain; 100 is the information of a move of 0.1 mm or deg, far
    below the moves made while tracking, so the clip only acts on real wind-up. Moves
    shorter than :data:`agents.estimators.base.MIN_JOINT_STEP` are skipped.
    """

    def __init__(
        self,
        forgetting_factor: float = 0.9,
        initial_covariance: float | None = None,
        max_covariance: float = DEFAULT_MAX_COVARIANCE,
    ):
        self.forgetting_factor = check_number("forgetting_factor", forgetting_factor, 0.0, 1.0, low_open=True)
        if initial_covariance is not None:
            initial_covariance = check_number("initial_covariance", initial_covariance, 0.0, low_open=True)
        self.initial_covariance = initial_covariance
        self.max_covariance = check_number("max_covariance", max_covariance, 0.0, low_open=True)

    state = ("J", "P")

    def _initialize(self, jacobian, moves: list[Move], envs) -> None:
        """Start from ``jacobian``; ``P_0`` from ``initial_covariance`` or the exploratory moves."""
        count, _, n = jacobian.shape
        covariance = np.eye(n) if self.initial_covariance is None else self.initial_covariance * np.eye(n)
        covariance = np.broadcast_to(covariance, (count, n, n))
        if self.initial_covariance is None and moves:
            joint_steps = np.stack([move.joint_step for move in moves], axis=1)  # (k, moves, n)
            information = np.swapaxes(joint_steps, 1, 2) @ joint_steps
            invertible = np.linalg.cond(information) < 1e12
            if invertible.any():
                inverse = np.linalg.inv(np.where(invertible[:, None, None], information, np.eye(n)))
                covariance = np.where(invertible[:, None, None], inverse, covariance)
        self.put("J", envs, jacobian)
        self.put("P", envs, self._bounded(np.array(covariance)))

    def update(self, move: Move, envs=None) -> np.ndarray:
        """Apply eqs. 4-5 for ``move`` in each env of ``envs`` (skipped where the move is tiny)."""
        jacobian, covariance = self.rows("J", envs), self.rows("P", envs)
        joint_step = move.joint_step
        moved = einsum("ec,ec->e", joint_step, joint_step) >= MIN_JOINT_STEP**2
        every = all_true(moved)
        if not every:
            joint_step = np.where(moved[:, None], joint_step, 0.0)  # a zero step changes neither J nor P
        gain = einsum("eij,ej->ei", covariance, joint_step)
        denominator = self.forgetting_factor + einsum("ei,ei->e", joint_step, gain)
        residual = move.feature_step - einsum("erc,ec->er", jacobian, joint_step)
        gain = gain / denominator[:, None]
        new_jacobian = jacobian + residual[:, :, None] * gain[:, None, :]
        new_covariance = (
            covariance - gain[:, :, None] * (gain * denominator[:, None])[:, None, :]
        ) / self.forgetting_factor
        new_covariance = self._bounded(0.5 * (new_covariance + new_covariance.swapaxes(1, 2)))
        if every:  # the common case: no env skips the move
            self.put("J", envs, new_jacobian)
            self.put("P", envs, new_covariance)
            return self.J
        self.put("J", envs, np.where(moved[:, None, None], new_jacobian, jacobian))
        self.put("P", envs, np.where(moved[:, None, None], new_covariance, covariance))
        return self.J

    def _bounded(self, covariance: np.ndarray) -> np.ndarray:
        """``P`` (k, n, n) with its eigenvalues clipped to [0, ``max_covariance``]."""
        # The trace bounds the largest eigenvalue from above, so the eigendecomposition is only
        # paid for when a bound may be exceeded.
        traces = np.trace(covariance, axis1=1, axis2=2)
        if traces.max() <= self.max_covariance and all_finite(covariance):  # the common case
            return covariance
        finite = np.isfinite(covariance).all(axis=(1, 2))
        within = finite & (traces <= self.max_covariance)
        if all_true(within):
            return covariance
        n = covariance.shape[1]
        safe = np.where(finite[:, None, None], covariance, np.eye(n))
        values, vectors = np.linalg.eigh(safe)
        clipped = (vectors * np.clip(values, 0.0, self.max_covariance)[:, None, :]) @ np.swapaxes(vectors, 1, 2)
        bounded = np.where(within[:, None, None], covariance, clipped)
        return np.where(finite[:, None, None], bounded, self.max_covariance * np.eye(n))
