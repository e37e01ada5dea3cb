"""Steps per second of the native vector env beside Gymnasium's CartPoleVectorEnv and the ``sync`` mode, in one run.

Every vector env steps with actions sampled ahead (one batch per step) and autoresets itself;
a "step" below is one env's step (a vector step of N envs counts N). Each measurement is
repeated in interleaved rounds and the best round kept (the most stable statistic on a shared
machine); ratios are against CartPoleVectorEnv at the same env count in the same run. The
tracking env is the default one (5 points, projected features, no added noise) unless the row
says otherwise. Each run is timed by the wall clock (the headline figures) and by the process's
CPU time (``time.process_time``), which leaves out the time the process waits for a core, so
that the CPU ratio stays meaningful when other jobs load the machine (the load average is
printed).

Run: ``PYTHONPATH=. python benchmarks/vector_speed.py`` (``--quick`` for a short run).
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np

import vs_gym  # noqa: F401  (registers the environments)

TRACKING = "vs_gym/StereoTracking-v0"


def steps_per_second(make, n_envs: int, vector_steps: int, seed: int = 0) -> tuple[float, float]:
    """Env steps per second of ``make(n_envs)`` over ``vector_steps`` vector steps: by wall clock, by CPU time."""
    envs = make(n_envs)
    envs.reset(seed=seed)
    envs.action_space.seed(seed)
    actions = [envs.action_space.sample() for _ in range(min(vector_steps, 64))]
    start, start_cpu = time.perf_counter(), time.process_time()
    for step in range(vector_steps):
        envs.step(actions[step % len(actions)])
    elapsed, elapsed_cpu = time.perf_counter() - start, time.process_time() - start_cpu
    envs.close()
    return n_envs * vector_steps / elapsed, n_envs * vector_steps / elapsed_cpu


def cases(counts, scale):
    """(name, n_envs, make, vector steps) of every measurement."""
    rows = []
    for n in counts:
        steps = max(20, int(scale * 2_000_000 / n / 10))
        rows += [
            (f"CartPoleVectorEnv x{n}", n, lambda k: gym.make_vec("CartPole-v1", num_envs=k), steps * 4),
            (f"StereoTracking native x{n}", n, lambda k: gym.make_vec(TRACKING, num_envs=k), steps),
            (
                f"StereoTracking native x{n}, noise 0.5 px",
                n,
                lambda k: gym.make_vec(TRACKING, num_envs=k, noise_std=0.5),
                steps,
            ),
            (
                f"StereoTracking sync x{n}",
                n,
                lambda k: gym.make_vec(TRACKING, num_envs=k, vectorization_mode="sync"),
                max(4, steps // 20),
            ),
        ]
    for n in (4, 16):
        rows.append(
            (
                f"StereoTracking rendered native x{n}",
                n,
                lambda k: gym.make_vec(TRACKING, num_envs=k, feature_mode="rendered"),
                max(4, int(scale * 400 / n)),
            )
        )
        rows.append(
            (
                f"StereoTracking rendered sync x{n}",
                n,
                lambda k: gym.make_vec(TRACKING, num_envs=k, feature_mode="rendered", vectorization_mode="sync"),
                max(4, int(scale * 400 / n)),
            )
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (less stable numbers)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds; the best is kept")
    parser.add_argument("--counts", default="64,256,1024", help="env counts, comma-separated")
    arguments = parser.parse_args()
    counts = [int(value) for value in arguments.counts.split(",")]
    rows = cases(counts, 0.2 if arguments.quick else 1.0)
    best = {name: 0.0 for name, *_ in rows}
    best_cpu = dict(best)
    for _ in range(arguments.rounds):
        for name, n, make, steps in rows:
            rate, cpu_rate = steps_per_second(make, n, steps)
            best[name], best_cpu[name] = max(best[name], rate), max(best_cpu[name], cpu_rate)
    print(f"load average (1, 5, 15 min): {', '.join(f'{value:.2f}' for value in os.getloadavg())}")
    print(f"{'vector env':<46} {'env steps/s':>12} {'x CartPoleVectorEnv':>20} {'CPU steps/s':>12} {'x (CPU)':>8}")
    for name, n, *_ in rows:
        cartpole, cartpole_cpu = (
            best.get(f"CartPoleVectorEnv x{n}", np.nan),
            best_cpu.get(f"CartPoleVectorEnv x{n}", np.nan),
        )
        ratio = best[name] / cartpole if cartpole == cartpole else np.nan
        cpu_ratio = best_cpu[name] / cartpole_cpu if cartpole_cpu == cartpole_cpu else np.nan
        print(f"{name:<46} {best[name]:>12.0f} {ratio:>20.3f} {best_cpu[name]:>12.0f} {cpu_ratio:>8.3f}")


if __name__ == "__main__":
    main()
