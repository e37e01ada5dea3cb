"""Where environments and agents meet: build an agent for an env, run one scored episode.

:func:`make_agent` gives an agent exactly what a real controller of the rig would have (the
stage's step limit, a weakly calibrated fundamental matrix, the feature noise level), and the
privileged true Jacobian to ORACLE only. :func:`run_episode` drives any agent with SB3's
``predict`` interface through one tracking episode and scores it with :mod:`vs_gym.metrics`,
counting failures instead of hiding them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import agents
import vs_gym  # noqa: F401  (registers the environments)
from vs_gym.metrics import EpisodeRecorder, noise_free_index_0, summarize

#: Prefix of an ``--agents`` entry naming a saved Stable-Baselines3 policy: ``SB3:path/to/model.zip``.
SB3_PREFIX = "SB3:"

#: The environment every comparison run uses.
ENV_ID = "vs_gym/StereoTracking-v0"

#: A step whose mean centroid error exceeds this (px) counts as a runaway step. With the true
#: Jacobian the error stays below about 15 px on the default rig, even at the links between
#: trajectories; 50 px means the controller has lost the reference.
RUNAWAY_FEATURE_ERROR_PX = 50.0

#: Index of the calibration stream derived from a run's seed (independent of the env's streams).
_CALIBRATION_STREAM = 1


def make_env(n_points: int = 5, noise_std: float = 0.0, feature_mode: str = "projected", n_trajectories: int = 50):
    """The tracking environment of one comparison run (``gym.make`` of :data:`ENV_ID`)."""
    return gym.make(
        ENV_ID, n_points=n_points, noise_std=noise_std, feature_mode=feature_mode, n_trajectories=n_trajectories
    )


def is_sb3_spec(name: str) -> bool:
    """Whether an agent entry names a saved Stable-Baselines3 policy (``SB3:PATH``)."""
    return name.startswith(SB3_PREFIX)


def calibration_seed(seed: int) -> int:
    """Seed of the weak calibration of a run: derived from the run's seed, its own stream."""
    return int(np.random.SeedSequence([int(seed), _CALIBRATION_STREAM]).generate_state(1)[0])


def feature_noise_std(env) -> float:
    """Total feature noise of an env's measurements (px): ``sqrt(noise^2 + detection^2)``.

    The added noise and the sensor's detection error are independent, so their variances add.
    """
    unwrapped = env.unwrapped
    return math.hypot(float(unwrapped.noise_model.std), float(unwrapped.sensor.detection_std))


def make_agent(name: str, env, law: str = "predictive", seed: int = 0, **options):
    """Build agent ``name`` for ``env`` with what a real controller of this rig would know.

    Parameters
    ----------
    name : str
        A name of :func:`agents.available`, or ``SB3:PATH`` for a saved Stable-Baselines3 policy
        (loaded with ``agents.make("SB3", path=PATH)``).
    env : gymnasium.Env
        The environment the agent will drive (wrapped or not).
    law : str
        Control law of classical agents, ``"predictive"`` (paper eq. 11) or ``"proportional"``.
    seed : int
        Seed of the run; the weak calibration of ``F`` is drawn from a stream derived from it
        (:func:`calibration_seed`), so every agent of a run gets the same ``F``.
    **options
        Further estimator options, passed to :func:`agents.make` unchanged.

    Notes
    -----
    Options are filled in only where ``agents.estimator_options(name)`` accepts them:

    - ``fundamental_matrix``: ``env.unwrapped.calibrate(seed=...)``, a weak calibration measured
      with the run's own detection error and noise (never the true ``F``);
    - ``feature_noise_std``: :func:`feature_noise_std` of the env (px);
    - ``jacobian_source``: ``env.unwrapped.true_jacobian`` (privileged; only ORACLE takes it).
    """
    if is_sb3_spec(name):
        return agents.make("SB3", path=name[len(SB3_PREFIX) :])
    unwrapped = env.unwrapped
    accepted = agents.estimator_options(name)
    if "fundamental_matrix" in accepted and "fundamental_matrix" not in options:
        options["fundamental_matrix"] = unwrapped.calibrate(seed=calibration_seed(seed)).fundamental_matrix
    if "feature_noise_std" in accepted and "feature_noise_std" not in options:
        options["feature_noise_std"] = feature_noise_std(env)
    if "jacobian_source" in accepted and "jacobian_source" not in options:
        options["jacobian_source"] = unwrapped.true_jacobian
    return agents.make(name, unwrapped.joint_step_limit, law=law, **options)


