"""``vs-gym train``: train a Stable-Baselines3 policy on the stereo tracking task.

Read top to bottom: :class:`TrainConfig` holds the run's settings, the algorithm's
hyperparameters come from ``hyperparams/<algo>.yml`` (rl-zoo3's layout, keyed by env id, with
the reasons in comments), :func:`make_vec_env` wraps the environment as RL needs it
(:class:`vs_gym.wrappers.ServoingObservation`, then SB3's ``Monitor`` and ``VecNormalize``),
and :func:`train` trains with an ``EvalCallback`` on a separately seeded environment and saves
the model, the normalisation statistics and the full configuration in one directory, which
:meth:`agents.sb3_agent.SB3Agent.load` reads back as an agent.

Every setting is checked before anything is built (:func:`check_config`, with
:mod:`vs_gym.validation`), the output directory included: a run never fails after training.
Ctrl-C (SIGINT) stops training at the next environment step and saves the run as it is,
marked ``interrupted: true`` in its configuration; a second Ctrl-C stops at once, unsaved.

Example::

    vs-gym train --algo sac --timesteps 200000 --noise 0,0.5 --out /tmp/sac_run
"""

from __future__ import annotations

import argparse
import copy
import inspect
import math
import os
import signal
import sys
import threading
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

from agents.residual import DEFAULT_RESIDUAL_SCALE, base_spec_options
from agents.sb3_agent import ALGORITHMS, CONFIG_FILE, MODEL_FILE, NORMALIZER_FILE, algorithm_class
from vs_gym.target import DotTarget
from vs_gym.validation import check_choice, check_integer, check_number, check_seed, split_list
from vs_gym.wrappers import DEFAULT_EXIT_PENALTY_STEPS, DEFAULT_FEATURE_SCALE, ServoingObservation

#: Algorithms that learn from on-policy rollouts: they train on native vector envs (:func:`uses_native_vec_env`).
ON_POLICY_ALGORITHMS = ("ppo",)

#: Seconds between two samples of the load average while training (``training.load_average``).
LOAD_SAMPLE_INTERVAL_S = 30.0

#: Where the per-algorithm hyperparameter files live.
HYPERPARAMS_DIR = Path(__file__).parent / "hyperparams"

#: Keys of a hyperparameter entry that configure the run, not the algorithm's constructor.
#: ``env_wrapper`` is there for rl-zoo3, which applies it; ``vs-gym train`` always applies
#: :class:`vs_gym.wrappers.ServoingObservation` (with ``--feature-scale``, ``--exit-penalty-steps``).
RUN_KEYS = ("n_timesteps", "n_envs", "normalize", "policy", "policy_kwargs", "noise_type", "noise_std", "env_wrapper")

#: The one wrapper a hyperparameter file may name (rl-zoo3's ``env_wrapper`` entry).
ENV_WRAPPER = "vs_gym.wrappers.ServoingObservation"

#: The ``vs-gym train`` option of each :class:`TrainConfig` field, for error messages.
OPTION_NAMES = {
    "algo": "--algo",
    "env_id": "--env-id",
    "timesteps": "--timesteps",
    "n_envs": "--n-envs",
    "n_points": "--points",
    "noise": "--noise",
    "n_trajectories": "--trajectories",
    "points_per_trajectory": "--points-per-trajectory",
    "feature_scale": "--feature-scale",
    "exit_penalty_steps": "--exit-penalty-steps",
    "seed": "--seed",
    "eval_seed": "--eval-seed",
    "eval_freq": "--eval-freq",
    "eval_episodes": "--eval-episodes",
    "eval_trajectories": "--eval-trajectories",
    "time_limit_minutes": "--time-limit",
    "torch_threads": "--torch-threads",
    "residual_on": "--residual-on",
    "residual_scale": "--residual-scale",
    "residual_penalty": "--residual-penalty",
    "out": "--out",
    "hyperparams": "--hyperparams",
}


class TrainingInterrupted(KeyboardInterrupt):
    """Training stopped by Ctrl-C (SIGINT); the run was saved, marked ``interrupted: true``.

    Attributes
    ----------
    path : Path
        The run directory.
    timesteps : int
        Environment steps trained before the stop.
    """

    def __init__(self, path: Path, timesteps: int):
        super().__init__(f"training interrupted after {timesteps} env steps; the run is saved in {path}")
        self.path, self.timesteps = path, timesteps


