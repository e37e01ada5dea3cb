"""``vs-gym train``: train a Stable-Baselines3 policy on the stereo tracking task.

Read top to bottom: :class:`TrainConfig` holds the run's settings, the algorithm's
hyperparameters come from ``hyperparams/<algo>.yml`` (rl-zoo3's layout, keyed by env id, with
the reasons in comments), :func:`make_vec_env` wraps the environment as RL needs it
(:class:`vs_gym.wrappers.ServoingObservation`, then SB3's ``Monitor`` and ``VecNormalize``),
and :func:`train` trains with an ``EvalCallback`` on a separately seeded environment and saves
the model, the normalisation statistics and the full configuration in one directory, which
:meth:`agents.sb3_agent.SB3Agent.load` reads back as an agent.

Example::

    vs-gym train --algo sac --timesteps 200000 --noise 0 0.5 --out /tmp/sac_run
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from agents.sb3_agent import ALGORITHMS, CONFIG_FILE, MODEL_FILE, NORMALIZER_FILE, algorithm_class
from vs_gym.wrappers import DEFAULT_EXIT_PENALTY_STEPS, DEFAULT_FEATURE_SCALE, ServoingObservation

#: Where the per-algorithm hyperparameter files live.
HYPERPARAMS_DIR = Path(__file__).parent / "hyperparams"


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
    out : str
        Run directory.
    hyperparams : dict
        Overrides of the file's entries (same keys).
    """

    algo: str = "sac"
    env_id: str = "vs_gym/StereoTracking-v0"
    timesteps: int | None = None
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
    out: str = "rl_runs/run"
    hyperparams: dict = field(default_factory=dict)


def load_hyperparams(algo: str, env_id: str, overrides: dict | None = None) -> dict:
    """The hyperparameters of ``algo`` for ``env_id`` from ``hyperparams/<algo>.yml``, updated by ``overrides``."""
    import yaml

    algorithm_class(algo)  # validates algo
    table = yaml.safe_load((HYPERPARAMS_DIR / f"{algo}.yml").read_text())
    if env_id not in table:
        raise ValueError(f"env_id must be one of {sorted(table)} for {algo}, got {env_id!r}")
    hyperparams = copy.deepcopy(table[env_id])
    hyperparams.update(overrides or {})
    return hyperparams


def make_vec_env(config: TrainConfig, n_envs: int, seed: int, n_trajectories: int, normalize: dict, training: bool):
    """``n_envs`` wrapped environments (noise levels cycling over ``config.noise``) in a ``VecNormalize``."""
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import vs_gym  # noqa: F401  (registers the environments)

    def make(noise_std):
        def thunk():
            env = gym.make(
                config.env_id,
                n_points=config.n_points,
                noise_std=noise_std,
                n_trajectories=n_trajectories,
                points_per_trajectory=config.points_per_trajectory,
            )
            return Monitor(ServoingObservation(env, config.feature_scale, config.exit_penalty_steps))

        return thunk

    venv = DummyVecEnv([make(config.noise[index % len(config.noise)]) for index in range(n_envs)])
    venv.seed(seed)
    return VecNormalize(venv, training=training, **(normalize if training else {**normalize, "norm_reward": False}))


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
    total_timesteps: int, eval_callback=None, stream=None, log_interval: float = 30.0, time_limit_s: float | None = None
):
    """A callback showing progress, throughput (env steps/s) and the last evaluation on stderr.

    SB3's own progress bar needs tqdm and rich; this one draws the experiments'
    :class:`agents.experiments.progress.ProgressBar` on a terminal, and otherwise (a log file)
    writes a plain line every ``log_interval`` seconds. It measures ``steps_per_second`` and
    ``elapsed`` (s) for the saved configuration, and stops training after ``time_limit_s`` (s).
    """
    from stable_baselines3.common.callbacks import BaseCallback

    from agents.experiments.progress import ProgressBar

    class _Progress(BaseCallback):
        def _on_training_start(self):
            self.bar = ProgressBar(total_timesteps, stream=stream)
            self.stream = self.bar.stream
            self.start_time = self.last_draw = self.last_log = time.perf_counter()
            self.start_steps = self.shown_steps = self.num_timesteps
            self.elapsed = self.steps_per_second = 0.0

        def _on_step(self) -> bool:
            now = time.perf_counter()
            if now - self.last_draw >= 1.0:
                self.last_draw = now
                self._show(now, log=now - self.last_log >= log_interval)
            return time_limit_s is None or now - self.start_time < time_limit_s

        def _on_training_end(self):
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


def save_run(directory: Path, model, venv, config: dict) -> None:
    """Write the model, the normalisation statistics and the configuration into ``directory``."""
    import yaml

    directory.mkdir(parents=True, exist_ok=True)
    model.save(directory / MODEL_FILE)
    venv.save(str(directory / NORMALIZER_FILE))
    (directory / CONFIG_FILE).write_text(yaml.safe_dump(config, sort_keys=False))


def train(config: TrainConfig) -> Path:
    """Train, evaluate while training, save; return the run directory (see :func:`fit`)."""
    return fit(config)[2]


