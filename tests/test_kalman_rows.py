"""KALMAN, KALMAN-RG and MCKF in both layouts against textbook full-covariance filters.

The second implementation is the filter as the paper (eqs. 6-10) and Chen et al. (2017,
Algorithm 1) write it: the state ``x`` (mn), ``P`` (mn x mn), ``C = blockdiag(dq^T, ...)``
formed explicitly with ``np.kron``, ``inv`` of the innovation covariance, per env in a loop.
The estimators run the rows layout (scalar covariances, ``P`` of m blocks n x n) or the full
layout (the same covariances given as matrices), batched (4 envs) and single, over 200 seeded
random moves of a drifting J with tiny moves (skipped) and corrupted ones (rolled back).
"""

from __future__ import annotations

import numpy as np
import pytest

from agents.estimators import KalmanEstimator, Move
from agents.estimators.base import MIN_JOINT_STEP
from agents.estimators.mckf import MIN_WEIGHT, MCKFEstimator
from agents.estimators.robust_kalman import RobustKalmanEstimator

M, N = 20, 3
SIGMA, PROCESS, INITIAL = 0.5, 1e-3, 0.7
MEASUREMENT = 2 * SIGMA**2
STEPS = 200
#: Steps whose move is tiny in every env (the batch returns early) or in env 0 only.
TINY_ALL, TINY_FIRST = {40, 41, 150}, {7, 77, 120}
#: Step at which env 1 (or the single env) sees a corrupted (non-finite) feature change.
CORRUPT_STEP = 100


def stream(count: int, seed: int, outliers: float = 0.0):
    """Start estimates (count, m, n) and batched moves of a drifting J (noise SIGMA, outliers of 10 px)."""
    rng = np.random.default_rng(seed)
    truth = rng.normal(0.0, 2.0, size=(count, M, N))
    start = truth + rng.normal(0.0, 0.5, size=truth.shape)
    moves = []
    for step in range(STEPS):
        truth = truth + 0.01 * rng.normal(size=truth.shape)
        joint_step = rng.normal(0.0, 1.0, size=(count, N))
        feature_step = np.einsum("erc,ec->er", truth, joint_step) + SIGMA * rng.normal(size=(count, M))
        feature_step += (rng.random((count, M)) < outliers) * 10.0 * rng.choice([-1.0, 1.0], size=(count, M))
        if step in TINY_ALL:
            joint_step = joint_step * 1e-4
        if step in TINY_FIRST:
            joint_step[0] *= 1e-4
        if step == CORRUPT_STEP:
            feature_step[min(1, count - 1), 3] = np.nan
        moves.append(Move.between(np.zeros((count, N)), np.zeros((count, M)), joint_step, feature_step))
    return start, moves


class TextbookKalman:
    """The paper's filter on one env, every matrix formed: x (mn), P (mn x mn), K (mn x m)."""

    def __init__(self, start):
        self.x, self.P, self.K = start.reshape(-1).copy(), INITIAL * np.eye(M * N), np.full((M * N, M), np.nan)

    def measurement_noise(self, env: int, step: int) -> np.ndarray:
        return MEASUREMENT * np.eye(M)

    def update(self, joint_step, feature_step, env: int, step: int) -> None:
        if np.linalg.norm(joint_step) < MIN_JOINT_STEP:
            return
        C = np.kron(np.eye(M), joint_step[None])  # (m, mn), C x = J dq
        predicted = self.P + PROCESS * np.eye(M * N)
        K = predicted @ C.T @ np.linalg.inv(C @ predicted @ C.T + self.measurement_noise(env, step))
        x = self.x + K @ (feature_step - C @ self.x)
        P = (np.eye(M * N) - K @ C) @ predicted
        if np.isfinite(x).all() and np.isfinite(P).all():  # else the env keeps its state
            self.x, self.P, self.K = x, P, K


class TextbookMCKF(TextbookKalman):
    """Chen et al.'s Algorithm 1 on one env, every matrix formed (Cholesky factors, W, P~, R~)."""

    def __init__(self, start, width, tolerance=1e-6, max_iterations=10):
        super().__init__(start)
        self.width, self.tolerance, self.max_iterations, self.iterations = width, tolerance, max_iterations, 0

    def update(self, joint_step, feature_step, env: int, step: int) -> None:
        if np.linalg.norm(joint_step) < MIN_JOINT_STEP or not np.isfinite(feature_step).all():
            return
        C = np.kron(np.eye(M), joint_step[None])
        predicted = self.P + PROCESS * np.eye(M * N)
        R = MEASUREMENT * np.eye(M)
        state_factor, measurement_factor = np.linalg.cholesky(predicted), np.linalg.cholesky(R)
        estimate = self.x
        for iteration in range(1, self.max_iterations + 1):
            e_x = np.linalg.inv(state_factor) @ (self.x - estimate)
            e_y = np.linalg.inv(measurement_factor) @ (feature_step - C @ estimate)
            w_x, w_y = (np.maximum(np.exp(-(e**2) / (2 * self.width**2)), MIN_WEIGHT) for e in (e_x, e_y))
            inflated_state = state_factor @ np.diag(1 / w_x) @ state_factor.T
            inflated_measurement = measurement_factor @ np.diag(1 / w_y) @ measurement_factor.T
            K = inflated_state @ C.T @ np.linalg.inv(C @ inflated_state @ C.T + inflated_measurement)
            new_estimate = self.x + K @ (feature_step - C @ self.x)
            converged = np.linalg.norm(new_estimate - estimate) <= self.tolerance * np.linalg.norm(new_estimate)
            estimate, self.iterations = new_estimate, iteration
            if converged:
                break
        joseph = np.eye(M * N) - K @ C
        self.x, self.P, self.K = estimate, joseph @ predicted @ joseph.T + K @ R @ K.T, K


