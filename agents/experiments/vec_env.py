"""The native vector env as a Stable-Baselines3 ``VecEnv``: many envs for on-policy RL at array speed.

:class:`ServoingVecEnv` steps one native vector env (``gym.make_vec(env_id, num_envs=k)``,
:mod:`vs_gym.envs.vector`) per noise level and presents them as one SB3 ``VecEnv`` of the
flat observation and the rewards of :class:`vs_gym.wrappers.ServoingObservation`, so that
``vs-gym train`` can hand it to PPO in place of a ``DummyVecEnv`` of wrapped single envs.
:func:`make_servoing_vec_env` builds it as ``vs-gym train`` builds its ``DummyVecEnv``: env
``i`` has noise level ``noise[i % len(noise)]`` and, after ``seed(s)``, seed ``s + i``; then
the two give the same observations, rewards, dones and infos, step for step (a test checks it
to the bit, across episode ends).
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from vs_gym.envs.vector import check_actions
from vs_gym.validation import check_integer, check_number
from vs_gym.wrappers import DEFAULT_EXIT_PENALTY_STEPS, DEFAULT_FEATURE_SCALE, ServoingObservation, servoing_observation


class ServoingVecEnv(VecEnv):
    """SB3 ``VecEnv`` over native vector envs, with :class:`~vs_gym.wrappers.ServoingObservation`'s view.

    Env ``i`` of the adapter is row ``i // L`` of ``vector_envs[i % L]`` (``L`` native vector
    envs, interleaved, so that noise levels cycle over the envs as in ``vs-gym train``).

    Observation, reward and episode end are :class:`~vs_gym.wrappers.ServoingObservation`'s,
    computed over the batch: the flat observation by the same
    :func:`~vs_gym.wrappers.servoing_observation`; a lost dot costs ``1 +
    exit_penalty_steps`` times the step's reward and stays terminal; a goal reached
    (``is_success``) stays terminal; the tracking task's end (references run out) is reported
    as a truncation. SB3's conventions: rewards float32, ``dones = terminated or truncated``,
    an env whose episode ended is reset in the same step (the native env's next-step autoreset
    is pre-empted by a masked reset) and its info carries ``terminal_observation`` and
    ``TimeLimit.truncated``; ``reset()`` returns only the observations; seeds passed with
    :meth:`seed` apply at the next :meth:`reset` (``s + i`` for env ``i``), and without them
    each env continues its own random stream (fresh entropy the first time), as the envs of
    SB3's ``DummyVecEnv`` do.

    Parameters
    ----------
    vector_envs : list of vs_gym.envs.vector.StereoServoVectorEnv
        One or more native vector envs of the same task and features; ``vector_envs[g]`` must
        hold ``len(range(g, num_envs, L))`` envs.
    feature_scale, exit_penalty_steps : float
        As for :class:`~vs_gym.wrappers.ServoingObservation` (px, > 0; >= 0).

    Attributes
    ----------
    observation_options : dict
        The keyword arguments of :func:`~vs_gym.wrappers.servoing_observation` (as the
        wrapper's, saved with a trained model).
    """

    def __init__(
        self,
        vector_envs: list,
        feature_scale: float = DEFAULT_FEATURE_SCALE,
        exit_penalty_steps: float = DEFAULT_EXIT_PENALTY_STEPS,
    ):
        if not vector_envs:
            raise ValueError("vector_envs must hold at least one native vector env, got none")
        self.vector_envs = list(vector_envs)
        groups = len(self.vector_envs)
        num_envs = sum(envs.num_envs for envs in self.vector_envs)
        #: The adapter's env indices held by each native vector env, in its row order.
        self._rows = [np.arange(group, num_envs, groups) for group in range(groups)]
        for group, envs in enumerate(self.vector_envs):
            if envs.num_envs != len(self._rows[group]):
                raise ValueError(
                    f"vector_envs[{group}] must hold {len(self._rows[group])} envs (env i of the adapter is row "
                    f"i // {groups} of vector_envs[i % {groups}]), got {envs.num_envs}"
                )
        # The single-env view (its spaces and observation options) comes from the wrapper itself.
        view = ServoingObservation(self.vector_envs[0].env, feature_scale, exit_penalty_steps)
        self.observation_options = view.observation_options
        self.exit_penalty_steps = view.exit_penalty_steps
        self.render_mode = self.vector_envs[0].render_mode
        self._m = self.vector_envs[0].rig.n_features
        super().__init__(num_envs, view.observation_space, self.vector_envs[0].single_action_space)
        self._previous_desired = np.zeros((num_envs, self._m))
        self._actions = None

    # --- SB3 VecEnv API -----------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        """Reset every env (with the seeds of :meth:`seed`, once); the flat observations ``(num_envs, 2 m + 3)``."""
        raw = {
            "features": np.zeros((self.num_envs, self._m)),
            "desired": np.zeros((self.num_envs, self._m)),
            "joints": np.zeros((self.num_envs, 3)),
        }
        infos = self._empty_infos()
        for envs, rows in zip(self.vector_envs, self._rows, strict=True):
            observation, info = envs.reset(seed=[self._seeds[row] for row in rows.tolist()])
            for key in raw:
                raw[key][rows] = observation[key]
            self._fill_infos(infos, rows, info, np.ones(len(rows), dtype=bool))
        self.reset_infos = infos
        self._reset_seeds()
        self._reset_options()
        self._previous_desired = raw["desired"]
        return self._flat(raw)

    def step_async(self, actions: np.ndarray) -> None:
        """Take the actions ``(num_envs, 3)`` of the next step.

        Raises
        ------
        ValueError
            If they are not of that shape or not finite (checked here, before any native vector
            env steps, so that a bad row leaves every env as it was).
        """
        self._actions = check_actions(actions, self.num_envs)

    def step_wait(self):
        n = self.num_envs
        raw = {"features": np.zeros((n, self._m)), "desired": np.zeros((n, self._m)), "joints": np.zeros((n, 3))}
        reward = np.zeros(n)
        terminated, truncated = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        lost, success = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        infos = self._empty_infos()
        for envs, rows in zip(self.vector_envs, self._rows, strict=True):
            observation, group_reward, group_terminated, group_truncated, info = envs.step(self._actions[rows])
            for key in raw:
                raw[key][rows] = observation[key]
            reward[rows], terminated[rows], truncated[rows] = group_reward, group_terminated, group_truncated
            if "termination_reason" in info:
                lost[rows] = info["_termination_reason"]
            if "is_success" in info:
                success[rows] = info["is_success"].astype(bool) & info["_is_success"]
            self._fill_infos(infos, rows, info, np.ones(len(rows), dtype=bool))
        # ServoingObservation's episode end: a lost dot is terminal and penalised, a goal is
        # terminal, any other termination (the references ran out) is a time limit.
        penalised = terminated & lost
        reward[penalised] *= 1.0 + self.exit_penalty_steps
        time_limit = terminated & ~lost & ~success
        terminated, truncated = terminated & ~time_limit, truncated | time_limit
        dones = terminated | truncated
        flat = self._flat(raw)
        for index in range(n):
            infos[index]["TimeLimit.truncated"] = bool(truncated[index] and not terminated[index])
        if dones.any():
            for index in np.flatnonzero(dones).tolist():
                infos[index]["terminal_observation"] = flat[index].copy()
            reset_infos = self._empty_infos()
            for envs, rows in zip(self.vector_envs, self._rows, strict=True):
                mask = dones[rows]
                if not mask.any():
                    continue
                observation, info = envs.reset(options={"reset_mask": mask})
                ended = rows[mask]
                for key in raw:
                    raw[key][ended] = observation[key][mask]
                self._fill_infos(reset_infos, rows, info, mask)
            for index in np.flatnonzero(dones).tolist():
                self.reset_infos[index] = reset_infos[index]
            # A reset shows no reference change yet, as the wrapper's reset does.
            desired = raw["desired"][dones]
            flat[dones] = servoing_observation(
                raw["features"][dones], desired, desired, raw["joints"][dones], **self.observation_options
            )
        self._previous_desired = raw["desired"]
        return flat, reward.astype(np.float32), dones, infos

    def close(self) -> None:
        for envs in self.vector_envs:
            envs.close()

    def get_images(self) -> list:
        """The first env's views (the native env renders its first env); None for the others."""
        return [self.vector_envs[0].render()] + [None] * (self.num_envs - 1)

    def get_attr(self, attr_name: str, indices=None) -> list:
        """An attribute of the adapter's view (``observation_options``, ...), else of each env's native vector env."""
        indices = self._get_indices(indices)
        if hasattr(self, attr_name) and attr_name not in ("num_envs", "render_mode"):
            return [getattr(self, attr_name) for _ in indices]
        return [getattr(self.vector_envs[index % len(self.vector_envs)], attr_name) for index in indices]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        raise NotImplementedError("ServoingVecEnv envs share native vector envs: set_attr per env is not supported")

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        raise NotImplementedError("ServoingVecEnv envs share native vector envs: env_method per env is not supported")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    # --- internals ----------------------------------------------------------------------------
    def _flat(self, raw: dict) -> np.ndarray:
        return servoing_observation(
            raw["features"], raw["desired"], self._previous_desired, raw["joints"], **self.observation_options
        )

    def _empty_infos(self) -> list[dict]:
        return [{} for _ in range(self.num_envs)]

    @staticmethod
    def _fill_infos(infos: list[dict], rows: np.ndarray, info: dict, rows_mask: np.ndarray) -> None:
        """Copy a native vector info (dict of arrays with ``_key`` masks) into the per-env dicts ``infos``."""
        for key, values in info.items():
            if key.startswith("_"):
                continue
            present = info[f"_{key}"] & rows_mask
            for row in np.flatnonzero(present).tolist():
                infos[rows[row]][key] = values[row]


def make_servoing_vec_env(
    env_id: str,
    n_envs: int,
    noise=(0.0,),
    feature_scale: float = DEFAULT_FEATURE_SCALE,
    exit_penalty_steps: float = DEFAULT_EXIT_PENALTY_STEPS,
    **env_options,
) -> ServoingVecEnv:
    """``n_envs`` envs of ``env_id`` as one :class:`ServoingVecEnv`, env ``i`` with noise ``noise[i % len(noise)]``.

    One native vector env per noise level (the native env has one noise model for all its
    envs), interleaved: the layout of ``vs-gym train``'s ``DummyVecEnv``.

    Parameters
    ----------
    env_id : str
        A vs-gym id (``vs_gym/StereoTracking-v0``, ``vs_gym/StereoPositioning-v0``).
    n_envs : int
        Number of envs (>= 1, and >= ``len(noise)``).
    noise : sequence of float or str, or one of them
        Noise per env, cycled: a Gaussian std (px) or any spec of :func:`vs_gym.noise.make_noise`
        (one given alone is every env's).
    feature_scale, exit_penalty_steps : float
        As for :class:`~vs_gym.wrappers.ServoingObservation`.
    **env_options
        Keywords of the env (``n_points``, ``n_trajectories``, ...).
    """
    import gymnasium as gym

    import vs_gym  # noqa: F401  (registers the environments)

    # One level given alone (a std, or a spec, which list() would split into its characters).
    noise = [noise] if isinstance(noise, (str, int, float)) else list(noise)
    if not noise:
        raise ValueError("noise must list at least one noise level, got none")
    n_envs = check_integer("n_envs", n_envs, low=len(noise))
    check_number("feature_scale", feature_scale, low=0, low_open=True, unit="px")
    vector_envs = []
    for group, level in enumerate(noise):
        options = {"noise_model" if isinstance(level, str) else "noise_std": level, **env_options}
        vector_envs.append(gym.make_vec(env_id, num_envs=len(range(group, n_envs, len(noise))), **options))
    return ServoingVecEnv(vector_envs, feature_scale, exit_penalty_steps)
