"""Robust move-set estimators: eq. 2 with an M-estimator loss (Huber or Cauchy) by IRLS.

Follows the M-estimation of P. J. Huber, "Robust Statistics" (Wiley 1981), solved by
iteratively reweighted least squares (P. W. Holland, R. E. Welsch, "Robust regression using
iteratively reweighted least-squares", Commun. Statist. A6 (1977)); the losses and their
scaling are those of ``scipy.optimize.least_squares(loss=..., f_scale=threshold)``, so that
either can check the other.
"""

from __future__ import annotations

import numpy as np

from agents.estimators.last_moves import LastMovesEstimator
from agents.history import DEFAULT_FEATURE_ERROR, DEFAULT_MIN_DISTANCE, DEFAULT_RELIABLE_INCREMENT
from agents.linalg import DEFAULT_RCOND, batched_safe_solve, einsum
from vs_gym.validation import check_choice, check_integer, check_number

#: The robust losses (``rho`` of ``z = (r / threshold)^2``, as in scipy's least_squares).
LOSSES = ("huber", "cauchy")
#: Default loss threshold (px): about 1.345 (Huber's 95%-efficiency constant) times the
#: standard deviation of a feature change at 0.5 px of noise per measurement (sqrt(2) 0.5 px).
DEFAULT_THRESHOLD = 1.0
#: Default bound on the IRLS iterations.
DEFAULT_IRLS_ITERATIONS = 10
#: IRLS stops when J changes by less than this, relatively (far below the noise's effect).
IRLS_TOLERANCE = 1e-6


def loss_weights(residuals: np.ndarray, loss: str, threshold: float) -> np.ndarray:
    """IRLS weights ``rho'(z)`` of residuals ``r`` (``z = (r / threshold)^2``).

    Huber: 1 inside the threshold, ``threshold / |r|`` outside. Cauchy: ``1 / (1 + z)``.
    """
    z = np.square(residuals / threshold)
    if loss == "huber":
        return 1.0 / np.sqrt(np.maximum(z, 1.0))
    return 1.0 / (1.0 + z)


def loss_cost(residuals: np.ndarray, loss: str, threshold: float, axes=None) -> np.ndarray:
    """``0.5 threshold^2 sum rho(z)`` over ``axes`` (scipy's least_squares cost).

    Huber: ``rho(z) = z`` for ``z <= 1`` else ``2 sqrt(z) - 1``; Cauchy: ``log(1 + z)``.
    Either is ``0.5 r^2`` for residuals well inside the threshold.
    """
    z = np.square(residuals / threshold)
    rho = np.where(z <= 1.0, z, 2.0 * np.sqrt(z) - 1.0) if loss == "huber" else np.log1p(z)
    return 0.5 * threshold**2 * np.sum(rho, axis=axes)


def weighted_rows_solve(joint_steps, feature_steps, weights, rcond, prior) -> np.ndarray:
    """Each row of each env's J by its own weighted least squares over the moves.

    Row ``j`` of env ``e`` minimises ``sum_k weights[e, k, j] (ds_ek[j] - J_e[j] dq_ek)^2``,
    truncated as :func:`agents.linalg.safe_solve` truncates the row's weighted system
    ``sqrt(w) dQ`` (singular values below ``rcond`` times the largest dropped, the prior kept
    there).

    Parameters
    ----------
    joint_steps : ndarray (k, K, n)
    feature_steps, weights : ndarray (k, K, m)
    rcond : float
    prior : ndarray (k, m, n)

    Returns
    -------
    ndarray (k, m, n)

    Notes
    -----
    Solved through the n x n normal matrices ``dQ^T W_j dQ`` and their eigen-decomposition
    (eigenvalues are the squared singular values of ``sqrt(W_j) dQ``, so the cut-off is
    ``rcond^2``): a batch of 3 x 3 problems costs a fraction of the batched SVD of the
    K x 3 systems, and the rounding lost by squaring (about ``1 / rcond`` times machine
    precision in the kept directions) is far below the noise.
    """
    residual = feature_steps - einsum("ekc,erc->ekr", joint_steps, prior)  # (k, K, m)
    normal = einsum("ekr,eki,ekj->erij", weights, joint_steps, joint_steps)  # (k, m, n, n)
    moment = einsum("ekr,eki->eri", weights * residual, joint_steps)  # (k, m, n)
    eigenvalues, vectors = np.linalg.eigh(normal)
    keep = eigenvalues > rcond**2 * eigenvalues[..., -1:]
    inverse = np.divide(1.0, eigenvalues, out=np.zeros_like(eigenvalues), where=keep)
    projected = einsum("erij,eri->erj", vectors, moment)  # V^T h
    return prior + einsum("erij,erj->eri", vectors, inverse * projected)


