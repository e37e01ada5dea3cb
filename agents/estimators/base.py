"""What every image-Jacobian estimator shares: the move it learns from and its interface."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from agents.batch import BatchState, as_rows
from agents.linalg import all_finite

#: Moves shorter than this (joint-space norm, mm and deg mixed) carry no information about J
#: (the stage's precision is 0.001 mm / deg): the move history and the recursive estimators
#: skip them rather than divide by about zero.
MIN_JOINT_STEP = 1e-3


@dataclass(frozen=True)
class Move:
    """One performed joint move and what the cameras saw of it, for one env or a batch.

    Attributes
    ----------
    joint_step : ndarray, shape (n,) or (k, n)
        ``dq_k = q_k - q_{k-1}`` from the encoders ``(mm, deg, deg)``; with a leading axis,
        one row per environment of a batch.
    feature_step : ndarray, shape (m,) or (k, m)
        ``ds_k = s_k - s_{k-1}`` of the measured features (px).
    joints_before, joints_after : ndarray, shape (n,) or (k, n)
        ``q_{k-1}`` and ``q_k``.
    features_before, features_after : ndarray, shape (m,) or (k, m)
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
        """The move from one observation ``(q, s)`` to the next (single or batched arrays)."""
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

    @property
    def batched(self) -> bool:
        """Whether the arrays carry a leading environment axis."""
        return np.ndim(self.joint_step) == 2

    def as_batch(self) -> Move:
        """The move as a batch (of one, if it was a single move)."""
        if self.batched:
            return self
        return Move(*(np.asarray(value, float)[None] for value in self.__dict__.values()))

    def rows(self, envs) -> Move:
        """The rows ``envs`` of a batched move."""
        return Move(*(value[envs] for value in self.__dict__.values()))


def _with_rollback(update):
    """Wrap a subclass's ``update`` so that an env left with a non-finite J gets its whole prior state back."""

    @functools.wraps(update)
    def update_or_roll_back(self, move, envs=None):
        move = move.as_batch()
        envs = as_rows(envs, self.n_envs)
        if self.J is None:  # not initialised: nothing to update or roll back to
            return self.J
        saved = self.snapshot()
        try:
            update(self, move, envs)
        except BaseException:
            self.restore(saved)
            raise
        updated = self.rows("J", envs)
        if all_finite(updated):  # the common case: no per-env check
            return self.J
        bad = ~np.isfinite(updated).all(axis=(1, 2))
        if bad.any():
            self.restore(saved, np.flatnonzero(bad) if envs is None else envs[bad])
        return self.J

    update_or_roll_back.rolls_back = True
    return update_or_roll_back


