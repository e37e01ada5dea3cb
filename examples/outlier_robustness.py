"""Beyond the paper: the estimators under gross detection errors (outliers).

The paper's noisy runs add Gaussian noise only. A real blob detector now and then reports a
centroid far off (a reflection, a partly occluded dot). This script runs the comparison with the
noise model ``contaminated(p=...,outlier=5)`` of :func:`vs_gym.noise.make_noise`: every
detection has 0.5 px of Gaussian noise, and with probability ``p`` it is also displaced by
5 px in a random direction. Same seeds, same references and same noise for every agent (common
random numbers), under the paper's protocol (references taught without the added noise).

The same study from the command line::

    vs-gym compare --agents 10+REL,FUNDMAT,BROYDEN,RLS,KALMAN,ORACLE --points 5 \\
        --noise "contaminated(p=0.02,outlier=5)" --seeds 10

Run: ``PYTHONPATH=. python examples/outlier_robustness.py`` (about 10 s on 2 cores).
"""

from __future__ import annotations

import argparse
import math
import statistics

from agents.experiments import compare

AGENTS = ("10+REL", "FUNDMAT", "BROYDEN", "RLS", "KALMAN", "ORACLE")


def main(seeds=tuple(range(10)), trajectories: int = 50, outlier_probability: float = 0.02) -> dict:
    """Mean Index 2, noise-free Index 0 and failures per agent over ``seeds``, 5 points; printed."""
    noise = f"contaminated(p={outlier_probability:g},outlier=5)"
    records = compare(agents=AGENTS, points=[5], noise=[noise], seeds=list(seeds), trajectories=trajectories)
    results = {}
    for name in AGENTS:
        runs = [record for record in records if record["agent"] == name]
        completed = [record for record in runs if record["completed"]] or [{"index_2": math.nan}]
        results[name] = {
            "index_2": statistics.mean(record["index_2"] for record in completed),
            "index_0_noise_free": statistics.mean(record.get("index_0_noise_free", math.nan) for record in completed),
            "failures": sum(record["failures"] for record in runs),
        }
    print(f"noise {noise}, {len(records) // len(AGENTS)} seed(s)")
    print(f"{'agent':<8} {'index 2':>8} {'noise-free index 0':>19} {'failures':>9}")
    for name, result in results.items():
        print(f"{name:<8} {result['index_2']:>8.3f} {result['index_0_noise_free']:>19.1f} {result['failures']:>9}")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="number of seeds (default %(default)s)")
    parser.add_argument("--trajectories", type=int, default=50, help="linked trajectories per run")
    parser.add_argument("--outlier-probability", type=float, default=0.02, help="p of a displaced detection")
    arguments = parser.parse_args()
    main(tuple(range(arguments.seeds)), arguments.trajectories, arguments.outlier_probability)
