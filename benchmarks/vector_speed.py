"""Steps per second of the native vector env beside CartPoleVectorEnv, the ``sync`` mode and the single env.

Every vector env steps with actions sampled ahead (one batch per step) and autoresets itself;
a "step" below is one env's step (a vector step of N envs counts N). Each measurement is
repeated in interleaved rounds and the best round kept (the most stable statistic on a shared
machine); ratios are against the row named in the ratio column, in the same run: at the large
counts CartPoleVectorEnv at the same env count, at the small ones (``vs-gym compare``'s batches:
two envs with the noise models "0" and "0.5", an episode of 1500 steps) the single env
(``gym.make``, wrappers included) stepped once per env of the batch at every step. A row whose
steps pass the end of a tracking episode (1503 steps) includes the autoresets, whose planning and
teaching (about 3 ms per env) then weigh as much as the steps: x64 runs 3125 steps, two autoresets
of every env; x256 and x1024 run fewer steps than an episode. The tracking env is the default
one (5 points, projected features, no added noise) unless the row says otherwise. Each run is
timed by the wall clock (the headline figures) and by the process's CPU time
(``time.process_time``), which leaves out the time the process waits for a core, so that the CPU
ratio stays meaningful when other jobs load the machine (the load average is printed).

Run: ``PYTHONPATH=. python benchmarks/vector_speed.py`` (``--quick`` for a short run;
``--counts`` and ``--small-counts`` choose the env counts).
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym

import vs_gym  # noqa: F401  (registers the environments)

TRACKING = "vs_gym/StereoTracking-v0"
#: The vector steps of a small-count row: about one tracking episode, as ``vs-gym compare`` runs.
SMALL_STEPS = 1500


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


class SingleEnvs:
    """Single envs (``gym.make``, wrappers included), env ``i`` with the noise model ``noise_models[i]``, stepped
    one after the other: what a vector env of them costs without batching (the small counts' reference)."""

    def __init__(self, noise_models: list[str]):
        self.envs = [gym.make(TRACKING, noise_model=spec) for spec in noise_models]
        self.action_space = gym.vector.utils.batch_space(self.envs[0].action_space, len(self.envs))

    def reset(self, seed: int):
        for index, env in enumerate(self.envs):
            env.reset(seed=seed + index)

    def step(self, actions):
        for env, action in zip(self.envs, actions, strict=True):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()

    def close(self):
        for env in self.envs:
            env.close()


def compare_noise_models(n: int) -> list[str]:
    """``vs-gym compare``'s two noise levels, ``"0"`` and ``"0.5"``, alternating over ``n`` envs."""
    return [("0", "0.5")[index % 2] for index in range(n)]


def cases(counts, small_counts, scale):
    """(name, n_envs, make, vector steps, name of the reference row) of every measurement."""
    rows = []
    for n in small_counts:
        single = f"single env stepped {n} times per step, noise 0 and 0.5 px"
        rows += [
            (single, n, lambda k: SingleEnvs(compare_noise_models(k)), SMALL_STEPS, single),
            (
                f"StereoTracking native x{n}, noise 0 and 0.5 px",
                n,
                lambda k: gym.make_vec(TRACKING, num_envs=k, noise_model=compare_noise_models(k)),
                SMALL_STEPS,
                single,
            ),
        ]
    for n in counts:
        steps = max(20, int(scale * 2_000_000 / n / 10))
        cartpole = f"CartPoleVectorEnv x{n}"
        rows += [
            (cartpole, n, lambda k: gym.make_vec("CartPole-v1", num_envs=k), steps * 4, cartpole),
            (f"StereoTracking native x{n}", n, lambda k: gym.make_vec(TRACKING, num_envs=k), steps, cartpole),
            (
                f"StereoTracking native x{n}, noise 0.5 px",
                n,
                lambda k: gym.make_vec(TRACKING, num_envs=k, noise_std=0.5),
                steps,
                cartpole,
            ),
            (
                f"StereoTracking sync x{n}",
                n,
                lambda k: gym.make_vec(TRACKING, num_envs=k, vectorization_mode="sync"),
                max(4, steps // 20),
                cartpole,
            ),
        ]
    for n in (4, 16):
        steps = max(4, int(scale * 400 / n))
        sync = f"StereoTracking rendered sync x{n}"
        rows.append(
            (
                f"StereoTracking rendered native x{n}",
                n,
                lambda k: gym.make_vec(TRACKING, num_envs=k, feature_mode="rendered"),
                steps,
                sync,
            )
        )
        rows.append(
            (
                sync,
                n,
                lambda k: gym.make_vec(TRACKING, num_envs=k, feature_mode="rendered", vectorization_mode="sync"),
                steps,
                sync,
            )
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (less stable numbers)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds; the best is kept")
    parser.add_argument("--counts", default="64,256,1024", help="env counts against CartPoleVectorEnv, comma-separated")
    parser.add_argument("--small-counts", default="2,8", help="env counts against the single env, comma-separated")
    arguments = parser.parse_args()
    counts = [int(value) for value in arguments.counts.split(",") if value]
    small_counts = [int(value) for value in arguments.small_counts.split(",") if value]
    rows = cases(counts, small_counts, 0.2 if arguments.quick else 1.0)
    best = {name: 0.0 for name, *_ in rows}
    best_cpu = dict(best)
    for _ in range(arguments.rounds):
        for name, n, make, steps, _ in rows:
            rate, cpu_rate = steps_per_second(make, n, steps)
            best[name], best_cpu[name] = max(best[name], rate), max(best_cpu[name], cpu_rate)
    print(f"load average (1, 5, 15 min): {', '.join(f'{value:.2f}' for value in os.getloadavg())}")
    print(f"{'env':<58} {'env steps/s':>12} {'us/vector step':>15} {'ratio':>7} {'CPU ratio':>10}  ratio against")
    for name, n, _, _, reference in rows:
        rate, cpu_rate = best[name], best_cpu[name]
        print(
            f"{name:<58} {rate:>12.0f} {1e6 * n / rate:>15.1f} {rate / best[reference]:>7.3f} "
            f"{cpu_rate / best_cpu[reference]:>10.3f}  {reference}"
        )


if __name__ == "__main__":
    main()
