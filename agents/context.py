"""What an agent may know about its rig: a small frozen record, built once from an env.

A classical controller of the real rig knows exactly this and nothing more (design.md, "What
an agent may know"):

- the stage's per-period joint step limit (a specification of the positioner),
- the number of image features it receives,
- the weakly calibrated fundamental matrix ``F`` and its held-out residual (px), from a
  calibration the user runs once (``env.unwrapped.calibrate``),
- the feature noise level (px), measured once at rest (``env.unwrapped.measure_noise``: a few
  still frames, the spread of every coordinate about its mean).

A batch of runs (a vector env, one seed per env) has one context whose measured values, the
calibration and the noise level, hold one value per env (a leading env axis): each env's is
the one its run's seed gives alone (:meth:`AgentContext.from_env` with a list of seeds, or
:meth:`AgentContext.stack` of the runs' contexts), and estimators take them per env.

Not the env's noise model, not the true Jacobian, not the true ``F``. Privileged agents and laws
(ORACLE, a law that previews the references) get, on request only, two channels bound to the
LIVE environment: ``jacobian_source()`` (the true Jacobian now) and ``reference_source(steps)``
(the taught features ``steps`` periods ahead). A copy of a bound method copies its object, so a
context is never copied: ``copy.copy`` and ``copy.deepcopy`` return the context itself (it is
immutable), and its channels keep reading the env the agent drives.

>>> import gymnasium as gym, vs_gym, agents
>>> env = gym.make("vs_gym/StereoTracking-v0", n_trajectories=1)
>>> context = AgentContext.from_env(env, seed=0)  # doctest: +SKIP
>>> agent = agents.make("KALMAN", context=context)  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agents.batch import per_env_value
from vs_gym.validation import check_integer, check_number, check_seed

__all__ = ["AgentContext", "channel_rows", "derived_seed"]

#: Index of the weak calibration's stream derived from a context's seed. It is 1, the stream
#: index the experiment harness of v0.1 used, so a run's ``F`` is the one it had then.
CALIBRATION_STREAM = 1
#: Index of the noise measurement's stream derived from a context's seed.
NOISE_MEASUREMENT_STREAM = 2
#: The fields measured on the rig, which differ from seed to seed, and the rank of one env's
#: value (a batch of runs holds one per env, with a leading env axis).
MEASURED_FIELDS = {"fundamental_matrix": 2, "calibration_residual_px": 0, "feature_noise_std": 0}


def derived_seed(seed: int, stream: int) -> int:
    """A seed for stream ``stream`` of ``seed``, independent of the other streams (``SeedSequence``)."""
    return int(np.random.SeedSequence([int(seed), int(stream)]).generate_state(1)[0])


def channel_rows(value, n_envs: int, envs=None, name: str = "channel") -> np.ndarray:
    """The rows ``envs`` (None: all) of what a privileged channel returned, as a batch.

    A channel of a single env returns one array (``(m, n)`` for ``jacobian_source``, ``(m,)``
    for ``reference_source``), which is a batch of one; a channel of a vector env returns one
    row per env. ``n_envs`` is the batch the agent drives: a mismatch is a ``ValueError``.
    """
    value = np.asarray(value, dtype=float)
    single_rank = 2 if name == "jacobian_source" else 1
    batch = value[None] if value.ndim == single_rank else value
    if len(batch) != n_envs:
        raise ValueError(
            f"{name} gives {len(batch)} env(s) but the agent drives a batch of {n_envs}: build the context from "
            f"the env (or vector env) the agent drives, AgentContext.from_env(env, privileged=True)"
        )
    return batch if envs is None else batch[envs]


def _sub_envs(env) -> list | None:
    """The single envs of a Gymnasium ``SyncVectorEnv`` (None for anything else)."""
    envs = getattr(env, "envs", None)
    return list(envs) if isinstance(envs, (list, tuple)) else None


def _batched_channel(env, name: str, rows: slice | None = None):
    """A privileged channel of ``env`` (a single env, a native vector env or a ``SyncVectorEnv``).

    A single env's ``env.unwrapped.NAME`` as is; for a ``SyncVectorEnv`` the rows of its envs'
    channels stacked (N, ...); for a native vector env its own method (which returns the
    batch). With ``rows``, a vector env's channel gives those rows only (the envs a context is
    for). None if the env has no such channel.
    """
    envs = _sub_envs(env)
    if envs is None:
        channel = getattr(env.unwrapped, name, None)
    else:
        methods = [getattr(sub.unwrapped, name, None) for sub in envs]
        if any(method is None for method in methods):
            return None

        def channel(*args, **kwargs):
            return np.stack([method(*args, **kwargs) for method in methods])

        channel.__self__ = env  # bound to the live vector env, as a method is
    if channel is None or rows is None:
        return channel

    def rows_of_channel(*args, **kwargs):
        return channel(*args, **kwargs)[rows]

    rows_of_channel.__self__ = env
    return rows_of_channel


def _observation_space(env):
    """One env's observation space (a vector env's ``single_observation_space``)."""
    space = getattr(env, "single_observation_space", None)
    return env.observation_space if space is None else space


def _finite_matrix(name: str, value) -> np.ndarray:
    matrix = np.array(value, dtype=float)
    if matrix.shape != (3, 3) or not np.isfinite(matrix).all():
        raise ValueError(f"{name} must be a finite 3 x 3 matrix, got {value!r}")
    return matrix


def _level_px(name: str, value) -> float:
    return check_number(name, value, low=0.0, unit="px")


def _read_only(array) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class AgentContext:
    """Everything a classical agent is told about its rig (frozen; never copied).

    Attributes
    ----------
    joint_step_limit : ndarray, shape (n,)
        Per-period joint step limit ``(mm, deg, deg)``; actions are joint steps divided by it.
    n_features : int or None
        Number of image features ``m`` (2 coordinates x 2 cameras x points), if known.
    fundamental_matrix : ndarray, shape (3, 3) or (N, 3, 3), or None
        The weakly calibrated ``F`` (``[x2; 1]^T F [x1; 1] = 0``), never the true one; None if
        no calibration was made. For a batch of runs, one per env (each run's calibration).
    calibration_residual_px : float, ndarray (N,) or None
        Held-out point-to-epipolar-line RMS distance of that calibration (px), or one per env.
    feature_noise_std : float, ndarray (N,) or None
        Feature noise level measured at rest (px, per coordinate): what the controller's
        measurements scatter by, detection error and added noise together. None if not
        measured; one per env for a batch of runs.
    jacobian_source : callable or None
        PRIVILEGED. ``jacobian_source()`` -> the true image Jacobian (m x n) at the current pose
        of the live env, or for a vector env the batch of them (N, m, n), one per env
        (:func:`channel_rows` reads either). None unless the context was built with
        ``privileged=True``.
    reference_source : callable or None
        PRIVILEGED. ``reference_source(steps)`` -> the taught features of the reference ``steps``
        periods ahead (m,), or (N, m) for a vector env. None unless asked for.
    """

    joint_step_limit: np.ndarray
    n_features: int | None = None
    fundamental_matrix: np.ndarray | None = None
    calibration_residual_px: float | None = None
    feature_noise_std: float | None = None
    jacobian_source: Callable[[], np.ndarray] | None = None
    reference_source: Callable[[int], np.ndarray] | None = None

    def __post_init__(self):
        limit = np.array(self.joint_step_limit, dtype=float)
        if limit.ndim != 1 or limit.size == 0 or not np.all(np.isfinite(limit)) or not np.all(limit > 0):
            raise ValueError(
                f"joint_step_limit must be a vector of finite positive limits (mm, deg), got {self.joint_step_limit!r}"
            )
        object.__setattr__(self, "joint_step_limit", _read_only(limit))
        if self.n_features is not None:
            object.__setattr__(self, "n_features", check_integer("n_features", self.n_features, low=1))
        if self.fundamental_matrix is not None:
            fundamental = per_env_value("fundamental_matrix", self.fundamental_matrix, _finite_matrix, item_ndim=2)
            object.__setattr__(self, "fundamental_matrix", _read_only(fundamental))
        for name in ("calibration_residual_px", "feature_noise_std"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, per_env_value(name, value, _level_px))
        counts = {len(value) for value in self._per_env_values().values()}
        if len(counts) > 1:
            raise ValueError(
                f"per-env context values must all be for the same number of envs, got {self._per_env_shapes()}"
            )
        for name in ("jacobian_source", "reference_source"):
            value = getattr(self, name)
            if value is not None and not callable(value):
                raise ValueError(f"{name} must be None or a callable, got {value!r}")

    # Immutable, and its privileged channels must stay bound to the live env: never copied.
    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    @property
    def n_joints(self) -> int:
        """Number of joints ``n``."""
        return len(self.joint_step_limit)

    @property
    def privileged(self) -> bool:
        """Whether the context carries a ground-truth channel."""
        return self.jacobian_source is not None or self.reference_source is not None

    @property
    def n_envs(self) -> int | None:
        """Envs the measured values are given for (a batch of runs), or None if they hold one value for any env."""
        values = self._per_env_values()
        return len(next(iter(values.values()))) if values else None

    def _per_env_values(self) -> dict:
        """The measured values given one per env (a rank above a single env's)."""
        return {
            name: getattr(self, name)
            for name, rank in MEASURED_FIELDS.items()
            if getattr(self, name) is not None and np.ndim(getattr(self, name)) > rank
        }

    def _per_env_shapes(self) -> dict:
        return {name: np.shape(value) for name, value in self._per_env_values().items()}

    @classmethod
    def stack(cls, contexts, jacobian_source=None, reference_source=None) -> AgentContext:
        """The context of a batch of runs from the contexts of its runs (one per env, in order).

        The measured values (``fundamental_matrix``, ``calibration_residual_px``,
        ``feature_noise_std``) get a leading env axis, each env's the one of its run; the rig's
        fields (``joint_step_limit``, ``n_features``) must be the same for every run. The
        privileged channels are not stacked (a run's context reads its own env): pass the
        batch's own, bound to the live vector env (``vector_env.true_jacobian``).

        Raises
        ------
        ValueError
            For no contexts, contexts of different rigs, a context with a privileged channel,
            or a measured value present in some contexts only.
        """
        contexts = list(contexts)
        if not contexts or not all(isinstance(context, AgentContext) for context in contexts):
            raise ValueError(f"contexts must be a non-empty list of AgentContext, got {contexts!r}")
        first = contexts[0]
        for context in contexts[1:]:
            if not np.array_equal(context.joint_step_limit, first.joint_step_limit) or (
                context.n_features != first.n_features
            ):
                raise ValueError("contexts of a batch must be of the same rig (joint_step_limit and n_features)")
        if any(context.privileged for context in contexts):
            raise ValueError(
                "contexts to stack must not carry privileged channels (each is bound to its own env): "
                "pass the batch's jacobian_source and reference_source"
            )
        values = {}
        for name in MEASURED_FIELDS:
            given = [getattr(context, name) for context in contexts]
            if all(value is None for value in given):
                continue
            if any(value is None for value in given) or any(context.n_envs is not None for context in contexts):
                raise ValueError(f"{name} must be one value in every context to stack, got {given!r}")
            values[name] = np.array(given, dtype=float)
        return cls(
            joint_step_limit=first.joint_step_limit,
            n_features=first.n_features,
            jacobian_source=jacobian_source,
            reference_source=reference_source,
            **values,
        )

    @classmethod
    def from_env(
        cls,
        env,
        seed: int = 0,
        privileged: bool = False,
        calibration_poses: int = 30,
        noise_frames: int = 10,
        envs: slice | None = None,
    ) -> AgentContext:
        """What a user of this rig would know about it, measured as they would measure it.

        Parameters
        ----------
        env : gymnasium.Env or gymnasium.vector.VectorEnv
            A vs-gym servoing env (wrapped or not), or a vector env of them (the native one of
            ``gym.make_vec`` or a ``SyncVectorEnv``): the measurements are then made on its
            first env (every env of a vector env is the same rig), or with a sequence of seeds
            on each env with its seed (its own added noise), and the privileged channels
            return one row per env.
        seed : int or sequence of int
            Seed (>= 0) of the measurements: the weak calibration
            (``env.unwrapped.calibrate(seed=...)``) and the noise measurement at rest
            (``env.unwrapped.measure_noise(seed=...)``) each draw from their own stream derived
            from it (:func:`derived_seed`), so they neither touch the episode's streams nor
            depend on each other. A sequence, one seed per env of a batch of runs (as many as
            a vector env's envs), gives the measured values per env (:meth:`stack` of the
            contexts of the single runs).
        privileged : bool
            Bind the ground-truth channels to the live env: ``jacobian_source`` is
            ``env.unwrapped.true_jacobian`` and ``reference_source`` is
            ``env.unwrapped.future_desired`` (when the env has it). Only for privileged agents
            and laws (ORACLE, ``feedforward``). Default False: they are not even looked up.
        calibration_poses : int
            Stage poses of the weak calibration (>= 8). Default 30.
        noise_frames : int
            Still frames of the noise measurement (>= 2). Default 10.
        envs : slice, optional
            With a vector env and a sequence of seeds: the envs the seeds are for (one seed
            each), when the context's agent drives only those (several agents sharing one vector
            env); its privileged channels then give their rows only. Default: every env.

        Notes
        -----
        The env's noise model, true Jacobian and true ``F`` are never read here; the
        measurements are the env's own methods, which play the user's calibration session.
        """
        calibration_poses = check_integer("calibration_poses", calibration_poses, low=8)
        noise_frames = check_integer("noise_frames", noise_frames, low=2)
        if not isinstance(privileged, (bool, np.bool_)):
            raise ValueError(f"privileged must be True or False, got {privileged!r}")
        channels = {}
        if privileged:
            channels = {
                "jacobian_source": _batched_channel(env, "true_jacobian", envs),
                "reference_source": _batched_channel(env, "future_desired", envs),
            }
        if np.ndim(seed) == 1:
            seeds = [check_seed("seed", value, allow_none=False) for value in seed]
            if not seeds:
                raise ValueError("seed must be an integer >= 0 or a non-empty sequence of them, got []")
            sub_envs = _sub_envs(env)
            n_envs = len(sub_envs) if sub_envs is not None else getattr(env, "num_envs", None)
            if envs is not None and (n_envs is None or not isinstance(envs, slice)):
                raise ValueError(f"envs must be a slice of a vector env's envs or None, got {envs!r}")
            indices = range(len(seeds) if n_envs is None else n_envs)
            if envs is not None:
                indices = indices[envs]
            if len(seeds) != len(indices):
                what = f"the vector env ({n_envs})" if envs is None else f"the envs {envs} ({len(indices)})"
                raise ValueError(f"seed must hold one seed per env of {what}, got {len(seeds)}")
            # Env i's values measured on env i: with its own added noise when the envs' differ.
            singles = [
                cls._measured(env, value, calibration_poses, noise_frames, index)
                for index, value in zip(indices, seeds, strict=True)
            ]
            return cls.stack(singles, **channels)
        if envs is not None:
            raise ValueError("envs goes with a sequence of seeds, one per env of the slice")
        seed = check_seed("seed", seed, allow_none=False)
        return cls._measured(env, seed, calibration_poses, noise_frames, **channels)

    @classmethod
    def _measured(
        cls, env, seed: int, calibration_poses: int, noise_frames: int, index: int = 0, **channels
    ) -> AgentContext:
        """The context of env ``index`` of ``env`` (a single env: itself) measured with ``seed``, with ``channels``."""
        envs = _sub_envs(env)
        if envs is not None:
            unwrapped, which = envs[index].unwrapped, {}
        else:
            unwrapped = env.unwrapped
            # A native vector env measures env index with its added noise (index 0: as a single env's call).
            which = {"index": index} if index and getattr(env, "num_envs", None) is not None else {}
        calibration = unwrapped.calibrate(
            n_poses=calibration_poses, seed=derived_seed(seed, CALIBRATION_STREAM), **which
        )
        noise_std = unwrapped.measure_noise(
            n_frames=noise_frames, seed=derived_seed(seed, NOISE_MEASUREMENT_STREAM), **which
        )
        return cls(
            joint_step_limit=unwrapped.joint_step_limit,
            n_features=int(_observation_space(env)["features"].shape[-1]),
            fundamental_matrix=calibration.fundamental_matrix,
            calibration_residual_px=float(calibration.rms_distance_px),
            feature_noise_std=float(noise_std),
            **channels,
        )
