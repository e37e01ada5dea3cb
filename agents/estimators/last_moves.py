"""Estimators that solve eq. 2 over a set of stored moves: 3LAST, 3+REL, 10LASTW, 10+REL."""

from __future__ import annotations

import numpy as np

from agents.estimators.base import JacobianEstimator, Move
from agents.history import DEFAULT_FEATURE_ERROR, DEFAULT_MIN_DISTANCE, DEFAULT_RELIABLE_INCREMENT, MoveHistory
from agents.linalg import DEFAULT_RCOND, all_true, any_true, batched_safe_solve, stacked_singular_values
from vs_gym.validation import check_choice, check_integer, check_number

#: Valid values of ``selection``.
SELECTIONS = ("last", "reliable")
#: Valid values of ``weighting``.
WEIGHTINGS = ("none", "reliability")


class LastMovesEstimator(JacobianEstimator):
    """Least squares over a set of stored moves (paper eq. 2), chosen by recency or reliability.

    After every move the estimator stacks the selected moves' equations::

        [ds_1^T; ...; ds_K^T] = [dq_1^T; ...; dq_K^T] J^T

    (each row optionally multiplied by the move's reliability, eq. 12) and solves for ``J^T`` in
    the least-squares sense. The paper's variants (section 3.3) are fixed options of this class
    in :mod:`agents.registry`:

    ========  ========  =============  ===========  ============
    name      n_moves   selection      among_last   weighting
    ========  ========  =============  ===========  ============
    3LAST     3         ``"last"``     --           ``"none"``
    3+REL     3         ``"reliable"`` 10           ``"none"``
    10LASTW   10        ``"last"``     --           ``"reliability"``
    10+REL    10        ``"reliable"`` None (all)   ``"none"``
    ========  ========  =============  ===========  ============

    Parameters
    ----------
    n_moves : int
        How many moves to solve over (>= 1; >= n for a determined system). Default 3.
    selection : {"last", "reliable"}
        The ``n_moves`` most recent moves, or the most reliable ones (eq. 12) at the current
        joint position. Default ``"last"``.
    among_last : int or None
        With ``selection="reliable"``: choose among this many most recent moves (None: among
        every move of the episode). Default None.
    weighting : {"none", "reliability"}
        Whether each move's row is multiplied by its reliability. Default ``"none"``.
    feature_error, reliable_increment, min_distance : float
        R (px), F (px) and the Factor2 floor (mm/deg) of the reliability; see
        :class:`agents.history.MoveHistory`.
    rcond : float
        Relative singular-value cut-off of the solve (see :func:`agents.linalg.safe_solve`),
        in [0, 1). Default 1e-6: only numerical safety, so the paper's estimators stay as the
        paper states them (plain least squares).

    Attributes
    ----------
    J : ndarray, shape (N, m, n)
        The current estimates, one per env of the batch.
    history : MoveHistory
        Every stored move of each env's episode.
    solved_joint_steps : ndarray, shape (N, K, n), or None
        Per env, the joint-step matrix the last estimate was solved from: the selected moves'
        ``dq`` rows, times their reliability for ``weighting="reliability"``; zero rows pad a
        set of fewer than ``K = n_moves`` moves.
    solved_counts : ndarray, shape (N,) of int, or None
        Per env, how many moves that matrix holds (0 before the first update).
    move_condition : ndarray, shape (N,)
        Per env, its condition number (computed when read); inf when the rows do not span
        joint space; NaN before the first update.

    Notes
    -----
    Numerical safety: the system is solved by a truncated SVD with the last good estimate as
    prior, so directions the selected moves do not excite (moves all in one direction, a
    common case in tracking) keep their previous value instead of becoming zero or huge. Moves
    shorter than :data:`agents.estimators.base.MIN_JOINT_STEP` are not stored; after such a
    move the estimate is unchanged. A solve that gives no finite estimate rolls the whole
    update back, the stored move included (:class:`~agents.estimators.JacobianEstimator`).
    Before ``n`` independent moves are stored the same prior fills the undetermined directions.

    A larger ``rcond`` is a regularisation, not the paper's method: it helps 3LAST, whose three
    successive moves along a smooth trajectory nearly point the same way (the weakness the
    paper names), and leaves 10+REL unchanged up to a few percent.

    Examples
    --------
    >>> import numpy as np
    >>> J = np.arange(6.0).reshape(2, 3)
    >>> estimator = LastMovesEstimator(n_moves=3)
    >>> moves = [Move.between(np.zeros(3), np.zeros(2), dq, J @ dq) for dq in np.eye(3)]
    >>> estimator.initialize(np.zeros((2, 3)), moves[:1])
    >>> for move in moves[1:]:
    ...     _ = estimator.update(move)
    >>> estimator.J.shape, bool(np.allclose(estimator.J[0], J))
    ((1, 2, 3), True)
    """

    def __init__(
        self,
        n_moves: int = 3,
        selection: str = "last",
        among_last: int | None = None,
        weighting: str = "none",
        feature_error: float = DEFAULT_FEATURE_ERROR,
        reliable_increment: float = DEFAULT_RELIABLE_INCREMENT,
        min_distance: float = DEFAULT_MIN_DISTANCE,
        rcond: float = DEFAULT_RCOND,
    ):
        self.n_moves = check_integer("n_moves", n_moves, low=1)
        self.selection = check_choice("selection", selection, SELECTIONS)
        # among_last: None (every move) or a pool at least as large as the selection.
        self.among_last = None if among_last is None else check_integer("among_last", among_last, low=self.n_moves)
        self.weighting = check_choice("weighting", weighting, WEIGHTINGS)
        self.rcond = check_number("rcond", rcond, 0.0, 1.0, high_open=True)
        self.history = MoveHistory(feature_error, reliable_increment, min_distance)
        self.resize(1)

    state = ("J", "solved_joint_steps", "solved_counts")
    nested = ("history",)

    def _initialize(self, jacobian, moves: list[Move], envs) -> None:
        """Start from ``jacobian`` and store the exploratory ``moves`` in the history."""
        rows = np.arange(self.n_envs) if envs is None else envs
        self.history.forget(rows)
        for move in moves:
            self.history.add(move, rows)
        self.put("J", envs, jacobian)

    @property
    def move_condition(self) -> np.ndarray:
        """Per env (N,), the condition number of :attr:`solved_joint_steps` (NaN before the first update)."""
        if self.solved_joint_steps is None:
            return np.full(self.n_envs, np.nan)
        conditions = condition_numbers(self.solved_joint_steps, self.solved_counts)
        return np.where(self.solved_counts > 0, conditions, np.nan)

    def selected(self, joints, envs=None) -> np.ndarray:
        """Indices (k, K) into :attr:`history` of the moves the next solve uses, at joint positions ``joints`` (k, n).

        -1 marks the missing moves of an env with fewer than ``n_moves`` stored.
        """
        if self.selection == "last":
            return self.history.last(self.n_moves, envs)
        return self.history.most_reliable(self.n_moves, joints, self.among_last, envs)

    def update(self, move: Move, envs=None) -> np.ndarray:
        """Store ``move`` and solve eq. 2 over the selected moves, in each env of ``envs``."""
        stored = self.history.add(move, envs)
        if not any_true(stored):
            return self.J
        rows = envs
        if not all_true(stored):  # the other envs' estimates stay as they were
            rows = np.flatnonzero(stored) if envs is None else envs[stored]
            move = move.rows(stored)
        joints = move.joints_after
        indices = self.selected(joints, rows)
        moves = self.history.gather(None, indices, rows)
        self._selected = (indices, moves)  # the moves of this solve, every field (FUNDMAT reads the features before)
        joint_steps = self.history.field(moves, "joint_steps")
        feature_steps = self.history.field(moves, "feature_steps")
        if self.weighting == "reliability":
            reliability = self.history.reliability(joints, envs=rows, moves=moves)
            weights = np.where(indices >= 0, reliability, 0.0)[:, :, None]
            joint_steps, feature_steps = weights * joint_steps, weights * feature_steps
        self.put("solved_joint_steps", rows, joint_steps)
        self.put("solved_counts", rows, (indices >= 0).sum(axis=1), fill=0)
        # An unusable solve leaves J non-finite (NaN): the base class then rolls that env's
        # whole update back, the stored move included.
        self.put("J", rows, self.solve(joint_steps, feature_steps, indices, rows))
        return self.J

    def solve(self, joint_steps, feature_steps, indices, envs) -> np.ndarray:
        """The Jacobians (k, m, n) from the stacked (weighted) rows of eq. 2 (k, K, n), (k, K, m).

        ``indices`` (k, K) are the moves' indices in :attr:`history` (-1: a zero row of
        padding), ``envs`` the envs; NaN for an env whose solve is unusable.
        """
        prior = self.rows("J", envs).swapaxes(1, 2)
        return batched_safe_solve(joint_steps, feature_steps, self.rcond, prior).swapaxes(1, 2)


def condition_numbers(joint_steps: np.ndarray, counts: np.ndarray | None = None) -> np.ndarray:
    """2-norm condition numbers (k,) of stacks of joint steps (k, K, n) (rows): inf where rank < n.

    Fewer rows than joints (``counts``, the rows that are moves and not zero padding), or rows
    that do not span joint space, determine J only in part; their condition is infinite.
    """
    rows, columns = joint_steps.shape[1:]
    counts = np.full(len(joint_steps), rows) if counts is None else counts
    if rows < columns:
        return np.full(len(joint_steps), np.inf)
    singular_values = stacked_singular_values(joint_steps)
    full_rank = (counts >= columns) & (singular_values[:, -1] > 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(full_rank, singular_values[:, 0] / np.where(full_rank, singular_values[:, -1], 1.0), np.inf)
