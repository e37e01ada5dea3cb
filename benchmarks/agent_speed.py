"""Cost of one control step of every agent: ``ServoAgent.predict``, single env and per env in a batch.

Each agent of :func:`agents.available` (FIXED and ORACLE included) tracks a short run of
``vs_gym/StereoTracking-v0`` (5 points, noise 0.5 px), built the one-line way,
``agents.make(name, env=env)``; every ``predict`` call is timed (wall clock), and the median and
the 95th percentile are taken over the calls made after the move history holds at least ten
moves (steady state: FUNDMAT and 10+REL solve over ten moves).

Batched columns: the same agent drives the native vector env of N envs (``gym.make_vec``, ``--batch``;
by default N = 2, the batch of a one-seed ``vs-gym compare`` cell (noise 0 and 0.5 px), and N = 40,
a 20-seed cell's) as one batch, its context built from the vector env; each batched ``predict`` is
timed and divided by N: the cost per env and step (median and 95th percentile).

The reference is one 20 x 3 pseudo-inverse (``numpy.linalg.pinv``, median of 2,000), timed in
the same run, so the ratios can be compared across machines and loads. On a shared machine the
run is made of ``--rounds`` interleaved rounds (the reference, then every agent, single and
batched, in each round), and every figure is the best (lowest) of the rounds: load only ever
adds time. The load average is printed at the start and at the end.

Goals (single env, median): FUNDMAT, MCKF and the robust estimators at most 2 ms per step, every
other agent at most 100 us.

Run: ``PYTHONPATH=. python benchmarks/agent_speed.py [--trajectories 5] [--batch 2 40] [--rounds 3]``.
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np

import agents
import vs_gym  # noqa: F401  (registers the environments)

#: Per-agent goals (us per control step, median): the agents whose name contains one of these
#: (FUNDMAT and its robust variant, MCKF, RANSAC, the Huber/Cauchy estimators) get 2 ms.
GOALS_US = {name: 2000.0 for name in ("FUNDMAT", "MCKF", "RANSAC", "HUBER", "CAUCHY")}
DEFAULT_GOAL_US = 100.0
#: Calls before this index are warm-up and exploration (history not yet full).
STEADY_FROM = 20
#: The env of every run: 5 points, 0.5 px of added noise.
ENV_OPTIONS = {"n_points": 5, "noise_std": 0.5}


def step_costs_us(name: str, n_trajectories: int, seed: int = 0) -> np.ndarray:
    """Wall time of each steady-state ``predict`` call of agent ``name`` on one env (us)."""
    env = gym.make("vs_gym/StereoTracking-v0", n_trajectories=n_trajectories, **ENV_OPTIONS)
    agent = agents.make(name, env=env)
    observation, _ = env.reset(seed=seed)
    costs = []
    start = np.array([True])
    done = False
    while not done:
        begin = time.perf_counter_ns()
        action, _ = agent.predict(observation, episode_start=start)
        costs.append(time.perf_counter_ns() - begin)
        start = np.array([False])
        observation, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
    env.close()
    return np.array(costs[STEADY_FROM:]) / 1000.0


def batched_costs_us(name: str, n_envs: int, n_trajectories: int, seed: int = 0) -> np.ndarray:
    """Wall time per env of each steady-state batched ``predict`` of agent ``name`` on ``n_envs`` envs (us)."""
    vector = gym.make_vec("vs_gym/StereoTracking-v0", num_envs=n_envs, n_trajectories=n_trajectories, **ENV_OPTIONS)
    agent = agents.make(name, env=vector)
    observation, _ = vector.reset(seed=seed)
    start = np.ones(n_envs, bool)
    costs = []
    done = False
    while not done:  # every env's episode has the same length: stop before the vector env's autoreset
        begin = time.perf_counter_ns()
        actions, _ = agent.predict(observation, episode_start=start)
        costs.append(time.perf_counter_ns() - begin)
        start = np.zeros(n_envs, bool)
        observation, _, terminated, truncated, _ = vector.step(actions)
        done = bool(np.any(terminated | truncated))
    vector.close()
    return np.array(costs[STEADY_FROM:]) / 1000.0 / n_envs


def reference_us(repeats: int = 2000) -> float:
    """Median time of one 20 x 3 pseudo-inverse (us)."""
    matrix = np.random.default_rng(0).normal(size=(20, 3))
    costs = []
    for _ in range(repeats):
        begin = time.perf_counter_ns()
        np.linalg.pinv(matrix)
        costs.append(time.perf_counter_ns() - begin)
    return float(np.median(costs)) / 1000.0


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, as ``uptime`` prints them."""
    return ", ".join(f"{value:.2f}" for value in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trajectories", type=int, default=5, help="trajectories per run (30 steps each)")
    parser.add_argument("--batch", type=int, nargs="*", default=[2, 40], help="batch sizes of the batched columns")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds; each figure is the best of them")
    parser.add_argument("--agents", default=",".join(agents.available()), help="comma-separated agent specs")
    args = parser.parse_args()
    names = [name for name in args.agents.split(",") if name]
    print(f"load average at start: {load_average()}", flush=True)
    references = []
    single = {name: [] for name in names}
    batched = {(name, count): [] for name in names for count in args.batch}
    for _ in range(args.rounds):
        references.append(reference_us())
        for name in names:
            costs = step_costs_us(name, args.trajectories)
            single[name].append((np.median(costs), np.percentile(costs, 95)))
            for count in args.batch:
                costs = batched_costs_us(name, count, args.trajectories)
                batched[name, count].append((np.median(costs), np.percentile(costs, 95)))
    reference = min(references)
    print(
        f"reference: 20x3 numpy.linalg.pinv = {reference:.1f} us (median; best of {args.rounds} rounds, "
        f"rounds {', '.join(f'{value:.1f}' for value in references)})"
    )
    batch_header = "".join(f" {f'N={count} med':>10} {'p95':>7}" for count in args.batch)
    print(f"{'agent':<13} {'median us':>10} {'p95 us':>8} {'x pinv':>7} {'goal us':>8}  met{batch_header}  (us/env)")
    for name in names:
        median = min(value[0] for value in single[name])
        p95 = min(value[1] for value in single[name])
        goal = next((value for key, value in GOALS_US.items() if key in name), DEFAULT_GOAL_US)
        columns = "".join(
            f" {min(v[0] for v in batched[name, n]):>10.1f} {min(v[1] for v in batched[name, n]):>7.1f}"
            for n in args.batch
        )
        print(
            f"{name:<13} {median:>10.1f} {p95:>8.1f} {median / reference:>7.2f} {goal:>8.0f}  "
            f"{'yes' if median <= goal else 'NO ':<3}{columns}",
            flush=True,
        )
    print(f"load average at end: {load_average()}")


if __name__ == "__main__":
    main()