def irls_solve(
    joint_steps,
    feature_steps,
    loss: str,
    threshold: float,
    rcond: float,
    prior,
    max_iterations: int = DEFAULT_IRLS_ITERATIONS,
    tolerance: float = IRLS_TOLERANCE,
):
    """The M-estimates of J (k, m, n) from eq. 2's rows (k, K, n), (k, K, m), by IRLS from least squares.

    Each feature row of J is its own regression on the joint steps (each residual entry
    ``ds_k[j] - J[j] dq_k`` gets its own weight), so a detection outlier, which displaces
    one dot's coordinates in one image, down-weights those coordinates' rows of the moves
    it touches and nothing else. Each env iterates until its own estimate stops changing
    (an env that has converged keeps its estimate while the others go on). NaN for an env
    whose data are not finite. Zero rows (padding) change nothing.
    """
    jacobian = np.swapaxes(batched_safe_solve(joint_steps, feature_steps, rcond, np.swapaxes(prior, 1, 2)), 1, 2)
    running = np.isfinite(jacobian).all(axis=(1, 2))
    if not running.all():  # iterate on the usable envs only (NaN would poison the eigensolver)
        if running.any():
            usable = np.flatnonzero(running)
            jacobian[usable] = irls_solve(
                joint_steps[usable],
                feature_steps[usable],
                loss,
                threshold,
                rcond,
                prior[usable],
                max_iterations,
                tolerance,
            )
        return jacobian
    for _ in range(max_iterations):
        residuals = feature_steps - einsum("ekc,erc->ekr", joint_steps, jacobian)  # (k, K, m)
        weights = loss_weights(residuals, loss, threshold)
        updated = weighted_rows_solve(joint_steps, feature_steps, weights, rcond, prior)
        change = np.abs(updated - jacobian).max(axis=(1, 2))
        jacobian = np.where(running[:, None, None], updated, jacobian)
        running &= ~(change <= tolerance * np.abs(jacobian).max(axis=(1, 2)))
        if not running.any():
            break
    return jacobian


def check_loss(loss: str, threshold) -> tuple[str, float]:
    """Validated ``loss`` (one of :data:`LOSSES`) and ``threshold`` (px, > 0)."""
    return check_choice("loss", loss, LOSSES), check_number("threshold", threshold, 0.0, None, low_open=True, unit="px")


class RobustLastMovesEstimator(LastMovesEstimator):
    """10+REL with a robust loss: the M-estimate of eq. 2 over the most reliable moves.

    Minimises ``sum_k sum_j rho((ds_k[j] - J[j] dq_k) / threshold)`` over the selected moves
    by IRLS (see :func:`irls_solve`), started from the least-squares solution that 10+REL
    returns. With a threshold much larger than every residual it is 10+REL (tested).

    Parameters
    ----------
    loss : {"huber", "cauchy"}
        The M-estimator. Default ``"huber"`` (convex: IRLS reaches its unique minimum).
    threshold : float
        Where the loss stops being quadratic (px, > 0). Default :data:`DEFAULT_THRESHOLD`.
    max_iterations : int
        Bound on the IRLS iterations (>= 1). Default 10.
    n_moves, selection, among_last, weighting, feature_error, reliable_increment, min_distance, rcond
        As for :class:`agents.estimators.last_moves.LastMovesEstimator`; the defaults make
        10+REL (the ten most reliable of all moves, unweighted).

    Notes
    -----
    Interpretation: the loss acts on each residual entry (one feature coordinate of one
    move), not on a move's whole residual vector, because a detection outlier hits one dot
    in one image. IRLS is used rather than ``scipy.optimize.least_squares(loss=...)``: each
    row is a 3-unknown weighted least squares, all 20 rows solved as one batch, which costs
    tens of microseconds per iteration where scipy's generic solver costs milliseconds.
    """

    def __init__(
        self,
        loss: str = "huber",
        threshold: float = DEFAULT_THRESHOLD,
        max_iterations: int = DEFAULT_IRLS_ITERATIONS,
        n_moves: int = 10,
        selection: str = "reliable",
        among_last: int | None = None,
        weighting: str = "none",
        feature_error: float = DEFAULT_FEATURE_ERROR,
        reliable_increment: float = DEFAULT_RELIABLE_INCREMENT,
        min_distance: float = DEFAULT_MIN_DISTANCE,
        rcond: float = DEFAULT_RCOND,
    ):
        super().__init__(
            n_moves, selection, among_last, weighting, feature_error, reliable_increment, min_distance, rcond
        )
        self.loss, self.threshold = check_loss(loss, threshold)
        self.max_iterations = check_integer("max_iterations", max_iterations, 1)

    def solve(self, joint_steps, feature_steps, indices, envs):
        """The M-estimates of J over the selected moves (NaN where unusable)."""
        prior = self.rows("J", envs)
        return irls_solve(joint_steps, feature_steps, self.loss, self.threshold, self.rcond, prior, self.max_iterations)
