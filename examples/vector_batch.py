"""Many rigs at once: the native vector env stepped by one batched agent.

``gym.make_vec("vs_gym/StereoTracking-v0", num_envs=N)`` steps N rigs as numpy arrays, and a
classical agent built for it (``agents.make(name, env=envs)``) holds one estimator state per env
(``J`` of shape ``(N, m, 3)``) and acts on all of them in one call. Env ``i`` reset with seed
``s + i`` is exactly the single env reset with seed ``s + i`` (tested, for every noise model), and
the batched agent gives each env the action a single agent would (tested to 1e-9), so this is N
independent runs at the cost of far fewer Python calls.

Gymnasium 1.x autoresets on the next step: the step after an env's episode ends returns its reset
observation (the action of that step is ignored), so the agent is told an episode starts one
step after the env reported its end.

Run: ``python examples/vector_batch.py [--envs 64] [--agent KALMAN] [--noise 0.5] [--trajectories 5]``.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import agents
import vs_gym  # noqa: F401  (registers the environments)


def main(n_envs: int = 64, agent_name: str = "KALMAN", noise_std: float = 0.5, n_trajectories: int = 5, seed: int = 0):
    """Run one episode in each of ``n_envs`` envs with one batched agent; print and return a summary.

    Parameters
    ----------
    n_envs : int
        Envs stepped together (>= 1).
    agent_name : str
        Any classical agent spec (``agents.available()``).
    noise_std : float
        Added Gaussian noise on the measured centroids (px).
    n_trajectories : int
        Linked trajectories per episode.
    seed : int
        Env ``i`` is seeded ``seed + i``.

    Returns
    -------
    dict
        ``mean_error_px``: each env's mean centroid error over its episode (px), shape
        ``(n_envs,)``; ``steps``: each env's episode length; ``env_steps_per_second``.
    """
    envs = gym.make_vec("vs_gym/StereoTracking-v0", num_envs=n_envs, noise_std=noise_std, n_trajectories=n_trajectories)
    agent = agents.make(agent_name, env=envs)
    observation, _ = envs.reset(seed=seed)
    episode_start = np.ones(n_envs, dtype=bool)
    resetting = np.zeros(n_envs, dtype=bool)  # the env's next step is its autoreset
    error_sum, steps = np.zeros(n_envs), np.zeros(n_envs, dtype=int)
    running = np.ones(n_envs, dtype=bool)  # still in its first episode
    start = time.perf_counter()
    while running.any():
        actions, _ = agent.predict(observation, episode_start=episode_start)
        observation, reward, terminated, truncated, _ = envs.step(actions)
        error_sum[running] -= reward[running]  # the reward is minus the mean centroid error (px)
        steps[running] += 1
        ended = terminated | truncated
        running &= ~ended
        # Next-step autoreset: an env that ended returns its reset observation one step later.
        episode_start, resetting = resetting, ended
    elapsed = time.perf_counter() - start
    envs.close()
    mean_error = error_sum / steps
    print(f"{agent_name} on {n_envs} envs, noise {noise_std:g} px, {n_trajectories} trajectories each")
    print(f"mean centroid error per env: median {np.median(mean_error):.2f} px, worst {mean_error.max():.2f} px")
    print(f"{steps.sum():,} env steps in {elapsed:.2f} s ({steps.sum() / elapsed:,.0f} env steps/s, agent included)")
    return {"mean_error_px": mean_error, "steps": steps, "env_steps_per_second": steps.sum() / elapsed}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=64, help="envs stepped together (default 64)")
    parser.add_argument("--agent", default="KALMAN", help="classical agent spec (default KALMAN)")
    parser.add_argument("--noise", type=float, default=0.5, help="added noise, px (default 0.5)")
    parser.add_argument("--trajectories", type=int, default=5, help="trajectories per episode (default 5)")
    arguments = parser.parse_args()
    main(arguments.envs, arguments.agent, arguments.noise, arguments.trajectories)