def layout_options(layout: str) -> dict:
    """The same covariances as numbers (rows layout) or as matrices (full layout)."""
    if layout == "rows":
        return dict(feature_noise_std=SIGMA, process_noise=PROCESS, initial_covariance=INITIAL)
    return dict(
        measurement_noise=MEASUREMENT * np.eye(M),
        process_noise=PROCESS * np.eye(M * N),
        initial_covariance=INITIAL * np.eye(M * N),
    )


def check_against(estimator, references, moves, atol=1e-9) -> None:
    """Feed both the moves; after each, J, P and K of every env agree (P and K as full matrices)."""
    for step, move in enumerate(moves):
        estimator.update(move)
        for env, reference in enumerate(references):
            reference.update(move.joint_step[env], move.feature_step[env], env, step)
            where = f"env {env}, step {step}"
            np.testing.assert_allclose(estimator.J[env], reference.x.reshape(M, N), rtol=0, atol=atol, err_msg=where)
            np.testing.assert_allclose(
                estimator.covariance_matrix()[env], reference.P, rtol=0, atol=atol, err_msg=where
            )
            np.testing.assert_allclose(estimator.gain_matrix()[env], reference.K, rtol=0, atol=atol, err_msg=where)


@pytest.mark.parametrize("count", [1, 4])
@pytest.mark.parametrize("layout", ["rows", "full"])
def test_kalman_is_the_textbook_filter_in_both_layouts(layout, count):
    start, moves = stream(count, seed=10 + count)
    estimator = KalmanEstimator(**layout_options(layout))
    estimator.initialize(start, [])
    assert estimator.row_decoupled == (layout == "rows")
    check_against(estimator, [TextbookKalman(row) for row in start], moves)
    shapes = {"rows": ((count, M, N, N), (count, M, N)), "full": ((count, M * N, M * N), (count, M * N, M))}
    assert (estimator.P.shape, estimator.K.shape) == shapes[layout]


@pytest.mark.parametrize("count", [1, 4])
def test_gated_rows_are_the_textbook_filter_with_the_rows_noise_divided_by_their_weights(count):
    # KALMAN-RG's update is KALMAN's with R = diag(r / w): the reference takes the weights the
    # estimator reports after each move (its gate is tested in test_winner.py).
    start, moves = stream(count, seed=20 + count, outliers=0.05)
    estimator = RobustKalmanEstimator(**layout_options("rows"))
    estimator.initialize(start, [])

    class Weighted(TextbookKalman):
        def measurement_noise(self, env, step):
            return np.diag(MEASUREMENT / estimator.weights[env])

    references, gated = [Weighted(row) for row in start], 0
    for move in moves:
        check_against(estimator, references, [move])
        gated += int((estimator.weights < 1).sum())
    assert gated > 0.01 * STEPS * M * count  # the gate did act


@pytest.mark.parametrize("count", [1, 4])
@pytest.mark.parametrize("layout", ["rows", "full"])
def test_mckf_is_chen_et_als_algorithm_in_both_layouts(layout, count):
    start, moves = stream(count, seed=30 + count, outliers=0.05)
    width = 2.0  # narrow: weights well below 1 and several fixed-point iterations
    estimator = MCKFEstimator(kernel_width=width, **layout_options(layout))
    estimator.initialize(start, [])
    references = [TextbookMCKF(row, width) for row in start]
    most = 0
    for step, move in enumerate(moves):
        check_against(estimator, references, [move])
        if step not in TINY_ALL:
            iterations = [reference.iterations for reference in references]
            np.testing.assert_array_equal(estimator.iterations, iterations, err_msg=f"step {step}")
            most = max(most, *iterations)
    assert most >= 4
    assert estimator.P.ndim == (4 if layout == "rows" else 3)


def test_mckf_rows_layout_rolls_back_an_env_whose_covariance_is_not_positive_definite():
    start, moves = stream(2, seed=5)
    estimator = MCKFEstimator(kernel_width=2.0, **layout_options("rows"))
    estimator.initialize(start, [])
    estimator.update(moves[0])
    broken = estimator.P.copy()
    broken[0, 4] = -np.eye(N)  # one block of env 0 not positive definite
    estimator.P = broken
    before = {name: getattr(estimator, name).copy() for name in estimator.state}
    estimator.update(moves[1])
    for name, value in before.items():
        np.testing.assert_array_equal(getattr(estimator, name)[0], value[0], err_msg=name)
    assert not np.array_equal(estimator.J[1], before["J"][1])
