"""MCKF: the maximum-correntropy Kalman filter on the Jacobian's entries.

Follows B. Chen, X. Liu, H. Zhao, J. C. Principe, "Maximum correntropy Kalman filter",
Automatica 76 (2017) 70-77, Algorithm 1, on KALMAN's state model (paper eqs. 6-10).
"""

from __future__ import annotations

import numpy as np

from agents.batch import env_rows, per_env_value
from agents.estimators.base import MIN_JOINT_STEP, Move
from agents.estimators.kalman import (
    DEFAULT_FEATURE_NOISE_STD,
    DEFAULT_INITIAL_COVARIANCE,
    DEFAULT_PROCESS_NOISE,
    KalmanEstimator,
)
from agents.linalg import einsum
from vs_gym.validation import check_integer, check_number

#: Default kernel width sigma (dimensionless: in standard deviations of the whitened residuals).
DEFAULT_KERNEL_WIDTH = 10.0
#: Default bound on the fixed-point iterations of one update.
DEFAULT_MAX_ITERATIONS = 10
#: Default tolerance on the relative change of the state between two fixed-point iterations.
DEFAULT_TOLERANCE = 1e-6
#: Floor on a kernel weight: a residual of about 6.4 kernel widths or more is weighted as one
#: of 6.4 (its variance inflated 1e9 times, so that it hardly counts), keeping the inflated
#: covariances finite and the innovation covariance invertible.
MIN_WEIGHT = 1e-9


def _positive_noise_std(name: str, value) -> float:
    """A feature noise level (px, > 0): MCKF whitens the innovations by it."""
    return check_number(name, value, 0.0, None, low_open=True, unit="px")


def _whiten(residuals: np.ndarray, whitener: np.ndarray, per_env: bool) -> np.ndarray:
    """``B_r^-1 r`` of each env's residual (k, m): one whitener (m, m) for all, or one per env (k, m, m)."""
    if per_env:
        return (whitener @ residuals[:, :, None])[:, :, 0]
    return residuals @ whitener.T