@dataclass
class TrainConfig:
    """Everything a training run depends on; saved with the model as ``config.yaml``.

    Attributes
    ----------
    algo : str
        One of ``sac``, ``td3``, ``ppo``.
    env_id : str
        Gymnasium id; a key of the hyperparameter file.
    timesteps : int or None
        Environment steps to train for; None takes the file's ``n_timesteps``.
    n_envs : int or None
        Parallel training envs (>= 1); None takes the file's ``n_envs``. On-policy algorithms
        (PPO) step them as native vector envs (:mod:`agents.experiments.vec_env`), off-policy
        ones as SB3's ``DummyVecEnv`` of single envs: the same observations and rewards.
    n_points, n_trajectories, points_per_trajectory : int
        Environment options. Training episodes are short (5 trajectories) so that the policy
        sees many start poses; the reference speed (``points_per_trajectory``) must be that
        of the test setting (30).
    noise : tuple of float
        ``noise_std`` (px) per environment: environment ``i`` uses ``noise[i % len(noise)]``,
        so one policy learns from noise-free and noisy episodes alike. Needs
        ``n_envs >= len(noise)``.
    feature_scale, exit_penalty_steps : float
        Options of :class:`vs_gym.wrappers.ServoingObservation`.
    seed : int
        Seed of the model and the training environments.
    eval_seed : int or None
        Seed of the evaluation environments; None means ``seed + 1000``.
    eval_freq : int
        Environment steps between evaluations (0: none).
    eval_episodes : int
        Evaluation episodes per noise level.
    eval_trajectories : int
        Trajectories per evaluation episode.
    time_limit_minutes : float or None
        Stop training after this wall-clock time (min), whatever ``timesteps`` says.
    torch_threads : int
        Torch CPU threads, set for the whole process (default 1: with these small networks a
        second thread gains little and takes a core).
    residual_on : str or None
        A classical agent spec (``"RLS"``, ``"KALMAN"``, ``"FUNDMAT(start='previous')"``, with
        any law: ``"RLS(law='proportional')"``): train a residual policy on top of it
        (:class:`agents.experiments.residual_task.ResidualTask`; the saved run rebuilds as
        :class:`agents.residual.ResidualAgent`). Each env's base gets the context a user of
        that rig would have, ``AgentContext.from_env(env, seed=env seed)``. None: a plain policy.
    residual_scale : float
        Size of the residual, a fraction of the joint step limit (> 0); residual runs only.
    residual_penalty : float
        Penalty on the residual's size in the learner's reward, px per step for a full-size
        residual on every joint (>= 0; residual runs only; default 0, none): the reward is the
        env's (minus the mean centroid error, px, per step) minus ``residual_penalty *
        mean(r ** 2)``, ``r`` the learner's action in [-1, 1]
        (:class:`agents.experiments.residual_task.ResidualTask`). Scores do not change.
    out : str
        Run directory.
    hyperparams : dict
        Overrides of the file's entries (same keys).
    """

    algo: str = "sac"
    env_id: str = "vs_gym/StereoTracking-v0"
    timesteps: int | None = None
    n_envs: int | None = None
    n_points: int = 5
    noise: tuple[float, ...] = (0.0, 0.5)
    n_trajectories: int = 5
    points_per_trajectory: int = 30
    feature_scale: float = DEFAULT_FEATURE_SCALE
    exit_penalty_steps: float = DEFAULT_EXIT_PENALTY_STEPS
    seed: int = 0
    eval_seed: int | None = None
    eval_freq: int = 20_000
    eval_episodes: int = 1
    eval_trajectories: int = 10
    time_limit_minutes: float | None = None
    torch_threads: int = 1
    residual_on: str | None = None
    residual_scale: float = DEFAULT_RESIDUAL_SCALE
    residual_penalty: float = 0.0
    out: str = "rl_runs/run"
    hyperparams: dict = field(default_factory=dict)


def load_hyperparams(algo: str, env_id: str, overrides: dict | None = None) -> dict:
    """The hyperparameters of ``algo`` for ``env_id`` from ``hyperparams/<algo>.yml``, updated by ``overrides``."""
    import yaml

    check_choice("algo", algo, ALGORITHMS)
    table = yaml.safe_load((HYPERPARAMS_DIR / f"{algo}.yml").read_text())
    check_choice(f"env_id (for {algo})", env_id, sorted(table))
    hyperparams = copy.deepcopy(table[env_id])
    hyperparams.update(overrides or {})
    return hyperparams


def hyperparameter_keys(algo: str) -> list[str]:
    """The keys a hyperparameter entry of ``algo`` may hold: :data:`RUN_KEYS` and the algorithm's options."""
    reserved = {"self", "policy", "env", "seed", "device", "_init_setup_model"}
    parameters = inspect.signature(algorithm_class(algo).__init__).parameters
    return sorted(set(RUN_KEYS) | (set(parameters) - reserved))


def check_output_directory(out, name: str = "out") -> Path:
    """``out`` as a Path if a run can be written there: a new or empty directory, else ValueError.

    Checked before training, so that a run is never lost at its save: an existing file, a
    directory that already holds files (a previous run), or a place that cannot be created
    (an ancestor that is a file, no write permission) are refused with the reason.
    """
    if not isinstance(out, (str, os.PathLike)) or not str(out).strip():
        raise ValueError(f"{name} must be a directory path, got {out!r}")
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{name} must be a new or empty directory, got {str(out)!r}: it is a file")
    if path.is_dir():
        entries = sorted(entry.name for entry in path.iterdir())
        if entries:
            shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
            raise ValueError(
                f"{name} must be a new or empty directory, got {str(out)!r}: it holds {shown} "
                "(a previous run? choose another directory or remove it)"
            )
        existing = path
    else:
        existing = path.absolute().parent
        while not existing.exists():
            existing = existing.parent
        if not existing.is_dir():
            raise ValueError(f"{name} cannot be created, got {str(out)!r}: {str(existing)!r} is a file")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{name} cannot be written, got {str(out)!r}: no write permission in {str(existing)!r}")
    return path


