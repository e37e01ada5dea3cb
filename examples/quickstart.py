"""Quickstart: one tracking episode with a simple controller that knows the true image Jacobian.

The controller is the textbook image-based visual-servoing law with the simulator's true
Jacobian (privileged, ``env.unwrapped.true_jacobian``, the upper bound an estimator could
reach): the joint step that best moves the measured dots onto the desired ones,
``dq = pinv(J) (s_desired - s)``, normalised by the stage's per-period limit. The paper's
indices of the episode are computed with :mod:`vs_gym.metrics`.

Run: ``PYTHONPATH=. python examples/quickstart.py`` (a few seconds).
"""

import gymnasium as gym
import numpy as np

import vs_gym  # noqa: F401  (registers the environments)
from vs_gym.metrics import EpisodeRecorder, summarize


def main(seed: int = 0) -> dict:
    env = gym.make("vs_gym/StereoTracking-v0", n_points=5, noise_std=0.5)
    recorder = EpisodeRecorder(env.unwrapped.n_trajectories)
    observation, info = env.reset(seed=seed)
    recorder.record(observation, info)
    terminated = truncated = False
    while not (terminated or truncated):
        jacobian = env.unwrapped.true_jacobian()
        joint_step = np.linalg.lstsq(jacobian, observation["desired"] - observation["features"], rcond=None)[0]
        action = np.clip(joint_step / env.unwrapped.joint_step_limit, -1.0, 1.0).astype(np.float32)
        observation, reward, terminated, truncated, info = env.step(action)
        recorder.record(observation, info)
    summary = summarize(recorder.log())
    for name, value in summary.items():
        print(f"{name:>26}: {value:.4g}")
    return summary


if __name__ == "__main__":
    main()