class MCKFEstimator(KalmanEstimator):
    """Maximum-correntropy Kalman filter (Chen, Liu, Zhao, Principe 2017) on J's entries.

    Same state model as :class:`agents.estimators.kalman.KalmanEstimator` (state ``x`` = the
    rows of J, random walk, ``y_k = ds_k = C_k x + upsilon``); only the measurement update
    differs. With the prior ``x- = x``, ``P- = P + R_eta`` and the Cholesky factors
    ``P- = B_p B_p^T``, ``R_upsilon = B_r B_r^T``, the update is the fixed point of::

        e_x = B_p^-1 (x- - x_t),  e_y = B_r^-1 (y - C x_t)           (whitened residuals)
        w   = exp(-e^2 / (2 sigma^2))                                (Gaussian kernel, per entry)
        P~  = B_p diag(w_x)^-1 B_p^T,  R~ = B_r diag(w_y)^-1 B_r^T
        K~  = P~ C^T (C P~ C^T + R~)^-1
        x_{t+1} = x- + K~ (y - C x-)

    started at ``x_0 = x-`` and stopped when ``||x_{t+1} - x_t|| <= tolerance ||x_t||`` or after
    ``max_iterations``; then ``P = (I - K~ C) P- (I - K~ C)^T + K~ R_upsilon K~^T`` (the paper's
    eq. 31). The first iteration reweights only the measurement rows (``e_x = 0``): the
    kernel acts on the normalised innovations ``B_r^-1 (y - C x-)``, so that a feature
    coordinate hit by an outlier counts less; later iterations also reweight the prior.

    As ``sigma`` grows every weight tends to 1 and the filter becomes the Kalman filter
    (tested); a too small ``sigma`` down-weights good measurements too and converges slowly.

    Parameters
    ----------
    kernel_width : float
        sigma (> 0), in units of the whitened residuals (standard deviations). Default 10,
        the best of 3, 5 and 10 in closed loop on tuning seeds 1000-1003 (5 points, 5% of
        detections off by 10 px); even so KALMAN did slightly better there: in closed loop
        the innovations also carry the change of J along the path and the law's response,
        which a narrow kernel mistakes for outliers (at 3 the estimate lags and Index 2 more
        than doubles). On a stream of moves of a constant J (the unit test) a narrow kernel
        (2) cuts the error under outliers to about a quarter of KALMAN's.
    max_iterations : int
        Most fixed-point iterations per update (>= 1). Default 10.
    tolerance : float
        Relative change of ``x`` that ends the iterations (> 0). Default 1e-6 (Chen et al.'s).
    feature_noise_std, measurement_noise, process_noise, initial_covariance
        As for KALMAN. ``R_upsilon`` must be positive definite (the innovations are whitened
        by its Cholesky factor): ``feature_noise_std > 0`` when ``measurement_noise`` is None.

    Attributes
    ----------
    x, P, K, J
        As for KALMAN, in its two layouts: with every covariance a number (the default) ``P``
        is (N, m, n, n) and ``K`` (N, m, n), one block per row of J (every matrix of the update
        is then block-diagonal and it runs row by row, see ``_update_rows``); with a matrix,
        (N, mn, mn) and (N, mn, m). ``K`` is the last iteration's ``K~``.
    weights : ndarray (N, mn + m)
        Per env, the kernel weights of the last update's last iteration (state entries, then
        feature rows).
    iterations : ndarray (N,) of int
        Per env, the fixed-point iterations of the last update.

    Notes
    -----
    Interpretations: the state random walk is in motion, not time, exactly as KALMAN's (tiny
    moves are skipped); the weights are floored at :data:`MIN_WEIGHT` so the inflated
    covariances stay finite. ``C`` is never formed (KALMAN's reshape of ``P``). In a batch
    each env iterates to its own fixed point: an env that has converged keeps its iterate
    while the others go on, so a batch gives each env the update it would get alone.
    """

    def __init__(
        self,
        kernel_width: float = DEFAULT_KERNEL_WIDTH,
        max_iterations: int = DEFAULT_MAX_ITERATIONS,
        tolerance: float = DEFAULT_TOLERANCE,
        feature_noise_std: float = DEFAULT_FEATURE_NOISE_STD,
        measurement_noise=None,
        process_noise=DEFAULT_PROCESS_NOISE,
        initial_covariance=DEFAULT_INITIAL_COVARIANCE,
    ):
        self.kernel_width = check_number("kernel_width", kernel_width, 0.0, None, low_open=True)
        self.max_iterations = check_integer("max_iterations", max_iterations, 1)
        self.tolerance = check_number("tolerance", tolerance, 0.0, None, low_open=True)
        if measurement_noise is None:
            per_env_value("feature_noise_std", feature_noise_std, _positive_noise_std)
        super().__init__(feature_noise_std, measurement_noise, process_noise, initial_covariance)

    state = ("J", "x", "P", "K", "weights", "iterations")

    def resize(self, n_envs: int) -> None:
        """Forget every env's state."""
        super().resize(n_envs)
        self._measurement_factor = self._measurement_whitener = None

    def _initialize(self, jacobian, moves: list[Move], envs) -> None:
        """As KALMAN, plus the Cholesky factor of ``R_upsilon``."""
        super()._initialize(jacobian, moves, envs)
        if self._measurement_factor is None:
            try:
                self._measurement_factor = np.linalg.cholesky(self.R_upsilon)
            except np.linalg.LinAlgError:
                raise ValueError("MCKF needs a positive definite measurement_noise (R_upsilon)") from None
            self._measurement_whitener = np.linalg.inv(self._measurement_factor)  # B_r^-1, lower triangular
        self.put("iterations", envs, np.zeros(len(jacobian), int), fill=0)

    def _update_rows(self, move: Move, envs) -> None:
        """The rows layout's fixed-point update: every matrix of the full one is block-diagonal.

        With ``P- = blockdiag(P_i-)`` and ``R_upsilon = r I``: ``B_p = blockdiag(B_i)`` (the
        Cholesky factor of each block), ``B_r = sqrt(r) I``, so ``e_x``, ``P~`` and ``K~`` split
        into rows, ``K~_i = P~_i dq / (dq^T P~_i dq + r / w_y,i)``, and the Joseph form too. Only
        the stopping rule couples the rows of an env: ``||x_{t+1} - x_t|| <= tolerance ||x_t||``
        on the whole state, as in the full layout (Chen et al.'s), so that both give the same
        iterates.
        """
        jacobian, covariance = self.rows("J", envs), self.rows("P", envs)
        joint_step = move.joint_step
        count, m, n = jacobian.shape
        moved = einsum("ec,ec->e", joint_step, joint_step) >= MIN_JOINT_STEP**2
        predicted = covariance + float(self.process_noise) * np.eye(n)  # (k, m, n, n)
        # A tiny move, or a predicted covariance that is not positive definite, leaves the env as it was.
        factorable = moved & np.isfinite(predicted).all(axis=(1, 2, 3))
        if not factorable.any():
            return
        state_factor, factorable = _cholesky_rows(
            np.where(factorable[:, None, None, None], predicted, np.eye(n)), factorable
        )
        measurement = self._row_variance(envs)
        root = np.sqrt(measurement)  # B_r = sqrt(r) I
        feature_step = move.feature_step
        innovation = feature_step - einsum("erc,ec->er", jacobian, joint_step)
        factorable &= np.isfinite(innovation).all(axis=1)  # a corrupted measurement: the env is left as it was
        innovation = np.where(factorable[:, None], innovation, 0.0)
        # P~_i dq = B_i W_i^-1 B_i^T dq and dq^T P~_i dq = sum_j (B_i^T dq)_j^2 / w_ij: with
        # u_i = B_i^T dq, fixed over the iterations, P~_i is never formed.
        projected = einsum("erji,ej->eri", state_factor, joint_step)  # u_i, (k, m, n)
        state_weights = np.ones((count, m, n))
        estimate = jacobian
        running = factorable.copy()  # envs whose fixed point has not converged yet
        iterations = np.zeros(count, int)
        gain = np.zeros((count, m, n))
        measurement_weights = np.ones((count, m))
        for iteration in range(1, self.max_iterations + 1):
            # Residuals of the current estimate, whitened (the prior's is zero at the start).
            if iteration == 1:
                measurement_residual = innovation / root
                new_state_weights = state_weights
            else:
                new_state_weights = self._kernel(_forward_substitution(state_factor, jacobian - estimate))
                measurement_residual = (feature_step - einsum("erc,ec->er", estimate, joint_step)) / root
            new_measurement_weights = self._kernel(measurement_residual)
            weighted = projected / new_state_weights
            spread = einsum("erij,erj->eri", state_factor, weighted)  # P~_i dq, (k, m, n)
            prior_variance = einsum("eri,eri->er", projected, weighted)  # dq^T P~_i dq
            new_gain = spread / (prior_variance + measurement / new_measurement_weights)[..., None]
            new_estimate = jacobian + new_gain * innovation[..., None]
            change = _norms(new_estimate - estimate)
            # Only the envs still iterating take the new iterate: each env stops at its own fixed point.
            if running.all():
                estimate, gain, state_weights = new_estimate, new_gain, new_state_weights
                measurement_weights, iterations = new_measurement_weights, np.full(count, iteration)
            else:
                estimate = np.where(running[:, None, None], new_estimate, estimate)
                gain = np.where(running[:, None, None], new_gain, gain)
                state_weights = np.where(running[:, None, None], new_state_weights, state_weights)
                measurement_weights = np.where(running[:, None], new_measurement_weights, measurement_weights)
                iterations = np.where(running, iteration, iterations)
            running &= ~(change <= self.tolerance * _norms(estimate))
            if not running.any():
                break
        # Joseph form with the nominal r, per row (s_i = P_i- dq):
        # P_i- - K_i s_i^T - s_i K_i^T + (dq^T s_i + r) K_i K_i^T.
        spread = einsum("erij,ej->eri", predicted, joint_step)
        nominal = einsum("eri,ei->er", spread, joint_step) + measurement
        gain_spread = gain[..., :, None] * spread[..., None, :]
        new_covariance = (
            predicted
            - gain_spread
            - np.swapaxes(gain_spread, -1, -2)
            + nominal[..., None, None] * gain[..., :, None] * gain[..., None, :]
        )
        weights = np.concatenate([state_weights.reshape(count, m * n), measurement_weights], axis=1)
        self._commit(
            envs,
            factorable,
            estimate.reshape(count, m * n),
            new_covariance,
            gain,
            {"weights": weights, "iterations": iterations},
        )

    def _update_full(self, move: Move, envs) -> None:
        """The full layout's fixed-point update: (mn x mn) covariances, (m x m) systems."""
        jacobian, prior, covariance = self.rows("J", envs), self.rows("x", envs), self.rows("P", envs)
        joint_step = move.joint_step
        count, m, n = jacobian.shape
        size = m * n
        moved = einsum("ec,ec->e", joint_step, joint_step) >= MIN_JOINT_STEP**2
        predicted = covariance + self.R_eta
        # A tiny move, or a predicted covariance that is not positive definite, leaves the env as it was.
        factorable = moved & np.isfinite(predicted).all(axis=(1, 2))
        if not factorable.any():
            return
        state_factor, factorable = _cholesky_rows(
            np.where(factorable[:, None, None], predicted, np.eye(size)), factorable
        )
        # B_r and B_r^-1 of each env (one for all, or one per env with per-env feature_noise_std).
        measurement_factor = env_rows(self._measurement_factor, envs, 2)
        whitener = env_rows(self._measurement_whitener, envs, 2)
        per_env = whitener.ndim == 3
        feature_step = move.feature_step
        innovation = feature_step - einsum("erc,ec->er", jacobian, joint_step)
        factorable &= np.isfinite(innovation).all(axis=1)  # a corrupted measurement: the env is left as it was
        innovation = np.where(factorable[:, None], innovation, 0.0)
        whitened_innovation = _whiten(innovation, whitener, per_env)
        state_weights = np.ones((count, size))
        estimate = prior
        running = factorable.copy()  # envs whose fixed point has not converged yet
        iterations = np.zeros(count, int)
        gain = np.zeros((count, size, m))
        measurement_weights = np.ones((count, m))
        for iteration in range(1, self.max_iterations + 1):
            # Residuals of the current estimate, whitened (the prior's is zero at the start).
            if iteration == 1:
                measurement_residual = whitened_innovation
                new_state_weights = state_weights
            else:
                state_residual = np.linalg.solve(state_factor, (prior - estimate)[:, :, None])[:, :, 0]
                new_state_weights = self._kernel(state_residual)
                residual = feature_step - einsum("erc,ec->er", estimate.reshape(count, m, n), joint_step)
                measurement_residual = _whiten(residual, whitener, per_env)
            new_measurement_weights = self._kernel(measurement_residual)
            inflated_state = (state_factor / new_state_weights[:, None, :]) @ np.swapaxes(state_factor, 1, 2)
            inflated_measurement = (measurement_factor / new_measurement_weights[:, None, :]) @ np.swapaxes(
                measurement_factor, -1, -2
            )
            c_p = einsum("ec,eacb->eab", joint_step, inflated_state.reshape(count, m, n, size))  # C P~
            innovation_covariance = einsum("eabc,ec->eab", c_p.reshape(count, m, m, n), joint_step)
            new_gain = np.swapaxes(np.linalg.solve(innovation_covariance + inflated_measurement, c_p), 1, 2)
            new_estimate = prior + einsum("eij,ej->ei", new_gain, innovation)
            change = np.linalg.norm(new_estimate - estimate, axis=1)
            # Only the envs still iterating take the new iterate: each env stops at its own fixed point.
            estimate = np.where(running[:, None], new_estimate, estimate)
            gain = np.where(running[:, None, None], new_gain, gain)
            state_weights = np.where(running[:, None], new_state_weights, state_weights)
            measurement_weights = np.where(running[:, None], new_measurement_weights, measurement_weights)
            iterations = np.where(running, iteration, iterations)
            running &= ~(change <= self.tolerance * np.linalg.norm(estimate, axis=1))
            if not running.any():
                break
        # Joseph form with the nominal R_upsilon (Chen et al., eq. 31), expanded so that C is
        # never formed: P- - K C P- - (K C P-)^T + K (C P- C^T + R_upsilon) K^T.
        c_predicted = einsum("ec,eacb->eab", joint_step, predicted.reshape(count, m, n, size))  # C P-
        gain_c_p = gain @ c_predicted
        nominal = einsum("eabc,ec->eab", c_predicted.reshape(count, m, m, n), joint_step) + env_rows(
            self.R_upsilon, envs, 2
        )
        new_covariance = predicted - gain_c_p - np.swapaxes(gain_c_p, 1, 2) + gain @ nominal @ np.swapaxes(gain, 1, 2)
        weights = np.concatenate([state_weights, measurement_weights], axis=1)
        self._commit(envs, factorable, estimate, new_covariance, gain, {"weights": weights, "iterations": iterations})

    def _kernel(self, whitened: np.ndarray) -> np.ndarray:
        """Gaussian kernel weights ``exp(-e^2 / (2 sigma^2))``, floored at :data:`MIN_WEIGHT`."""
        return np.maximum(np.exp(-0.5 * (whitened / self.kernel_width) ** 2), MIN_WEIGHT)