def run_episode(
    env,
    agent,
    seed: int,
    on_step: Callable[[dict, dict], None] | None = None,
    runaway_feature_error_px: float = RUNAWAY_FEATURE_ERROR_PX,
) -> dict:
    """Run one episode of ``agent`` on ``env`` from ``env.reset(seed=seed)`` and score it.

    Two agents run with the same seed see the same trajectories, taught references and noise
    (the env's common random numbers), so their records are paired.

    Parameters
    ----------
    env : gymnasium.Env
        A tracking environment.
    agent : object
        Anything with SB3's ``predict(observation, state, episode_start, deterministic)``.
    seed : int
        Seed of ``env.reset``.
    on_step : callable, optional
        Called as ``on_step(observation, info)`` after the reset and after every step (for
        figures and tests).
    runaway_feature_error_px : float
        Mean centroid error (px) above which a step counts as a runaway step.

    Returns
    -------
    dict
        The indices and statistics of :func:`vs_gym.metrics.summarize` over the tracked steps
        (NaN if none was tracked) and :func:`vs_gym.metrics.noise_free_index_0`, plus
        ``completed`` (every reference was tracked), ``failures``
        (1 if the run failed, else 0), ``failure_reason`` ("" if none: a dot left an image, a
        non-finite action, a numerical error of the agent, or runaway steps), ``steps``,
        ``runaway_steps``, ``clipped_steps``, ``predict_time_s``, ``env_time_s`` (s).

    Notes
    -----
    A non-finite action or a ``LinAlgError``/``FloatingPointError`` raised by the agent ends the
    episode as a failure; any other exception propagates (it is a bug, not a result).
    """
    recorder = EpisodeRecorder(env.unwrapped.n_trajectories)
    started = time.perf_counter()
    observation, info = env.reset(seed=seed)
    env_time = time.perf_counter() - started
    predict_time = 0.0
    recorder.record(observation, info)
    if on_step is not None:
        on_step(observation, info)
    reasons: list[str] = []
    steps = runaway_steps = clipped_steps = 0
    episode_start = True
    terminated = truncated = False
    while not (terminated or truncated):
        started = time.perf_counter()
        try:
            action, _ = agent.predict(observation, episode_start=np.array([episode_start]), deterministic=True)
        except (np.linalg.LinAlgError, FloatingPointError) as error:
            reasons.append(f"agent error at step {steps + 1}: {type(error).__name__}: {error}")
            break
        predict_time += time.perf_counter() - started
        episode_start = False
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if not np.isfinite(action).all():
            reasons.append(f"non-finite action at step {steps + 1}")
            break
        started = time.perf_counter()
        observation, _, terminated, truncated, info = env.step(action)
        env_time += time.perf_counter() - started
        steps += 1
        recorder.record(observation, info)
        if on_step is not None:
            on_step(observation, info)
        clipped_steps += bool(info["step_clipped"])
        runaway_steps += info["feature_error"] > runaway_feature_error_px
        if "termination_reason" in info:
            reasons.append(f"{info['termination_reason']} at step {steps}")
    if runaway_steps:
        steps_text = "1 step" if runaway_steps == 1 else f"{runaway_steps} steps"
        reasons.append(f"runaway: mean centroid error above {runaway_feature_error_px:g} px in {steps_text}")
    try:
        log = recorder.log()
        scores = {**summarize(log), "index_0_noise_free": noise_free_index_0(env.unwrapped.rig, log)}
    except ValueError:  # the episode ended before tracking started
        scores = {"index_0": math.nan, "index_1": math.nan, "index_2": math.nan, "tracking_steps": 0}
        scores["index_0_noise_free"] = math.nan
    completed = scores["tracking_steps"] == env.unwrapped.n_trajectories * env.unwrapped.points_per_trajectory
    return {
        **scores,
        "completed": bool(completed),
        "failures": int(bool(reasons)),
        "failure_reason": "; ".join(reasons),
        "steps": steps,
        "runaway_steps": int(runaway_steps),
        "clipped_steps": int(clipped_steps),
        "predict_time_s": predict_time,
        "env_time_s": env_time,
    }
