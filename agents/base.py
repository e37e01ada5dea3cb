"""The one agent interface, and the classical agent: an estimator plus a control law.

Every agent, classical or learned, is driven through Stable-Baselines3's policy interface::

    action, state = agent.predict(observation, state=None, episode_start=None, deterministic=True)

so that SB3's ``evaluate_policy`` and the project's harness drive all of them alike. The
observation is the environment's dict (``features``, ``joints``, ``desired``), single or batched
as a vector environment returns it; the action is the normalised joint step in [-1, 1].
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

import numpy as np

from agents.context import AgentContext, channel_rows
from agents.estimators.base import MIN_JOINT_STEP, JacobianEstimator, Move
from agents.laws import ControlLaw, make_law
from agents.linalg import all_finite, any_true, batched_safe_solve
from vs_gym.validation import check_number


class Agent:
    """Interface of every agent: SB3's ``predict``."""

    #: The agent's name, as :func:`agents.make` knows it.
    name: str = ""

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """The action for an observation, and the (unused, None) recurrent state.

        Parameters
        ----------
        observation : dict of ndarray
            One environment's observation, or a vector environment's batch of them.
        state : None
            Ignored; classical agents keep their state themselves (SB3 compatibility).
        episode_start : array_like of bool, optional
            Per environment, whether this observation starts an episode; the agent then
            forgets what it learnt. None means "only if the agent has never seen one".
        deterministic : bool
            Ignored by the classical agents, which are deterministic.
        """
        raise NotImplementedError


def episode_starts(episode_start, n_envs: int) -> np.ndarray:
    """``predict``'s ``episode_start`` as a boolean array: one value per env, or one for all of them.

    Raises
    ------
    ValueError
        If it holds neither ``n_envs`` values nor one.
    """
    starts = np.asarray(episode_start, dtype=bool).reshape(-1)
    if len(starts) != n_envs and len(starts) != 1:
        raise ValueError(
            f"episode_start must hold one bool per env ({n_envs}) or one for all of them, got {len(starts)}"
        )
    return starts