def _norms(values: np.ndarray) -> np.ndarray:
    """Per env, the Euclidean norm of all of ``values`` (k, ...), as ``np.linalg.norm`` of the rows takes it."""
    return np.sqrt(np.add.reduce((values * values).reshape(len(values), -1), axis=1))


def _forward_substitution(lower: np.ndarray, right: np.ndarray) -> np.ndarray:
    """``lower^-1 right`` for stacked lower-triangular ``lower`` (..., n, n) and ``right`` (..., n).

    Column by column (n steps, each over the whole stack): ``np.linalg.solve`` on a stack of
    small matrices costs about a millisecond per call for 64 envs x 20 rows.
    """
    solution = np.empty_like(right)
    for index in range(right.shape[-1]):
        known = einsum("...j,...j->...", lower[..., index, :index], solution[..., :index])
        solution[..., index] = (right[..., index] - known) / lower[..., index, index]
    return solution


def _cholesky_rows(matrices: np.ndarray, usable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cholesky factors of a batch (k, ..., d, d); ``usable`` (k,) cleared where an env's is not positive definite."""
    try:
        return np.linalg.cholesky(matrices), usable
    except np.linalg.LinAlgError:  # rare: find the culprits one by one
        factors = np.broadcast_to(np.eye(matrices.shape[-1]), matrices.shape).copy()
        usable = usable.copy()
        for row in np.flatnonzero(usable):
            try:
                factors[row] = np.linalg.cholesky(matrices[row])
            except np.linalg.LinAlgError:
                usable[row] = False
        return factors, usable
