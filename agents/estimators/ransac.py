"""RANSAC over the stored moves: eq. 2 fitted to minimal sets, the best consensus refitted.

Follows M. A. Fischler, R. C. Bolles, "Random sample consensus", Commun. ACM 24 (1981), with
the truncated-quadratic (MSAC) score of P. H. S. Torr, A. Zisserman, "MLESAC", CVIU 78 (2000).
"""

from __future__ import annotations

import math

import numpy as np

from agents.batch import as_rows
from agents.estimators.last_moves import LastMovesEstimator
from agents.estimators.robust import weighted_rows_solve
from agents.history import DEFAULT_FEATURE_ERROR, DEFAULT_MIN_DISTANCE, DEFAULT_RELIABLE_INCREMENT
from agents.linalg import DEFAULT_RCOND, batched_safe_solve, einsum
from vs_gym.validation import check_integer, check_number

#: Default inlier threshold (px) on one coordinate of a move's residual ``ds - J dq``: about
#: 3.5 standard deviations of a feature change at 0.5 px of noise per measurement.
DEFAULT_THRESHOLD = 2.5
#: Default bound on the minimal sets tried per update: every triple of ten moves (120).
DEFAULT_MAX_ITERATIONS = 120
#: Most envs whose hypotheses are scored as one array (see :meth:`RansacEstimator.solve`).
CONSENSUS_BLOCK = 8
#: A triple of joint steps whose volume ``|det dQ|`` is below this fraction of the product of
#: their lengths is degenerate (nearly coplanar): its fit is skipped.
MIN_VOLUME_RATIO = 1e-3


def minimal_fits(joint_steps, feature_steps, rcond, prior) -> np.ndarray:
    """``J^T`` (g, T, n, m) solving each minimal set ``dQ_gt J^T = dS_gt`` (g, T, n, n), (g, T, n, m).

    For three joints the inverse is the adjugate (cross products of the rows) over the
    determinant, vectorised; degenerate triples (volume ratio below
    :data:`MIN_VOLUME_RATIO`) get an infinite fit and so are never chosen. Other joint
    counts use the batched truncated solve with each env's ``prior`` (g, n, m) (NaN where
    the data are not finite).
    """
    envs, sets = joint_steps.shape[:2]
    if joint_steps.shape[2:] != (3, 3):
        priors = np.repeat(prior, sets, axis=0)
        flat = batched_safe_solve(
            joint_steps.reshape((envs * sets,) + joint_steps.shape[2:]),
            feature_steps.reshape((envs * sets,) + feature_steps.shape[2:]),
            rcond,
            priors,
        )
        return flat.reshape((envs, sets) + flat.shape[1:])
    a, b, c = joint_steps[..., 0, :], joint_steps[..., 1, :], joint_steps[..., 2, :]
    adjugate = np.stack([np.cross(b, c), np.cross(c, a), np.cross(a, b)], axis=-1)  # columns
    determinant = einsum("gti,gti->gt", a, adjugate[..., 0])
    lengths = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) * np.linalg.norm(c, axis=-1)
    degenerate = ~(np.abs(determinant) > MIN_VOLUME_RATIO * lengths)
    determinant = np.where(degenerate, 1.0, determinant)
    fits = (adjugate / determinant[..., None, None]) @ feature_steps
    return np.where(degenerate[..., None, None], np.inf, fits)