def planned_timesteps(algo: str, timesteps: int, hyperparams: dict) -> int:
    """The environment steps SB3 will actually run for ``timesteps`` asked.

    SB3 checks the budget only between collection rounds: PPO collects whole rollouts of
    ``n_steps`` steps in each of ``n_envs`` envs, SAC and TD3 ``train_freq`` vector steps of
    ``n_envs`` transitions each, so the count is rounded up to a whole number of rounds (for a
    ``train_freq`` counted in episodes, to a whole number of vector steps: a lower bound).
    """
    n_envs = int(hyperparams.get("n_envs", 1))
    if algo == "ppo":
        round_size = int(hyperparams.get("n_steps", 2048)) * n_envs
    else:
        train_freq = hyperparams.get("train_freq", 1)
        if isinstance(train_freq, (list, tuple)):
            frequency, unit = train_freq
            round_size = int(frequency) * n_envs if unit == "step" else n_envs
        else:
            round_size = int(train_freq) * n_envs
    return math.ceil(timesteps / round_size) * round_size


def check_config(config: TrainConfig, names: dict | None = None) -> dict:
    """Check every setting of ``config`` before anything is built; return the resolved hyperparameters.

    Parameters
    ----------
    config : TrainConfig
        The run's settings.
    names : dict, optional
        How to name each field in messages (:data:`OPTION_NAMES` on the command line); default
        the field names.

    Returns
    -------
    dict
        The entry of the hyperparameter file for ``config.env_id`` with ``config.hyperparams``
        applied.

    Raises
    ------
    ValueError
        Naming the first invalid setting and what is allowed.
    """
    names = {key: key for key in OPTION_NAMES} | (names or {})
    check_choice(names["algo"], config.algo, ALGORITHMS)
    if config.timesteps is not None:
        check_integer(names["timesteps"], config.timesteps, low=1)
    if config.n_envs is not None:
        check_integer(names["n_envs"], config.n_envs, low=1)
    check_integer(names["n_points"], config.n_points, low=2, high=len(DotTarget().dot_centres))
    if isinstance(config.noise, (str, bytes)) or not config.noise:
        raise ValueError(f"{names['noise']} must list at least one noise std >= 0 (px), got {config.noise!r}")
    for noise_std in config.noise:
        check_number(names["noise"], noise_std, low=0, unit="px")
    check_integer(names["n_trajectories"], config.n_trajectories, low=1)
    check_integer(names["points_per_trajectory"], config.points_per_trajectory, low=2)
    check_number(names["feature_scale"], config.feature_scale, low=0, low_open=True, unit="px")
    check_number(names["exit_penalty_steps"], config.exit_penalty_steps, low=0)
    check_seed(names["seed"], config.seed, allow_none=False)
    check_seed(names["eval_seed"], config.eval_seed)
    check_integer(names["eval_freq"], config.eval_freq, low=0)
    check_integer(names["eval_episodes"], config.eval_episodes, low=1)
    check_integer(names["eval_trajectories"], config.eval_trajectories, low=1)
    if config.time_limit_minutes is not None:
        check_number(names["time_limit_minutes"], config.time_limit_minutes, low=0, low_open=True, unit="min")
    check_integer(names["torch_threads"], config.torch_threads, low=1)
    if config.residual_on is not None:
        try:
            base_spec_options(config.residual_on)
        except ValueError as error:
            raise ValueError(f"{names['residual_on']}: {error}") from None
    check_number(names["residual_scale"], config.residual_scale, low=0, low_open=True)
    check_number(names["residual_penalty"], config.residual_penalty, low=0, unit="px per step")
    if config.residual_penalty and config.residual_on is None:
        raise ValueError(
            f"{names['residual_penalty']} penalises a residual's size: it needs {names['residual_on']} "
            f"(got {config.residual_penalty!r} for a plain policy)"
        )
    if not isinstance(config.hyperparams, dict):
        raise ValueError(f"{names['hyperparams']} must be a mapping of KEY to value, got {config.hyperparams!r}")
    valid_keys = hyperparameter_keys(config.algo)
    for key in config.hyperparams:
        check_choice(f"{names['hyperparams']} key (for {config.algo})", key, valid_keys)
    try:
        hyperparams = load_hyperparams(config.algo, config.env_id, config.hyperparams)
    except ValueError as error:
        raise ValueError(str(error).replace("env_id", names["env_id"], 1)) from None
    if config.n_envs is not None:
        hyperparams["n_envs"] = config.n_envs
    wrapper = hyperparams.get("env_wrapper", ENV_WRAPPER)
    if wrapper != ENV_WRAPPER:
        raise ValueError(f"env_wrapper must be {ENV_WRAPPER!r} (vs-gym train applies it), got {wrapper!r}")
    n_envs = check_integer("n_envs", hyperparams.get("n_envs", 1), low=1)
    if n_envs < len(config.noise):
        raise ValueError(
            f"n_envs ({n_envs}) must be >= the number of noise levels {list(config.noise)} "
            f"({names['noise']}; or raise {names['n_envs']})"
        )
    check_output_directory(config.out, names["out"])
    return hyperparams