class JacobianEstimator(BatchState):
    """Interface of an online image-Jacobian estimator for a batch of envs (filterpy style).

    An estimator sees only what a real controller sees: encoder readings, measured features
    and what its factory took from the :class:`agents.context.AgentContext` (for FUNDMAT the
    weakly calibrated fundamental matrix, for KALMAN the measured noise level). It estimates
    the Jacobian of each of ``n_envs`` environments at once: its visible state carries a
    leading environment axis, the current estimates are ``J`` of shape (N, m, n) (px/mm,
    px/deg; NaN rows for environments not initialised yet), RLS's ``P`` is (N, n, n). A
    single environment is a batch of one: ``J[0]`` is its estimate.

    Lifecycle: :meth:`initialize` with the initial Jacobians of the exploratory moves (and
    those moves), then :meth:`update` after every further move; :meth:`forget` the rows of
    environments that start an episode; :meth:`resize` for a new batch. Both methods also
    take the single form, one (m, n) Jacobian and single :class:`Move` objects, which they
    treat as a batch of one. The registry's factory builds one estimator per agent; it is
    never copied.

    Rollback, per environment. Every subclass's ``update`` is wrapped (in
    ``__init_subclass__``) so that an environment whose updated ``J`` is not finite gets the
    WHOLE state of its row back (``J`` with RLS's ``P``, KALMAN's ``x``, ``P`` and ``K``, its
    stored moves), leaving the other environments' updates in place; if the update raises,
    the whole batch is restored. :meth:`snapshot` takes the attributes named in ``state``
    (and the ``snapshot()`` of the ``nested`` ones, such as the move history), which is exact
    under this convention: **an update assigns new arrays to its state attributes rather than
    writing into the old ones** (``self.P = ...`` or :meth:`put`, never ``self.P[...] =``).

    Subclasses implement ``_initialize(jacobian, moves, envs)`` (optional) and
    ``update(move, envs)``: ``move`` a batched :class:`Move` of the rows ``envs`` (an index
    array, or None for every row). A new estimator is one subclass plus a line
    ``agents.register("NAME", MyEstimator)``.
    """

    #: Current estimates, shape (N, m, n), or None before any initialisation.
    J: np.ndarray | None = None
    #: Whether the estimator reads ground truth (ORACLE). Marked in every table.
    privileged: bool = False
    #: Constructor parameters that take one value per env of the batch (a leading env axis),
    #: such as KALMAN's measured noise or FUNDMAT's calibrated F: what the context of a batch
    #: of seeds holds per env (``agents.AgentContext.from_env(vector_env, seed=[...])``).
    per_env_parameters: tuple[str, ...] = ()
    state = ("J",)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        update = cls.__dict__.get("update")
        if update is not None and not getattr(update, "rolls_back", False):
            cls.update = _with_rollback(update)

    @property
    def ready(self) -> np.ndarray:
        """Per environment (N,), whether it has an estimate (was initialised this episode)."""
        if self.J is None:
            return np.zeros(self.n_envs, bool)
        return ~np.isnan(self.J[:, 0, 0])

    @property
    def move_condition(self) -> np.ndarray:
        """Per environment (N,), the condition number of the joint-step matrix its last estimate
        was solved from; NaN for estimators without a move set (see
        :meth:`agents.base.ServoAgent.move_conditions`)."""
        return np.full(self.n_envs, np.nan)

    def initialize(self, jacobian, moves: list[Move], envs=None) -> None:
        """Start the rows ``envs`` from ``jacobian`` (k, m, n), estimated from the exploratory ``moves``.

        Parameters
        ----------
        jacobian : ndarray, shape (k, m, n) or (m, n)
            The initial estimates; a single (m, n) one starts a batch of one.
        moves : list of Move
            The exploratory moves, each batched over the same ``k`` environments (or single).
        envs : array_like of int, optional
            The rows to start (None: a new batch of ``k`` environments, all started).
        """
        jacobian = np.asarray(jacobian, dtype=float)
        moves = [move.as_batch() for move in moves]
        if jacobian.ndim == 2:
            jacobian = jacobian[None]
        envs = as_rows(envs, self.n_envs)
        if envs is None:
            self.resize(len(jacobian))
        self._initialize(jacobian, moves, envs)

    def _initialize(self, jacobian: np.ndarray, moves: list[Move], envs) -> None:
        self.put("J", envs, jacobian)

    def update(self, move: Move, envs=None) -> np.ndarray:
        """Learn from one more move of the rows ``envs`` (None: all) and return ``J`` (rolled back where not finite)."""
        raise NotImplementedError

    def reset(self) -> None:
        """Forget everything, as at the start of an episode, keeping the batch size."""
        self.resize(self.n_envs)

    def snapshot(self) -> dict:
        """The estimator's per-environment state, for :meth:`restore` (see the class docstring)."""
        attributes = {name: getattr(self, name) for name in self.state}
        nested = {name: getattr(self, name).snapshot() for name in self.nested}
        return {"attributes": attributes, "nested": nested}

    def restore(self, snapshot: dict, envs=None) -> None:
        """Put back the state :meth:`snapshot` took: of every row, or of the rows ``envs`` only."""
        for name, saved in snapshot["attributes"].items():
            if envs is None or saved is None:
                if envs is None or getattr(self, name) is None:
                    setattr(self, name, saved)
                else:  # the rows had no state before: blank them
                    self.forget(envs, names=(name,))
            elif getattr(self, name) is not saved:
                self.put(name, envs, saved[envs])
        for name, saved in snapshot["nested"].items():
            getattr(self, name).restore(saved, envs)