def fit(config: TrainConfig):
    """Train, evaluate while training, save; return ``(model, venv, run directory)``.

    ``venv`` is the training ``VecNormalize``, whose statistics were saved with the model.
    The directory holds ``model.zip``, ``vecnormalize.pkl``, ``config.yaml`` (the
    configuration, the resolved hyperparameters, the observation options and the measured
    throughput) and, with evaluation, ``evaluations.npz`` and ``best/`` (the best evaluated
    model with the statistics it was evaluated with).
    """
    import torch
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback

    if not config.noise or any(not noise_std >= 0 for noise_std in config.noise):
        raise ValueError(f"noise must list at least one noise std >= 0 (px), got {config.noise!r}")
    if config.timesteps is not None and config.timesteps < 1:
        raise ValueError(f"timesteps must be an integer >= 1 or None, got {config.timesteps!r}")
    torch.set_num_threads(config.torch_threads)
    hyperparams = load_hyperparams(config.algo, config.env_id, config.hyperparams)
    params = dict(hyperparams)
    timesteps = int(config.timesteps if config.timesteps is not None else params.pop("n_timesteps"))
    params.pop("n_timesteps", None)
    n_envs = int(params.pop("n_envs", 1))
    normalize = dict(params.pop("normalize", {"norm_obs": True, "norm_reward": False}))
    if n_envs < len(config.noise):
        raise ValueError(f"n_envs ({n_envs}) must be >= the number of noise levels {list(config.noise)}")
    out = Path(config.out)
    venv = make_vec_env(config, n_envs, config.seed, config.n_trajectories, normalize, training=True)
    model = build_model(config.algo, params, venv, config.seed)
    saved = {
        **asdict(config),
        "noise": [float(value) for value in config.noise],
        "timesteps": timesteps,
        "hyperparams": hyperparams,
        "observation": venv.get_attr("observation_options")[0],
    }

    callbacks = []
    eval_callback = None
    if config.eval_freq > 0:
        eval_seed = config.seed + 1000 if config.eval_seed is None else config.eval_seed
        eval_env = make_vec_env(config, len(config.noise), eval_seed, config.eval_trajectories, normalize, False)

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
            deterministic=True,
            verbose=0,
        )
        callbacks.append(eval_callback)
    time_limit_s = None if config.time_limit_minutes is None else 60.0 * config.time_limit_minutes
    progress = progress_callback(timesteps, eval_callback, time_limit_s=time_limit_s)
    callbacks.append(progress)

    model.learn(total_timesteps=timesteps, callback=CallbackList(callbacks))
    saved["training"] = {
        "elapsed_seconds": round(float(progress.elapsed), 1),
        "env_steps_per_second": round(float(progress.steps_per_second), 1),
        "trained_timesteps": int(model.num_timesteps),
        "final_eval_reward": None if eval_callback is None else float(eval_callback.last_mean_reward),
    }
    save_run(out, model, venv, saved)
    return model, venv, out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``vs-gym train``."""
    defaults = TrainConfig()
    parser.add_argument("--algo", choices=ALGORITHMS, default=defaults.algo, help="RL algorithm")
    parser.add_argument("--env-id", default=defaults.env_id, help="environment id (a key of the hyperparameter file)")
    parser.add_argument("--timesteps", type=int, default=None, help="env steps (default: the file's n_timesteps)")
    parser.add_argument("--points", type=int, default=defaults.n_points, help="dots used as features (2..5)")
    parser.add_argument(
        "--noise", type=float, nargs="+", default=list(defaults.noise), help="noise std (px), one per env, cycled"
    )
    parser.add_argument("--trajectories", type=int, default=defaults.n_trajectories, help="trajectories per episode")
    parser.add_argument("--points-per-trajectory", type=int, default=defaults.points_per_trajectory)
    parser.add_argument("--feature-scale", type=float, default=defaults.feature_scale, help="px per obs unit")
    parser.add_argument("--exit-penalty-steps", type=float, default=defaults.exit_penalty_steps)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--eval-seed", type=int, default=None, help="default: seed + 1000")
    parser.add_argument("--eval-freq", type=int, default=defaults.eval_freq, help="env steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=defaults.eval_episodes, help="per noise level")
    parser.add_argument("--eval-trajectories", type=int, default=defaults.eval_trajectories)
    parser.add_argument("--time-limit", type=float, default=None, metavar="MINUTES", help="stop training after this")
    parser.add_argument("--torch-threads", type=int, default=defaults.torch_threads)
    parser.add_argument("--out", default=defaults.out, help="run directory")
    parser.add_argument(
        "--hyperparams", nargs="+", default=[], metavar="KEY=VALUE", help="override YAML entries (values in YAML)"
    )


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The :class:`TrainConfig` of parsed ``vs-gym train`` arguments."""
    import yaml

    overrides = {}
    for item in args.hyperparams:
        key, separator, value = item.partition("=")
        if not separator or not key:
            raise ValueError(f"--hyperparams entries must be KEY=VALUE, got {item!r}")
        overrides[key] = yaml.safe_load(value)
    return TrainConfig(
        algo=args.algo,
        env_id=args.env_id,
        timesteps=args.timesteps,
        n_points=args.points,
        noise=tuple(args.noise),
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
        out=args.out,
        hyperparams=overrides,
    )


def main(args: argparse.Namespace) -> int:
    """Run ``vs-gym train``; print the run directory."""
    path = train(config_from_args(args))
    print(path)
    return 0


if __name__ == "__main__":
    argument_parser = argparse.ArgumentParser(prog="vs-gym train", description=__doc__.split("\n")[0])
    add_arguments(argument_parser)
    sys.exit(main(argument_parser.parse_args()))
