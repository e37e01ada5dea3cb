"""Steps per second of the vs-gym environments beside Gymnasium's Pendulum-v1, in the same run.

Every env is built with ``gym.make`` (so with Gymnasium's default wrappers), its actions are
sampled ahead, and episodes are reset when they end (the reset cost is included). Each
measurement is repeated in interleaved rounds and the best round is kept, which is the most
stable statistic on a shared machine; the ratio is against Pendulum-v1 in the same round set.
Each run is timed twice: by the wall clock (the headline figures) and by the process's CPU
time (``time.process_time``), which leaves out the time the process waits for a core, so
that the CPU ratio stays meaningful when other jobs load the machine (the load average is
printed). The rendered mode's detection error against the exact centroids is printed too.

Run: ``PYTHONPATH=. python benchmarks/env_speed.py`` (``--quick`` for a short run).
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym

import vs_gym  # noqa: F401  (registers the environments)
from vs_gym.rendered import measure_detection_error


def steps_per_second(env_id: str, n_steps: int, seed: int = 0, **kwargs) -> tuple[float, float]:
    """Steps per second of ``env_id`` over ``n_steps`` steps with actions sampled ahead: by wall clock, by CPU time."""
    env = gym.make(env_id, **kwargs)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(n_steps)]
    start, start_cpu = time.perf_counter(), time.process_time()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    elapsed, elapsed_cpu = time.perf_counter() - start, time.process_time() - start_cpu
    env.close()
    return n_steps / elapsed, n_steps / elapsed_cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (less stable numbers)")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds; the best is kept")
    arguments = parser.parse_args()
    scale = 0.2 if arguments.quick else 1.0
    cases = [
        ("Pendulum-v1", "Pendulum-v1", int(60000 * scale), {}),
        ("StereoTracking-v0 projected, 5 points", "vs_gym/StereoTracking-v0", int(60000 * scale), {"n_points": 5}),
        (
            "StereoTracking-v0 projected, 5 points, noise 0.5 px",
            "vs_gym/StereoTracking-v0",
            int(60000 * scale),
            {"n_points": 5, "noise_std": 0.5},
        ),
        ("StereoPositioning-v0 projected, 5 points", "vs_gym/StereoPositioning-v0", int(60000 * scale), {}),
        (
            "StereoTracking-v0 rendered, 5 points",
            "vs_gym/StereoTracking-v0",
            int(4000 * scale),
            {"n_points": 5, "feature_mode": "rendered"},
        ),
    ]
    best = {name: 0.0 for name, *_ in cases}
    best_cpu = dict(best)
    for _ in range(arguments.rounds):
        for name, env_id, n_steps, kwargs in cases:
            rate, cpu_rate = steps_per_second(env_id, n_steps, **kwargs)
            best[name], best_cpu[name] = max(best[name], rate), max(best_cpu[name], cpu_rate)
    reference, cpu_reference = best["Pendulum-v1"], best_cpu["Pendulum-v1"]
    print(f"load average (1, 5, 15 min): {', '.join(f'{value:.2f}' for value in os.getloadavg())}")
    print(
        f"{'environment':<52} {'steps/s':>10} {'us/step':>9} {'x Pendulum-v1':>14} {'CPU us/step':>12} {'x (CPU)':>8}"
    )
    for name, *_ in cases:
        rate, cpu_rate = best[name], best_cpu[name]
        print(
            f"{name:<52} {rate:>10.0f} {1e6 / rate:>9.1f} {rate / reference:>14.2f} "
            f"{1e6 / cpu_rate:>12.1f} {cpu_rate / cpu_reference:>8.2f}"
        )
    sensor = gym.make("vs_gym/StereoTracking-v0", feature_mode="rendered").unwrapped.sensor
    error = measure_detection_error(sensor, n_poses=int(500 * scale) or 1, seed=0)
    print(
        f"rendered detection error vs exact centroids over {error.n_detections} dots: "
        f"RMS {error.rms_distance_px:.3f} px (distance), {error.rms_coordinate_px:.3f} px (per coordinate), "
        f"max {error.max_distance_px:.3f} px; perspective bias left out by the projected mode: "
        f"RMS {error.rms_perspective_bias_px:.3f} px"
    )


if __name__ == "__main__":
    main()
