"""Beyond the paper: the estimators under gross detection errors (outliers).

The paper's noisy runs add Gaussian noise only. A real blob detector now and then reports a
centroid far off (a reflection, a partly occluded dot). This script runs the comparison's
harness with :class:`vs_gym.noise.ContaminatedGaussianNoise`: every detection has 0.5 px of
Gaussian noise, and with probability 2% an error of 5 px standard deviation instead. Same
seeds, same references and same noise for every agent (common random numbers).

Run: ``PYTHONPATH=. python examples/outlier_robustness.py`` (about 30 s).
"""

from __future__ import annotations

import argparse
import statistics

import gymnasium as gym

import vs_gym  # noqa: F401  (registers the environments)
from agents.experiments import harness
from vs_gym.noise import ContaminatedGaussianNoise

AGENTS = ("10+REL", "FUNDMAT", "BROYDEN", "RLS", "KALMAN", "ORACLE")


def main(seeds=tuple(range(10)), trajectories: int = 50, outlier_probability: float = 0.02) -> dict:
    """Mean Index 2 and failures per agent over ``seeds``, 5 points; printed as a table."""
    noise = ContaminatedGaussianNoise(inlier_std=0.5, outlier_probability=outlier_probability, outlier_std=5.0)
    results = {}
    for name in AGENTS:
        records = []
        for seed in seeds:
            env = gym.make("vs_gym/StereoTracking-v0", n_points=5, n_trajectories=trajectories, noise_model=noise)
            records.append(harness.run_episode(env, harness.make_agent(name, env, seed=seed), seed))
        results[name] = {
            "index_2": statistics.mean(record["index_2"] for record in records),
            "index_0_noise_free": statistics.mean(record["index_0_noise_free"] for record in records),
            "failures": sum(record["failures"] for record in records),
        }
    print(f"{'agent':<8} {'index 2':>8} {'noise-free index 0':>19} {'failures':>9}")
    for name, result in results.items():
        print(f"{name:<8} {result['index_2']:>8.3f} {result['index_0_noise_free']:>19.1f} {result['failures']:>9}")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="number of seeds (default %(default)s)")
    parser.add_argument("--trajectories", type=int, default=50, help="linked trajectories per run")
    arguments = parser.parse_args()
    main(tuple(range(arguments.seeds)), arguments.trajectories)