class Exploration:
    """The initial exploratory moves: each joint alone by a small step (paper section 1).

    Gives ``n`` linearly independent moves, from which ``J_0 = dS dQ^-1``.

    Parameters
    ----------
    fraction : float
        Size of each move as a fraction of the joint step limit, in (0, 1]. Default 0.25
        (1.5 mm, 0.75 deg and 1 deg on the default stage: a few px of feature change, well
        above the detection error).
    """

    def __init__(self, fraction: float = 0.25):
        self.fraction = check_number("exploration_fraction", fraction, 0.0, 1.0, low_open=True)

    #: Exploratory moves whose joint steps are more ill-conditioned than this are explored again.
    MAX_CONDITION = 1e6

    def actions(self, indices: np.ndarray, reverse: np.ndarray, n_joints: int) -> np.ndarray:
        """Normalised actions (k, n) of exploratory moves ``indices`` (k,), backwards where ``reverse``."""
        actions = np.zeros((len(indices), n_joints))
        actions[np.arange(len(indices)), indices] = np.where(reverse, -self.fraction, self.fraction)
        return actions

    @classmethod
    def initial_jacobians(cls, joint_steps: np.ndarray, feature_steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``J_0 = dS dQ^-1`` (k, m, n) of each env's moves (k, n, n), (k, n, m), and whether it exists (k,).

        It does not (NaN) for moves that are not independent (condition above :attr:`MAX_CONDITION`).
        """
        with np.errstate(divide="ignore", invalid="ignore"):
            independent = np.linalg.cond(joint_steps) < cls.MAX_CONDITION
        solution = np.swapaxes(batched_safe_solve(joint_steps, feature_steps), 1, 2)
        independent &= np.isfinite(solution).all(axis=(1, 2))
        return np.where(independent[:, None, None], solution, np.nan), independent

    @classmethod
    def initial_jacobian(cls, moves: list[Move]) -> np.ndarray | None:
        """``J_0`` of one env's moves; None if they are not independent."""
        joint_steps = np.array([move.joint_step for move in moves])[None]
        feature_steps = np.array([move.feature_step for move in moves])[None]
        jacobians, independent = cls.initial_jacobians(joint_steps, feature_steps)
        return jacobians[0] if independent[0] else None


#: Whether :func:`agents.laws.make_law` takes the agent's context (privileged laws read it).
_LAW_TAKES_CONTEXT = "context" in inspect.signature(make_law).parameters


def law_factory(law, gain: float = 1.0, context: AgentContext | None = None) -> Callable[[], ControlLaw]:
    """A zero-argument factory of fresh control laws, checked by building one now.

    Parameters
    ----------
    law : str or callable
        A law name or spec for :func:`agents.laws.make_law` (``"predictive"``,
        ``"proportional"``, ...), or a zero-argument callable returning a fresh
        :class:`~agents.laws.ControlLaw` (it then sets its own gain).
    gain : float
        The law's gain (for a name or spec). Never ignored: with a callable it must stay 1.
    context : AgentContext, optional
        Handed to ``make_law`` (privileged laws read ``context.reference_source``).

    Raises
    ------
    ValueError
        For a bad law or gain, or a law object (a law may keep state, so the agent needs a way
        to build a fresh one for each batch).
    """
    if isinstance(law, ControlLaw):
        raise ValueError(
            f"law must be a law name or spec, or a zero-argument factory of fresh laws (one per batch), "
            f"got the law object {law!r}"
        )
    if isinstance(law, str):
        options = {"context": context} if _LAW_TAKES_CONTEXT else {}

        def factory() -> ControlLaw:
            return make_law(law, gain, **options)

    elif callable(law):
        if check_number("gain", gain) != 1.0:
            raise ValueError(f"gain must be left at 1 when law is a factory (it sets its own gain), got {gain!r}")
        factory = law
    else:
        raise ValueError(f"law must be a law name or spec, or a zero-argument factory of laws, got {law!r}")
    probe = factory()  # validates the law and its gain now, not at the first step
    if not isinstance(probe, ControlLaw):
        raise ValueError(f"law factory must return a ControlLaw, got {probe!r}")
    return factory


class ServoAgent(Agent):
    """A classical visual-servoing agent: exploration, an estimator and a control law.

    Parameters
    ----------
    estimator : callable
        Zero-argument factory of fresh estimators (:func:`agents.make` binds the registry's
        factory to the context). The agent builds one for each batch it is given and sizes it
        for the batch (:meth:`JacobianEstimator.resize`): each environment has its own rows of
        the estimator's state, forgotten at its episode starts; an estimator is never copied.
    context : AgentContext or array_like
        What the agent knows about its rig (:class:`agents.context.AgentContext`), or just the
        per-period joint step limit ``(mm, deg, deg)``: actions are joint steps divided by it.
    law : str or callable
        ``"predictive"`` (default, eq. 11), ``"proportional"``, another name or spec of
        :func:`agents.laws.make_law`, or a zero-argument factory of laws. Each batch gets a
        fresh law, with its state (if any) one row per environment.
    gain : float
        Gain of the law on the feature error (both paper laws), in (0, 2). Default 1.
    exploration_fraction : float
        Size of the exploratory moves (see :class:`Exploration`).
    name : str
        Name shown in results (:func:`agents.make`: the spec as written).
    privileged : bool
        Whether the estimator reads ground truth (ORACLE). The agent is privileged if its
        estimator or its law is.
    dither : float
        Exploratory dithering (Sutanto et al., the remedy paper.md section 2 cites for 3LAST):
        size of the perturbation, as a fraction of the joint step limit, in [0, 1). Default 0
        (off, the paper's agents). See Notes.
    dither_condition : float
        Dither only when the condition number of the moves the estimator solved with
        (:attr:`JacobianEstimator.move_condition`, joint units) exceeds this (> 1). Default 100.

    Notes
    -----
    A batch of ``N`` environments is stepped as arrays: one estimator and one law hold every
    environment's state (a leading axis of ``N``), and exploration, stalled moves, episode
    starts (``episode_start``) and dithering are kept per environment. A single environment
    is a batch of one, through the same code. The step is scaled down as a whole, keeping
    its direction, when one joint would exceed its limit. When an update leaves an
    environment's estimate non-finite the estimator restores that environment's whole
    previous state itself (:class:`agents.estimators.JacobianEstimator`); the agent makes no
    move when the law finds the estimate unusable.

    Dithering. Along a smooth trajectory the last few moves nearly point the same way, and an
    estimator that solves eq. 2 over them (3LAST, 3+REL) cannot tell the Jacobian's other
    columns apart. With ``dither > 0``, whenever the estimator's move set is worse conditioned
    than ``dither_condition``, the action gets a perturbation of size ``dither`` (normalised
    units) along the direction the moves excite least: the right singular vector of the
    smallest singular value of the moves' joint steps divided by the limit, so orthogonal to
    the dominant directions. Its sign alternates from one perturbation to the next, so they do
    not drift the stage. Estimators without a move set (``solved_joint_steps``) are never
    dithered.
    """

    def __init__(
        self,
        estimator: Callable[[], JacobianEstimator],
        context,
        law: str | Callable[[], ControlLaw] = "predictive",
        gain: float = 1.0,
        exploration_fraction: float = 0.25,
        name: str = "",
        privileged: bool = False,
        dither: float = 0.0,
        dither_condition: float = 100.0,
    ):
        if isinstance(estimator, JacobianEstimator) or not callable(estimator):
            raise ValueError(
                f"estimator must be a zero-argument factory of fresh estimators (never a shared one), got {estimator!r}"
            )
        self.context = context if isinstance(context, AgentContext) else AgentContext(joint_step_limit=context)
        self.joint_step_limit = self.context.joint_step_limit
        self.estimator_factory = estimator
        self.law_factory = law_factory(law, gain, self.context)
        self.gain = float(gain)  # validated by the law (law_factory built one)
        self.exploration = Exploration(exploration_fraction)
        self.dither = check_number("dither", dither, 0.0, 1.0, high_open=True)
        self.dither_condition = check_number("dither_condition", dither_condition, 1.0, low_open=True)
        self.name = name or getattr(estimator, "__name__", type(estimator).__name__)
        self.privileged = bool(privileged) or bool(self.law_factory().privileged)
        self.reset()

    @property
    def n_joints(self) -> int:
        """Number of joints the agent commands."""
        return len(self.joint_step_limit)

    def make_estimator(self) -> JacobianEstimator:
        """A fresh estimator, as the agent builds for each batch (for tests and direct use)."""
        return self.estimator_factory()

    @property
    def estimator(self) -> JacobianEstimator | None:
        """The estimator of the batch (one object, one row per env; None before the first step)."""
        return self._estimator

    @property
    def law(self) -> ControlLaw | None:
        """The control law of the batch (one object, its state one row per env)."""
        return self._law

    @property
    def n_envs(self) -> int:
        """Envs of the last batch (0 before the first step)."""
        return 0 if self._estimator is None else self._estimator.n_envs

    @property
    def jacobian(self) -> np.ndarray | None:
        """The current estimate (m, n) of the first (or only) env (None before it has one)."""
        if self._estimator is None or not self._estimator.ready[0]:
            return None
        return self._estimator.J[0]

    def jacobian_estimates(self) -> list:
        """Per env of the last batch, the J (m x n, a copy) used for its last action.

        None for an env whose last action was exploratory (no estimate yet).
        """
        if self._last_jacobian is None:
            return [None] * self.n_envs
        return [None if np.isnan(jacobian[0, 0]) else jacobian.copy() for jacobian in self._last_jacobian]

    def move_conditions(self) -> list[float]:
        """Per env of the last batch, the condition number of the joint-step matrix its
        estimator solved its last estimate from (:attr:`JacobianEstimator.move_condition`).

        NaN for estimators without a move set (BROYDEN, RLS, KALMAN, FIXED, ORACLE) and before
        the first estimate.
        """
        if self._estimator is None:
            return []
        return [float(value) for value in self._estimator.move_condition]

    def reset(self) -> None:
        """Forget every env's estimate and history (the next batch starts afresh)."""
        self._estimator = self._law = None
        self._last_jacobian = None

    def _start_batch(self, n_envs: int) -> None:
        """A fresh estimator and law from the factories, for a batch of ``n_envs`` envs."""
        # Measured values of one batch of runs cannot drive another batch: a clear error up front.
        if self.context.n_envs not in (None, n_envs):
            raise ValueError(
                f"the agent's context holds measured values for {self.context.n_envs} env(s) but it drives a batch "
                f"of {n_envs}: build the context from the batch's seeds, AgentContext.from_env(env, seed=[...])"
            )
        # A privileged channel of one env cannot drive a batch: a clear error up front.
        if self.privileged and self.context.jacobian_source is not None:
            channel_rows(self.context.jacobian_source(), n_envs, name="jacobian_source")
        if self.privileged and self.context.reference_source is not None:
            channel_rows(self.context.reference_source(1), n_envs, name="reference_source")
        self._estimator = self.estimator_factory()
        self._estimator.resize(n_envs)
        self._law = self.law_factory()
        self._law.resize(n_envs)
        self._previous = None  # joints, features and desired of the last observation, (N, .) each
        self._has_previous = np.zeros(n_envs, bool)
        self._explored = None  # per env, the exploratory moves so far: joints, features before and after
        self._explored_count = np.zeros(n_envs, int)
        self._stalled_moves = np.zeros(n_envs, int)
        self._dither_sign = np.ones(n_envs)  # alternates, so that successive perturbations cancel out
        self._last_jacobian = None  # (N, m, n): the J behind each env's last action (NaN: exploring)
        # Steady state: every env had a previous observation and an estimate at the last step, and
        # so has both now unless an episode starts (an update that fails rolls back, so an estimate
        # is never lost). The step then skips the per-env checks. Only with the base class's
        # `ready`, which reads the rolled-back J.
        self._steady = False
        self._ready_persists = type(self._estimator).ready is JacobianEstimator.ready

    def _start_episodes(self, starts: np.ndarray) -> None:
        """The envs ``starts`` (mask) begin an episode: their rows of everything are forgotten."""
        self._steady = False
        self._estimator.forget(starts)
        self._law.forget(starts)
        self._has_previous = self._has_previous & ~starts
        self._explored_count = np.where(starts, 0, self._explored_count)
        self._stalled_moves = np.where(starts, 0, self._stalled_moves)
        self._dither_sign = np.where(starts, 1.0, self._dither_sign)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """See :meth:`Agent.predict`."""
        # Copies: the agent keeps the previous observation, which a caller may overwrite in place.
        features = np.array(observation["features"], dtype=float)
        joints = np.array(observation["joints"], dtype=float)
        desired = np.array(observation["desired"], dtype=float)
        batched = features.ndim == 2
        if not batched:
            features, joints, desired = features[None], joints[None], desired[None]
        n_envs = len(features)
        # Checked before anything changes: a refused call leaves the agent as it was.
        n_features = self.context.n_features
        if n_features is not None and features.shape[-1] != n_features:
            # Another rig's observations would run on this one's F and noise (or fail in numpy).
            raise ValueError(
                f"{self.name or 'the agent'} was built for observations of {n_features} features, "
                f"got {features.shape[-1]}"
            )
        starts = None if episode_start is None else episode_starts(episode_start, n_envs)
        if self._estimator is None or self._estimator.n_envs != n_envs:
            self._start_batch(n_envs)
        if starts is not None and any_true(starts):
            self._start_episodes(starts)
        previous_desired, ready = self._learn(joints, features, desired)
        actions = self._act(joints, features, desired, previous_desired, ready).astype(np.float32)
        return (actions if batched else actions[0]), state

    def _learn(self, joints, features, desired) -> tuple[np.ndarray, bool]:
        """Feed each env's last move to its estimator (or exploration).

        Returns the previous references, and True if every env had an estimate already (so
        still has one: an update that fails rolls back), False if that is not known.
        """
        estimator, has_previous = self._estimator, self._has_previous
        previous, self._previous = self._previous, (joints, features, desired)
        if self._steady:  # every env has a previous observation and an estimate: update them all
            previous_joints, previous_features, previous_desired = previous
            estimator.update(Move.between(previous_joints, previous_features, joints, features))
            return previous_desired, True
        if previous is None or not has_previous.all():
            # A first observation (of the batch, or of an episode) has no move to learn from.
            self._has_previous = np.ones(len(joints), bool)
            if not has_previous.any():
                return desired, False
        else:
            has_previous = None  # every env has a previous observation: no masks
        previous_joints, previous_features, previous_desired = previous
        move = Move.between(previous_joints, previous_features, joints, features)
        ready = estimator.ready
        updating = ready if has_previous is None else has_previous & ready
        if updating.all():
            estimator.update(move)  # rolls back an env's whole state itself if its result is not finite
        elif updating.any():
            rows = np.flatnonzero(updating)
            estimator.update(move.rows(rows), rows)
        all_ready = bool(ready.all())
        if not all_ready:
            exploring = ~ready if has_previous is None else has_previous & ~ready
            if exploring.any():
                self._explore(move, exploring)
        if has_previous is None:
            self._steady = all_ready and self._ready_persists
            return previous_desired, all_ready
        return np.where(has_previous[:, None], previous_desired, desired), all_ready

    def _act(self, joints, features, desired, previous_desired, all_ready: bool = False) -> np.ndarray:
        """Actions (N, n): the law's where an env has an estimate, the exploration's elsewhere.

        ``all_ready``: every env is known to have an estimate (else the estimator is asked).
        """
        estimator = self._estimator
        ready = None if all_ready else estimator.ready
        if all_ready or ready.all():
            jacobian = estimator.J.copy()
            self._last_jacobian = jacobian
            actions = self._normalised(self._law.joint_step(jacobian, features, joints, desired, previous_desired))
            return self._dithered(actions, None) if self.dither > 0.0 else actions
        actions = np.zeros((len(joints), self.n_joints))
        if ready.any():
            rows = np.flatnonzero(ready)
            jacobian = np.full(estimator.J.shape, np.nan)
            jacobian[rows] = estimator.J[rows]
            steps = self._law.joint_step(
                jacobian[rows], features[rows], joints[rows], desired[rows], previous_desired[rows], rows
            )
            actions[rows] = self._normalised(steps)
            if self.dither > 0.0:
                actions[rows] = self._dithered(actions[rows], rows)
            self._last_jacobian = jacobian
        else:
            self._last_jacobian = None
        exploring = ~ready
        actions[exploring] = self.exploration.actions(
            self._explored_count[exploring] % self.n_joints, self._stalled_moves[exploring] % 2 == 1, self.n_joints
        )
        return actions

    def _explore(self, move: Move, exploring: np.ndarray) -> None:
        """Collect the exploratory moves of the envs ``exploring`` (mask); start those with ``n`` independent ones."""
        n = self.n_joints
        if self._explored is None:
            m = move.feature_step.shape[1]
            self._explored = [np.zeros((len(exploring), n, width)) for width in (n, m, n, m)]
        moved = exploring & (np.linalg.norm(move.joint_step, axis=1) >= MIN_JOINT_STEP)
        rows = np.flatnonzero(moved)
        slots = self._explored_count[rows]
        values = (move.joints_before, move.features_before, move.joints_after, move.features_after)
        for store, value in zip(self._explored, values, strict=True):
            store[rows, slots] = value[rows]
        self._explored_count = self._explored_count + moved
        # A stage that did not move (a joint at its limit) is explored the other way.
        self._stalled_moves = np.where(moved, 0, self._stalled_moves + (exploring & ~moved))
        complete = np.flatnonzero(exploring & (self._explored_count == n))
        if complete.size == 0:
            return
        joints_before, features_before, joints_after, features_after = (store[complete] for store in self._explored)
        initial, independent = Exploration.initial_jacobians(
            joints_after - joints_before, features_after - features_before
        )
        started = complete[independent]
        if started.size:
            moves = [
                Move.between(
                    joints_before[independent, i],
                    features_before[independent, i],
                    joints_after[independent, i],
                    features_after[independent, i],
                )
                for i in range(n)
            ]
            self._estimator.initialize(initial[independent], moves, started)
        self._explored_count[complete[~independent]] = 0  # not independent: explore again

    def _dithered(self, actions: np.ndarray, envs) -> np.ndarray:
        """``actions`` (k, n) of the envs ``envs`` (None: all), perturbed where the move set is ill-conditioned."""
        moves = getattr(self._estimator, "solved_joint_steps", None)
        if moves is None:
            return actions
        rows = np.arange(len(actions)) if envs is None else envs
        dithering = self._estimator.move_condition[rows] > self.dither_condition
        if not dithering.any():
            return actions
        which = rows[dithering]
        direction = np.linalg.svd(moves[which] / self.joint_step_limit, full_matrices=True)[2][:, -1]
        sign = -self._dither_sign[which]
        self._dither_sign = self._dither_sign.copy()
        self._dither_sign[which] = sign
        dithered = actions[dithering] + (sign * self.dither)[:, None] * direction
        largest = np.abs(dithered).max(axis=1, keepdims=True)
        actions = actions.copy()
        actions[dithering] = np.where(largest > 1.0, dithered / np.maximum(largest, 1.0), dithered)
        return actions

    def normalise(self, joint_step) -> np.ndarray:
        """Actions for joint steps (k, n) (or one (n,)): divided by the limit, each scaled as a whole into [-1, 1].

        A step that is None or not finite (the law found J unusable) gives no move.
        """
        if joint_step is None:
            return np.zeros(self.n_joints)
        steps = np.asarray(joint_step, dtype=float)
        if steps.ndim == 1:
            return self._normalised(steps[None])[0]
        return self._normalised(steps)

    def _normalised(self, steps: np.ndarray) -> np.ndarray:
        """:meth:`normalise` of a batch of steps (k, n) (float arrays)."""
        actions = steps / self.joint_step_limit
        if not all_finite(actions):
            actions = np.where(np.isfinite(actions).all(axis=1)[:, None], actions, 0.0)
        magnitudes = np.abs(actions)
        if magnitudes.max() <= 1.0:  # the common case: every step within the limits as it is
            return actions
        largest = magnitudes.max(axis=1, keepdims=True)
        return np.where(largest > 1.0, actions / np.maximum(largest, 1.0), actions)