def training_warnings(config: TrainConfig, hyperparams: dict) -> list[str]:
    """What the user should know before a valid run starts: a budget in which nothing is learnt."""
    notes = []
    timesteps = int(config.timesteps if config.timesteps is not None else hyperparams["n_timesteps"])
    planned = planned_timesteps(config.algo, timesteps, hyperparams)
    learning_starts = hyperparams.get("learning_starts")
    if config.algo != "ppo" and learning_starts is None:
        learning_starts = inspect.signature(algorithm_class(config.algo).__init__).parameters["learning_starts"].default
    if learning_starts is not None and planned <= int(learning_starts):
        notes.append(
            f"timesteps ({planned}) <= learning_starts ({learning_starts}): {config.algo.upper()} only collects "
            "random actions before learning_starts, so nothing will be learnt (raise the timesteps, or lower "
            "learning_starts with --hyperparams learning_starts=N)"
        )
    return notes


def uses_native_vec_env(config: TrainConfig) -> bool:
    """Whether training steps native vector envs: on-policy algorithms (PPO), plain policies.

    Off-policy algorithms (SAC, TD3) collect one vector step per gradient step, so the env's
    speed barely shows; they keep SB3's ``DummyVecEnv``. Residual runs (a classical agent per
    env) keep it too.
    """
    return config.algo in ON_POLICY_ALGORITHMS and getattr(config, "residual_on", None) is None


def make_vec_env(
    config: TrainConfig, n_envs: int, seed: int, n_trajectories: int, normalize: dict, training: bool, native=False
):
    """``n_envs`` wrapped environments (noise levels cycling over ``config.noise``) in a ``VecNormalize``.

    ``native``: one native vector env per noise level behind
    :class:`agents.experiments.vec_env.ServoingVecEnv` and SB3's ``VecMonitor``, in place of a
    ``DummyVecEnv`` of :class:`~vs_gym.wrappers.ServoingObservation` in ``Monitor``: the same
    observations, rewards, dones and episode records, env for env, faster.
    """
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize

    import vs_gym  # noqa: F401  (registers the environments)

    normalize = normalize if training else {**normalize, "norm_reward": False}
    if native:
        from agents.experiments.vec_env import make_servoing_vec_env

        venv = VecMonitor(
            make_servoing_vec_env(
                config.env_id,
                n_envs,
                config.noise,
                config.feature_scale,
                config.exit_penalty_steps,
                n_points=config.n_points,
                n_trajectories=n_trajectories,
                points_per_trajectory=config.points_per_trajectory,
            )
        )
        venv.seed(seed)
        return VecNormalize(venv, training=training, **normalize)

    def make(noise_std, index):
        def thunk():
            env = gym.make(
                config.env_id,
                n_points=config.n_points,
                noise_std=noise_std,
                n_trajectories=n_trajectories,
                points_per_trajectory=config.points_per_trajectory,
            )
            if config.residual_on is None:
                return Monitor(ServoingObservation(env, config.feature_scale, config.exit_penalty_steps))
            return Monitor(residual_task(config, env, seed + index))

        return thunk

    venv = DummyVecEnv([make(config.noise[index % len(config.noise)], index) for index in range(n_envs)])
    venv.seed(seed)
    return VecNormalize(venv, training=training, **normalize)


def residual_task(config: TrainConfig, env, seed: int):
    """``env`` behind :class:`~agents.experiments.residual_task.ResidualTask` on ``config.residual_on``.

    The base is built as the comparison builds it, from what a user of the rig measures
    (``AgentContext.from_env(env, seed=seed)``: weak calibration, noise at rest).
    """
    import agents
    from agents.experiments.residual_task import ResidualTask

    base = agents.make(config.residual_on, context=agents.AgentContext.from_env(env, seed=seed))
    return ResidualTask(
        env, base, config.residual_scale, config.feature_scale, config.exit_penalty_steps, config.residual_penalty
    )


def zero_output_layer(model) -> None:
    """Start a residual policy at the zero residual: the last layer of its action mean is zero.

    The deterministic action is then exactly 0 (``tanh(0)`` for SAC and TD3, the Gaussian's mean
    for PPO), so the untrained residual agent is its base, action for action, and learning
    starts from the controller rather than from a random perturbation of it (with SB3's default
    initialisation the untrained residual raised Index 2 of KALMAN by about 10%). The gradients
    still flow: the hidden layers' outputs are not zero. SAC's exploration noise (its
    ``log_std`` head) and TD3's action noise are left as they are.
    """
    import torch

    policy = model.policy
    head = policy.action_net if hasattr(policy, "action_net") else policy.actor.mu
    linear = [module for module in head.modules() if isinstance(module, torch.nn.Linear)][-1]
    with torch.no_grad():
        linear.weight.zero_()
        linear.bias.zero_()
    if getattr(model, "actor_target", None) is not None:  # TD3: the target starts as the actor
        model.actor_target.load_state_dict(model.actor.state_dict())


