"""The residual task: a classical controller runs inside the env, the learner corrects its step.

:class:`ResidualTask` is :class:`vs_gym.wrappers.ServoingObservation` (same rewards, same
episode end, same flat observation) with a base agent inside: at every step the base sees the
raw observation and proposes its step; the learner sees
:func:`agents.residual.residual_observation` (the flat observation, the base's step, its
Jacobian estimate) and its action ``r`` in [-1, 1] is applied as
``clip(base_action + scale * r, -1, 1)``, exactly what :class:`agents.residual.ResidualAgent`
does at scoring time. It lives in the experiment layer because it joins an env and an agent.

The base's exploration (its first moves, before it has an estimate) is played inside
``reset``: the learner's first observation is the first step where its residual acts. Those
few steps' rewards are not the learner's (they are left out of its return).

The learner's reward is the env's (minus the mean centroid error, px, per step; exit penalty as
in :class:`~vs_gym.wrappers.ServoingObservation`) minus, with ``penalty > 0``
(``vs-gym train --residual-penalty``), ``penalty * mean(r ** 2)`` per step, ``r`` the learner's
action in [-1, 1] (a full-size residual on every joint costs ``penalty`` px per step): "no
correction" is then the default a residual must earn its way out of. Only the learner's reward
changes; the episode, its end and the scores (Index 2, Index 0) do not.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from agents.base import ServoAgent
from agents.residual import DEFAULT_RESIDUAL_SCALE, residual_observation
from vs_gym.validation import check_number
from vs_gym.wrappers import DEFAULT_EXIT_PENALTY_STEPS, DEFAULT_FEATURE_SCALE, ServoingObservation

#: Default penalty on the residual's size in the learner's reward (px per step; 0: none).
DEFAULT_RESIDUAL_PENALTY = 0.0

#: Resets a reset may take when the base's exploration ends the episode (a dot lost while exploring).
MAX_EXPLORATION_RESETS = 10


class ResidualTask(ServoingObservation):
    """The env as a residual learner sees it (see the module docstring).

    Parameters
    ----------
    env : gymnasium.Env
        A vs-gym servoing environment (raw dict observations).
    base : ServoAgent
        The classical agent that runs inside (built for this env's rig; not privileged).
    scale : float
        Size of the residual, a fraction of the joint step limit (> 0).
    feature_scale, exit_penalty_steps : float
        As in :class:`vs_gym.wrappers.ServoingObservation`.
    penalty : float
        Penalty on the residual's size (px per step for a full-size residual on every joint,
        >= 0): the reward is the env's minus ``penalty * mean(r ** 2)``. Default 0 (none).

    Attributes
    ----------
    base_action : ndarray, shape (n,)
        The base's proposed step for the current observation.
    """

    def __init__(
        self,
        env,
        base: ServoAgent,
        scale: float = DEFAULT_RESIDUAL_SCALE,
        feature_scale: float = DEFAULT_FEATURE_SCALE,
        exit_penalty_steps: float = DEFAULT_EXIT_PENALTY_STEPS,
        penalty: float = DEFAULT_RESIDUAL_PENALTY,
    ):
        super().__init__(env, feature_scale, exit_penalty_steps)
        if not isinstance(base, ServoAgent) or base.privileged:
            raise ValueError(f"base must be a non-privileged classical agent, got {base!r}")
        self.base = base
        self.scale = check_number("scale", scale, low=0, low_open=True)
        self.penalty = check_number("penalty", penalty, low=0, unit="px per step")
        n_joints = len(base.joint_step_limit)
        n_features = env.unwrapped.rig.n_features
        bound = np.concatenate(
            [self.observation_space.high, np.ones(n_joints), np.full(n_features * n_joints, np.inf)]
        ).astype(np.float32)
        self.observation_space = spaces.Box(-bound, bound, dtype=np.float32)
        self.base_action = np.zeros(n_joints, dtype=np.float32)
        self._jacobian = None
        self._episode_start = True

    def reset(self, *, seed=None, options=None):
        for _ in range(MAX_EXPLORATION_RESETS):
            self._episode_start = True
            observation, info = super().reset(seed=seed, options=options)
            seed = None  # a retry continues the env's stream
            ended = False
            while self._jacobian is None and not ended:
                observation, _, terminated, truncated, info = ServoingObservation.step(self, self.base_action)
                ended = terminated or truncated
            if not ended:
                return observation, info
        raise RuntimeError(
            f"the base {self.base.name!r} lost the target while exploring {MAX_EXPLORATION_RESETS} times"
        )

    def step(self, action):
        if self._jacobian is None:  # the base explores (never after reset): its own move
            return super().step(self.base_action)
        residual = np.clip(np.asarray(action, dtype=np.float32).reshape(-1), -1.0, 1.0)
        combined = np.clip(self.base_action + np.float32(self.scale) * residual, -1.0, 1.0).astype(np.float32)
        observation, reward, terminated, truncated, info = super().step(combined)
        if self.penalty:
            reward = float(reward) - self.penalty * float(np.mean(np.square(residual, dtype=np.float64)))
        return observation, reward, terminated, truncated, info

    def _transform(self, observation) -> np.ndarray:
        flat = super()._transform(observation)
        actions, _ = self.base.predict(observation, episode_start=np.array([self._episode_start]))
        self._episode_start = False
        self.base_action = np.asarray(actions, dtype=np.float32).reshape(-1)
        self._jacobian = self.base.jacobian_estimates()[0]
        return residual_observation(
            flat[None], self.base_action[None], [self._jacobian], self.base.joint_step_limit,
            self.observation_options["feature_scale"],
        )[0]  # fmt: skip
