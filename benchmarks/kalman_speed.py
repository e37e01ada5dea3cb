"""Cost of one update of the Kalman-family estimators (KALMAN, KALMAN-RG, MCKF), single env and batched.

The moves are recorded once from closed-loop runs of ``vs_gym/StereoTracking-v0`` (5 points,
m = 20 features, noise 0.5 px), driven by the KALMAN agent on ``--batch`` envs (seeds
0, 1, ...), so that MCKF iterates as it does in the comparison. Each estimator is then started
from the driving agent's estimate at the first recorded move and fed the same moves: as a
batch of one (env 0; the per-step cost of a single env) and as one batch of all envs (the cost
per env and step). Each figure is the best of ``--rounds`` rounds of the mean over the moves,
next to a 20 x 3 ``numpy.linalg.pinv`` timed in the same rounds (the ratio "x pinv" compares
across machines and loads).

Run: ``PYTHONPATH=. python benchmarks/kalman_speed.py [--batch 64] [--rounds 5]``.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import agents
import vs_gym  # noqa: F401  (registers the environments)
from agents.estimators import KalmanEstimator, Move
from agents.estimators.mckf import MCKFEstimator
from agents.estimators.robust_kalman import RobustKalmanEstimator

#: Recorded steps before this one are the driving agent's exploration.
FIRST_MOVE = 20
ESTIMATORS = {"KALMAN": KalmanEstimator, "KALMAN-RG": RobustKalmanEstimator, "MCKF": MCKFEstimator}


def record(n_envs: int, n_trajectories: int) -> tuple[np.ndarray, list[Move]]:
    """The driving agent's estimates at step FIRST_MOVE (n_envs, m, n) and the batched moves after it."""
    vector = gym.vector.SyncVectorEnv(
        [
            lambda: gym.make("vs_gym/StereoTracking-v0", n_points=5, noise_std=0.5, n_trajectories=n_trajectories)
            for _ in range(n_envs)
        ]
    )
    agent = agents.make("KALMAN", context=agents.AgentContext.from_env(vector, seed=0))
    observation, _ = vector.reset(seed=list(range(n_envs)))
    start = np.ones(n_envs, bool)
    observations, start_jacobian = [], None
    # Every env's episode has the same length: stop before the vector env's autoreset.
    for step in range(vector.envs[0].unwrapped.episode_length):
        actions, _ = agent.predict(observation, episode_start=start)
        start = np.zeros(n_envs, bool)
        if step == FIRST_MOVE:
            start_jacobian = np.stack(agent.jacobian_estimates())
        if step >= FIRST_MOVE:
            observations.append((observation["joints"].copy(), observation["features"].copy()))
        observation, *_ = vector.step(actions)
    vector.close()
    moves = [
        Move.between(q0, s0, q1, s1) for (q0, s0), (q1, s1) in zip(observations[:-1], observations[1:], strict=True)
    ]
    return start_jacobian, moves


def update_us(estimator_class, jacobian: np.ndarray, moves: list[Move]) -> float:
    """Mean wall time of one ``update`` over ``moves`` (us), the estimator started from ``jacobian``."""
    estimator = estimator_class(feature_noise_std=0.5)
    estimator.initialize(jacobian, [])
    begin = time.perf_counter_ns()
    for move in moves:
        estimator.update(move)
    return (time.perf_counter_ns() - begin) / 1000.0 / len(moves)


def pinv_us(repeats: int = 2000) -> float:
    """Mean time of one 20 x 3 pseudo-inverse (us)."""
    matrix = np.random.default_rng(0).normal(size=(20, 3))
    begin = time.perf_counter_ns()
    for _ in range(repeats):
        np.linalg.pinv(matrix)
    return (time.perf_counter_ns() - begin) / 1000.0 / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64, help="envs of the batched column")
    parser.add_argument("--trajectories", type=int, default=3, help="trajectories per run (30 steps each)")
    parser.add_argument("--rounds", type=int, default=5, help="rounds; the best of each figure is kept")
    args = parser.parse_args()
    jacobian, moves = record(args.batch, args.trajectories)
    single = [Move(*(value[:1] for value in move.__dict__.values())) for move in moves]
    best = {key: np.inf for key in ["pinv"] + [f"{name} {kind}" for name in ESTIMATORS for kind in ("1", "N")]}
    for _ in range(args.rounds):  # interleaved, so that a burst of load hits every figure alike
        best["pinv"] = min(best["pinv"], pinv_us())
        for name, estimator_class in ESTIMATORS.items():
            best[f"{name} 1"] = min(best[f"{name} 1"], update_us(estimator_class, jacobian[:1], single))
            batch_cost = update_us(estimator_class, jacobian, moves) / args.batch
            best[f"{name} N"] = min(best[f"{name} N"], batch_cost)
    reference = best["pinv"]
    print(f"{len(moves)} moves; reference: 20x3 numpy.linalg.pinv = {reference:.1f} us (best of {args.rounds})")
    print(f"{'estimator':<10} {'single us':>10} {'x pinv':>7} {f'N={args.batch} us/env':>14} {'x pinv':>7}")
    for name in ESTIMATORS:
        one, many = best[f"{name} 1"], best[f"{name} N"]
        print(f"{name:<10} {one:>10.1f} {one / reference:>7.2f} {many:>14.2f} {many / reference:>7.3f}")


if __name__ == "__main__":
    main()