def build_model(algo: str, hyperparams: dict, venv, seed: int):
    """The SB3 model from rl-zoo3-style hyperparameters (the run-level keys already removed)."""
    import numpy as np
    import torch
    from stable_baselines3.common.noise import NormalActionNoise

    params = dict(hyperparams)
    policy = params.pop("policy", "MlpPolicy")
    policy_kwargs = dict(params.pop("policy_kwargs", {}))
    if "activation_fn" in policy_kwargs:  # a name in YAML, such as "ReLU"
        policy_kwargs["activation_fn"] = getattr(torch.nn, policy_kwargs["activation_fn"])
    noise_type, noise_std = params.pop("noise_type", None), params.pop("noise_std", 0.1)
    if noise_type == "normal":
        n_actions = venv.action_space.shape[0]
        params["action_noise"] = NormalActionNoise(np.zeros(n_actions), noise_std * np.ones(n_actions))
    elif noise_type is not None:
        raise ValueError(f"noise_type must be 'normal' or absent, got {noise_type!r}")
    if isinstance(params.get("train_freq"), list):
        params["train_freq"] = tuple(params["train_freq"])
    return algorithm_class(algo)(policy, venv, seed=seed, device="cpu", policy_kwargs=policy_kwargs, **params)


def progress_callback(
    total_timesteps: int,
    eval_callback=None,
    stream=None,
    log_interval: float | None = None,
    time_limit_s: float | None = None,
    should_stop=None,
    start_message: str | None = None,
):
    """A callback showing progress, throughput (env steps/s) and the last evaluation on stderr.

    SB3's own progress bar needs tqdm and rich; this one draws the experiments'
    :class:`agents.experiments.progress.ProgressBar` on a terminal, and otherwise (a log file)
    writes a plain line in env steps every ``log_interval`` seconds (default: the experiments'
    :data:`agents.experiments.progress.PLAIN_INTERVAL_S`). ``total_timesteps`` must be the steps SB3
    will run (:func:`planned_timesteps`), so the count never reads past its total. It writes
    ``start_message`` once when training starts, measures ``steps_per_second`` and ``elapsed``
    (s) for the saved configuration, samples the 1-min load average every
    :data:`LOAD_SAMPLE_INTERVAL_S` (``load_samples``, with one at the start and one at the end),
    and stops training after ``time_limit_s`` (s) or as soon as ``should_stop()`` is true.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    from agents.experiments.progress import PLAIN_INTERVAL_S, ProgressBar

    interval = PLAIN_INTERVAL_S if log_interval is None else log_interval

    class _Progress(BaseCallback):
        def _on_training_start(self):
            self.stream = sys.stderr if stream is None else stream
            # The bar on a terminal only; elsewhere our own lines, in env steps with throughput.
            is_terminal = bool(getattr(self.stream, "isatty", lambda: False)())
            self.bar = ProgressBar(total_timesteps, enabled=is_terminal, stream=self.stream)
            if start_message:
                self.stream.write(start_message + "\n")
                self.stream.flush()
            self.start_time = self.last_draw = self.last_log = self.last_load = time.perf_counter()
            self.start_steps = self.shown_steps = self.num_timesteps
            self.elapsed = self.steps_per_second = 0.0
            self.load_samples = []
            self._sample_load()

        def _sample_load(self):
            sample = load_average()
            if sample is not None:
                self.load_samples.append(sample[0])

        def _on_step(self) -> bool:
            now = time.perf_counter()
            if now - self.last_draw >= 1.0:
                self.last_draw = now
                self._show(now, log=now - self.last_log >= interval)
                if now - self.last_load >= LOAD_SAMPLE_INTERVAL_S:
                    self.last_load = now
                    self._sample_load()
            if should_stop is not None and should_stop():
                return False
            return time_limit_s is None or now - self.start_time < time_limit_s

        def _on_training_end(self):
            self._sample_load()
            self._show(time.perf_counter(), log=True)
            self.bar.close()

        def _show(self, now, log):
            done = self.num_timesteps - self.start_steps
            self.elapsed = now - self.start_time
            self.steps_per_second = done / max(self.elapsed, 1e-9)
            label = f"{self.steps_per_second:.0f} steps/s"
            if eval_callback is not None and eval_callback.evaluations_timesteps:
                label += f", eval {eval_callback.last_mean_reward:.1f} (best {eval_callback.best_mean_reward:.1f})"
            self.bar.update(label, advance=self.num_timesteps - self.shown_steps)
            self.shown_steps = self.num_timesteps
            if log and not self.bar.enabled:
                self.last_log = now
                self.stream.write(f"{self.num_timesteps}/{total_timesteps} steps, {self.elapsed:.0f} s, {label}\n")
                self.stream.flush()

    return _Progress()


class StopOnInterrupt:
    """While active, the first SIGINT (Ctrl-C) only sets :attr:`requested`; the second raises as usual.

    Training polls :attr:`requested` at every environment step and ends cleanly, so the model,
    its replay or rollout state and the normalisation statistics are never saved half-updated.
    Outside the main thread (where Python cannot install signal handlers) it does nothing.
    """

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self) -> StopOnInterrupt:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc_info) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


def save_run(directory: Path, model, venv, config: dict) -> None:
    """Write the model, the normalisation statistics and the configuration into ``directory``."""
    import yaml

    directory.mkdir(parents=True, exist_ok=True)
    model.save(directory / MODEL_FILE)
    venv.save(str(directory / NORMALIZER_FILE))
    (directory / CONFIG_FILE).write_text(yaml.safe_dump(config, sort_keys=False))


def residual_record(config: TrainConfig) -> dict:
    """What a residual run saves about its base.

    ``base`` (the spec), ``base_name``, ``base_options``, ``scale`` and ``penalty`` (of the reward).
    """
    name, options = base_spec_options(config.residual_on)
    return {
        "base": config.residual_on.strip(),
        "base_name": name,
        "base_options": options,
        "scale": config.residual_scale,
        "penalty": config.residual_penalty,
    }


def training_seeds(config: TrainConfig, n_envs: int) -> list[int]:
    """The seeds of the training envs: env ``i`` is reset first with ``seed + i`` (SB3's ``VecEnv.seed``).

    Later episodes continue each env's random stream. A residual run's base calibrates with the
    same seed (:func:`residual_task`).
    """
    return [int(config.seed) + index for index in range(n_envs)]


def evaluation_seeds(config: TrainConfig) -> list[int]:
    """The seeds the run evaluated on while training (none without evaluation).

    SB3's ``EvalCallback`` steps one env per noise level, env ``i`` seeded ``eval_seed + i``;
    the learning curve (:mod:`agents.experiments.learning_curve`) runs episode ``k`` of each
    noise level with seed ``eval_seed + k``.
    """
    if config.eval_freq <= 0:
        return []
    eval_seed = config.seed + 1000 if config.eval_seed is None else config.eval_seed
    return [int(eval_seed) + index for index in range(max(len(config.noise), config.eval_episodes))]


def load_average():
    """The 1, 5 and 15 min load averages (``os.getloadavg``), or None where the system has none."""
    try:
        return [round(value, 2) for value in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def code_record() -> dict:
    """The code a run trained with: vs-gym's version and, in a git checkout, the commit and whether it had edits."""
    import subprocess

    import vs_gym

    record = {"vs_gym": getattr(vs_gym, "__version__", None), "commit": None, "modified": None}
    where = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        )
        status = subprocess.run(
            ["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=10,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return record
    if commit.returncode == 0:
        record["commit"] = commit.stdout.strip()
        record["modified"] = bool(status.stdout.strip()) if status.returncode == 0 else None
    return record


def machine_record(torch_threads: int | None = None) -> dict:
    """The machine a run trained on: CPU model, cores, memory, torch threads, versions, load now.

    Read cheaply (``/proc/cpuinfo``, ``/proc/meminfo``, ``os``); what cannot be read is None.
    ``usable_cores`` is the CPU affinity of this process (what a container grants), which may
    be fewer than ``logical_cores``.
    """
    import platform

    def first_field(path: str, key: str):
        try:
            with open(path) as stream:
                for line in stream:
                    name, _, value = line.partition(":")
                    if name.strip() == key:
                        return value.strip()
        except OSError:
            return None
        return None

    memory = first_field("/proc/meminfo", "MemTotal")  # "24576000 kB"
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = None
    versions = {"python": platform.python_version()}
    for module in ("torch", "stable_baselines3", "numpy"):
        try:
            versions[module] = str(__import__(module).__version__)
        except ImportError:
            versions[module] = None
    return {
        "cpu_model": first_field("/proc/cpuinfo", "model name") or platform.processor() or None,
        "logical_cores": os.cpu_count(),
        "usable_cores": usable,
        "memory_gb": round(int(memory.split()[0]) / 1024**2, 1) if memory else None,
        "torch_threads": torch_threads,
        "platform": platform.platform(),
        "versions": versions,
        "load_average_start": load_average(),
    }


def train(config: TrainConfig) -> Path:
    """Train, evaluate while training, save; return the run directory (see :func:`fit`)."""
    return fit(config)[2]


def fit(config: TrainConfig):
    """Train, evaluate while training, save; return ``(model, venv, run directory)``.

    ``venv`` is the training ``VecNormalize``, whose statistics were saved with the model.
    The directory holds ``model.zip``, ``vecnormalize.pkl``, ``config.yaml`` (the
    configuration, the resolved hyperparameters, the observation options, the measured
    throughput, ``interrupted`` and the steps trained) and, with evaluation,
    ``evaluations.npz``, ``best/`` (the best evaluated model with the statistics it was
    evaluated with) and the learning curve, ``learning_curve.csv`` and ``learning_curve.png``
    (:mod:`agents.experiments.learning_curve`: evaluation reward and Index 2 against env steps
    and wall time, after every evaluation).

    Raises
    ------
    ValueError
        Before anything is built, for any invalid setting (:func:`check_config`), an existing
        run in ``config.out`` included.
    TrainingInterrupted
        After saving the run, when Ctrl-C stopped the training.
    """
    import torch
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback

    from agents.experiments.learning_curve import learning_curve_callback

    hyperparams = check_config(config)
    for message in training_warnings(config, hyperparams):
        warnings.warn(message, UserWarning, stacklevel=2)
    torch.set_num_threads(config.torch_threads)
    params = dict(hyperparams)
    asked = int(config.timesteps if config.timesteps is not None else params["n_timesteps"])
    timesteps = planned_timesteps(config.algo, asked, params)
    for key in ("n_timesteps", "env_wrapper"):
        params.pop(key, None)
    n_envs = int(params.pop("n_envs", 1))
    normalize = dict(params.pop("normalize", {"norm_obs": True, "norm_reward": False}))
    if normalize.get("norm_reward") and "gamma" in params:
        # The return the rewards are scaled by is the discounted one the learner optimises (as rl-zoo3 does).
        normalize.setdefault("gamma", params["gamma"])
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    native = uses_native_vec_env(config)
    venv = make_vec_env(config, n_envs, config.seed, config.n_trajectories, normalize, training=True, native=native)
    model = build_model(config.algo, params, venv, config.seed)
    if config.residual_on is not None:
        zero_output_layer(model)
    saved = {
        **asdict(config),
        "noise": [float(value) for value in config.noise],
        "timesteps": asked,
        "hyperparams": hyperparams,
        "observation": venv.get_attr("observation_options")[0],
        "residual": None if config.residual_on is None else residual_record(config),
        # Provenance for honest scoring: the leaderboard refuses these seeds (agents.experiments.leaderboard).
        "seeds": {"training": training_seeds(config, n_envs), "evaluation": evaluation_seeds(config)},
        "machine": machine_record(torch.get_num_threads()),
        "code": code_record(),
    }

    callbacks = []
    eval_callback = None
    if config.eval_freq > 0:
        eval_seed = config.seed + 1000 if config.eval_seed is None else config.eval_seed
        # Wrapped as the training env is (SB3 synchronises the normalisation wrapper by wrapper).
        eval_env = make_vec_env(
            config, len(config.noise), eval_seed, config.eval_trajectories, normalize, False, native=native
        )

        class SaveBest(BaseCallback):
            """Keep the statistics and configuration beside the best model, so best/ loads alone."""

            def _on_step(self) -> bool:
                save_run(out / "best", model, venv, {**saved, "best_timesteps": int(self.num_timesteps)})
                return True

        eval_callback = EvalCallback(
            eval_env,
            n_eval_episodes=config.eval_episodes * len(config.noise),
            eval_freq=max(1, config.eval_freq // n_envs),
            log_path=str(out),
            callback_on_new_best=SaveBest(),
            callback_after_eval=learning_curve_callback(config, model, venv, out, time.perf_counter()),
            deterministic=True,
            verbose=0,
        )
        callbacks.append(eval_callback)
    time_limit_s = None if config.time_limit_minutes is None else 60.0 * config.time_limit_minutes
    rounded = "" if timesteps == asked else f" ({asked} asked, rounded up to whole collection rounds)"
    start = f"training {config.algo.upper()} on {config.env_id} for {timesteps} env steps{rounded} -> {out}"
    with StopOnInterrupt() as interrupt:
        progress = progress_callback(
            timesteps, eval_callback, time_limit_s=time_limit_s, should_stop=lambda: interrupt.requested,
            start_message=start,
        )  # fmt: skip
        callbacks.append(progress)
        model.learn(total_timesteps=timesteps, callback=CallbackList(callbacks))
        saved["interrupted"] = interrupt.requested
        loads = progress.load_samples
        saved["training"] = {
            "time_limit_minutes": config.time_limit_minutes,
            "elapsed_seconds": round(float(progress.elapsed), 1),
            "env_steps_per_second": round(float(progress.steps_per_second), 1),
            "trained_timesteps": int(model.num_timesteps),
            "vec_env": "native" if native else "dummy",
            "final_eval_reward": (
                float(eval_callback.last_mean_reward)
                if eval_callback is not None and eval_callback.evaluations_timesteps
                else None
            ),
            "load_average": {
                "start": list(saved["machine"]["load_average_start"] or []) or None,
                "end": load_average(),
                "min_1min": min(loads) if loads else None,
                "mean_1min": round(sum(loads) / len(loads), 2) if loads else None,
                "max_1min": max(loads) if loads else None,
                "samples": len(loads),
                "interval_s": LOAD_SAMPLE_INTERVAL_S,
            },
        }
        save_run(out, model, venv, saved)
    if saved["interrupted"]:
        raise TrainingInterrupted(out, int(model.num_timesteps))
    return model, venv, out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``vs-gym train`` (lists are comma-separated, as in ``vs-gym compare``)."""
    defaults = TrainConfig()
    # main() reports invalid values through this parser: argparse's one-line error, exit status 2.
    parser.set_defaults(train_parser=parser)
    parser.add_argument("--algo", choices=ALGORITHMS, default=defaults.algo, help="RL algorithm")
    parser.add_argument("--env-id", default=defaults.env_id, help="environment id (a key of the hyperparameter file)")
    parser.add_argument("--timesteps", type=int, default=None, help="env steps (default: the file's n_timesteps)")
    parser.add_argument(
        "--n-envs", type=int, default=None, help="parallel envs (default: the file's n_envs; PPO: native vector envs)"
    )
    parser.add_argument(
        "--points", type=int, default=defaults.n_points, help="dots used as features, 2..5 (default %(default)s)"
    )
    parser.add_argument(
        "--noise",
        default=",".join(f"{value:g}" for value in defaults.noise),
        help="comma-separated noise std (px), one per env, cycled (default %(default)s)",
    )
    parser.add_argument(
        "--trajectories",
        type=int,
        default=defaults.n_trajectories,
        help="trajectories per training episode (default %(default)s)",
    )
    parser.add_argument(
        "--points-per-trajectory",
        type=int,
        default=defaults.points_per_trajectory,
        help="references per trajectory (default %(default)s)",
    )
    parser.add_argument(
        "--feature-scale", type=float, default=defaults.feature_scale, help="px per obs unit (default %(default)s)"
    )
    parser.add_argument(
        "--exit-penalty-steps",
        type=float,
        default=defaults.exit_penalty_steps,
        help="a dot leaving an image costs 1 + this many steps of its error (default %(default)s)",
    )
    parser.add_argument(
        "--seed", type=int, default=defaults.seed, help="training env i is reset with seed + i (default %(default)s)"
    )
    parser.add_argument("--eval-seed", type=int, default=None, help="default: seed + 1000")
    parser.add_argument(
        "--eval-freq", type=int, default=defaults.eval_freq, help="env steps between evaluations (default %(default)s)"
    )
    parser.add_argument(
        "--eval-episodes", type=int, default=defaults.eval_episodes, help="per noise level (default %(default)s)"
    )
    parser.add_argument(
        "--eval-trajectories",
        type=int,
        default=defaults.eval_trajectories,
        help="trajectories per evaluation episode (default %(default)s)",
    )
    parser.add_argument("--time-limit", type=float, default=None, metavar="MINUTES", help="stop training after this")
    parser.add_argument(
        "--torch-threads", type=int, default=defaults.torch_threads, help="torch threads (default %(default)s)"
    )
    parser.add_argument(
        "--residual-on",
        default=None,
        metavar="AGENT",
        help="train a residual policy on this classical agent spec, e.g. RLS or \"FUNDMAT(start='previous')\"",
    )
    parser.add_argument(
        "--residual-scale",
        type=float,
        default=defaults.residual_scale,
        help="residual size, a fraction of the joint step limit (default %(default)s)",
    )
    parser.add_argument(
        "--residual-penalty",
        type=float,
        default=defaults.residual_penalty,
        metavar="PX",
        help="subtract PX * mean(residual**2) from the learner's reward per step (residual in [-1, 1]; "
        "the env's reward is minus the mean centroid error, px; default %(default)s: none)",
    )
    parser.add_argument("--out", default=defaults.out, help="run directory, new or empty (default %(default)s)")
    parser.add_argument(
        "--hyperparams", nargs="+", default=[], metavar="KEY=VALUE", help="override YAML entries (values in YAML)"
    )


def parse_noise(text: str, name: str = "--noise") -> tuple[float, ...]:
    """A comma-separated list of noise std values (px), the syntax of ``vs-gym compare --noise``."""
    entries = split_list(text, name)
    try:
        values = tuple(float(entry) for entry in entries)
    except ValueError:
        raise ValueError(f"{name} must be a comma-separated list of noise std values >= 0 (px), got {text!r}") from None
    for value in values:
        check_number(name, value, low=0, unit="px")
    return values


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The :class:`TrainConfig` of parsed ``vs-gym train`` arguments (ValueError naming a malformed option)."""
    import yaml

    overrides = {}
    for item in args.hyperparams:
        key, separator, value = item.partition("=")
        if not separator or not key.strip():
            raise ValueError(f"--hyperparams entries must be KEY=VALUE, got {item!r}")
        try:
            overrides[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError:
            raise ValueError(f"--hyperparams {key.strip()}: the value must be YAML, got {value!r}") from None
    return TrainConfig(
        algo=args.algo,
        env_id=args.env_id,
        timesteps=args.timesteps,
        n_envs=getattr(args, "n_envs", None),
        n_points=args.points,
        noise=args.noise if isinstance(args.noise, tuple) else parse_noise(str(args.noise)),
        n_trajectories=args.trajectories,
        points_per_trajectory=args.points_per_trajectory,
        feature_scale=args.feature_scale,
        exit_penalty_steps=args.exit_penalty_steps,
        seed=args.seed,
        eval_seed=args.eval_seed,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        eval_trajectories=args.eval_trajectories,
        time_limit_minutes=args.time_limit,
        torch_threads=args.torch_threads,
        residual_on=getattr(args, "residual_on", None),
        residual_scale=getattr(args, "residual_scale", DEFAULT_RESIDUAL_SCALE),
        residual_penalty=getattr(args, "residual_penalty", 0.0),
        out=args.out,
        hyperparams=overrides,
    )


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    print(f"vs-gym train: warning: {message}", file=sys.stderr if file is None else file)


def main(args: argparse.Namespace) -> int:
    """Run ``vs-gym train``; print the run directory.

    Exit status 0 when done, 2 for an invalid option (argparse's one-line error, before
    anything is built), 130 after Ctrl-C (the run is saved, marked interrupted).
    """
    parser = getattr(args, "train_parser", None) or argparse.ArgumentParser(prog="vs-gym train")
    try:
        config = config_from_args(args)
        check_config(config, OPTION_NAMES)
    except ValueError as error:
        parser.error(str(error))
    with warnings.catch_warnings():
        warnings.showwarning = _one_line_warning
        try:
            path = train(config)
        except TrainingInterrupted as interrupted:
            print(
                f"\ninterrupted after {interrupted.timesteps} env steps: model, normalisation and configuration "
                f"(interrupted: true) saved in {interrupted.path}",
                file=sys.stderr,
            )
            print(interrupted.path)
            return 130
        except KeyboardInterrupt:
            print("\ninterrupted: stopped at once, the run was not saved", file=sys.stderr)
            return 130
    print(path)
    return 0


if __name__ == "__main__":
    argument_parser = argparse.ArgumentParser(prog="vs-gym train", description=__doc__.split("\n")[0])
    add_arguments(argument_parser)
    sys.exit(main(argument_parser.parse_args()))