class RansacEstimator(LastMovesEstimator):
    """RANSAC on eq. 2 over the ``n_moves`` most reliable stored moves.

    After every move: draw minimal sets of ``n`` moves (3 for the 3-joint stage) from the
    selected moves, solve eq. 2 exactly on each (a truncated SVD with the last estimate as
    prior, so a degenerate set cannot give a wild fit), score each fit on every selected move,
    keep the best and refit by least squares on its inliers.

    Each feature row of J is its own consensus problem: a residual entry ``ds_k[j] - J[j] dq_k``
    is an inlier of row ``j`` when below ``threshold`` px, and row ``j`` keeps the minimal set
    with the lowest MSAC score ``sum_k min(r_kj^2, threshold^2)``. The minimal sets are shared
    by the rows, so one batch of 3 x 3 solves serves all of them.

    Parameters
    ----------
    threshold : float
        Inlier threshold (px, > 0). Default :data:`DEFAULT_THRESHOLD`.
    max_iterations : int
        Most minimal sets per update (>= 1). When the selected moves have at most that many
        triples, every triple is tried (deterministic); otherwise that many are drawn at
        random. Default 120 (all triples of ten moves).
    seed : int or numpy.random.Generator
        The random stream of the draws: an integer seeds a fresh generator at every
        :meth:`reset` and, per env, at each episode start (:meth:`forget`), so episodes are
        reproducible; a Generator is used as given (shared by the envs of a batch). Default 0.
    n_moves, among_last, feature_error, reliable_increment, min_distance, rcond
        As for 10+REL (:class:`agents.estimators.last_moves.LastMovesEstimator`): the pool
        is the ``n_moves`` (default 10) most reliable moves.

    Attributes
    ----------
    inliers : ndarray (N, K, m) of bool
        Per env, the inliers of each row in the last update's pool.

    Notes
    -----
    Interpretation: the residual is tested per coordinate rather than per move (a detection
    outlier displaces one dot in one image). Rows with fewer than ``n`` inliers are refitted
    on what they have, the prior filling the rest.
    """

    def __init__(
        self,
        threshold: float = DEFAULT_THRESHOLD,
        max_iterations: int = DEFAULT_MAX_ITERATIONS,
        seed: int | np.random.Generator = 0,
        n_moves: int = 10,
        among_last: int | None = None,
        feature_error: float = DEFAULT_FEATURE_ERROR,
        reliable_increment: float = DEFAULT_RELIABLE_INCREMENT,
        min_distance: float = DEFAULT_MIN_DISTANCE,
        rcond: float = DEFAULT_RCOND,
    ):
        if not isinstance(seed, np.random.Generator):
            check_integer("seed", seed, 0)
        self.seed = seed  # before the base class sizes the batch (and so the streams)
        super().__init__(
            n_moves, "reliable", among_last, "none", feature_error, reliable_increment, min_distance, rcond
        )
        self.threshold = check_number("threshold", threshold, 0.0, None, low_open=True, unit="px")
        self.max_iterations = check_integer("max_iterations", max_iterations, 1)

    state = LastMovesEstimator.state + ("inliers",)

    def resize(self, n_envs: int) -> None:
        """Forget every env's estimate and moves; restart each env's random stream from ``seed``."""
        super().resize(n_envs)
        self.rngs = [self._stream() for _ in range(self.n_envs)]

    def forget(self, envs, names=None) -> None:
        """Forget what the envs ``envs`` learnt and restart their random streams from ``seed``."""
        super().forget(envs, names)
        if names is None:
            for env in as_rows(envs, self.n_envs) if envs is not None else range(self.n_envs):
                self.rngs[env] = self._stream()

    def _stream(self) -> np.random.Generator:
        return self.seed if isinstance(self.seed, np.random.Generator) else np.random.default_rng(self.seed)

    def minimal_sets(self, count: int, size: int, rng: np.random.Generator) -> np.ndarray:
        """Indices (T, size) of the minimal sets among ``count`` moves."""
        if math.comb(count, size) <= self.max_iterations:
            # Every combination, in lexicographic order.
            grid = np.indices((count,) * size).reshape(size, -1).T
            return grid[np.all(np.diff(grid, axis=1) > 0, axis=1)]
        return np.argsort(rng.random((self.max_iterations, count)), axis=1)[:, :size]

    def solve(self, joint_steps, feature_steps, indices, envs):
        """The consensus estimates over the selected moves (k, K, n) and (k, K, m) of the envs ``envs``.

        The envs are scored in groups of equal move count (one group in the steady state,
        when every env holds ``n_moves`` moves): a group shares its minimal sets when they
        are every combination, and draws its own per env otherwise.
        """
        rows = np.arange(self.n_envs) if envs is None else envs
        n = joint_steps.shape[2]
        prior = self.rows("J", envs)  # (k, m, n)
        counts = (indices >= 0).sum(axis=1)  # the selected moves come first (most reliable first)
        inliers = np.zeros(feature_steps.shape, bool)
        usable = np.zeros(len(rows), bool)
        for count in np.unique(counts):
            # In blocks of at most CONSENSUS_BLOCK envs: the scoring arrays of a larger block
            # outgrow the cache and cost more per env than they save (benchmarks/agent_speed.py).
            matching = np.flatnonzero(counts == count)
            for group in np.array_split(matching, -(-len(matching) // CONSENSUS_BLOCK)):
                if count <= n:
                    sets = np.broadcast_to(np.arange(count), (len(group), 1, count))
                else:
                    sets = np.stack([self.minimal_sets(count, n, self.rngs[rows[e]]) for e in group])  # (g, T, n)
                group_inliers, group_usable = self._consensus(
                    joint_steps[group, :count], feature_steps[group, :count], sets, prior[group]
                )
                inliers[group, :count] = group_inliers
                usable[group] = group_usable
        self.put("inliers", envs, inliers, fill=False)
        solution = weighted_rows_solve(joint_steps, feature_steps, inliers.astype(float), self.rcond, prior)
        return np.where(usable[:, None, None], solution, np.nan)

    def _consensus(self, joint_steps, feature_steps, sets, prior):
        """Inliers (g, K, m) of the best minimal set of each row of J, and per env whether any fit was finite."""
        group = np.arange(len(sets))[:, None, None]
        fits = minimal_fits(joint_steps[group, sets], feature_steps[group, sets], self.rcond, np.swapaxes(prior, 1, 2))
        usable = np.isfinite(fits).any(axis=(1, 2, 3))
        with np.errstate(invalid="ignore"):
            residuals = feature_steps[:, None] - joint_steps[:, None] @ fits  # (g, T, K, m)
        squared = np.nan_to_num(np.square(residuals), nan=np.inf)
        score = np.minimum(squared, self.threshold**2).sum(axis=2)  # (g, T, m)
        best = np.argmin(score, axis=1)  # (g, m)
        chosen = np.take_along_axis(squared, best[:, None, None, :], axis=1)[:, 0]  # (g, K, m)
        return chosen <= self.threshold**2, usable
