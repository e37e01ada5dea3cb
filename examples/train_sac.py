"""Train SAC on the stereo tracking task, then score it beside FUNDMAT and ORACLE.

The default budget (50k env steps, about 3-4 min on one core) shows the pipeline, not the best
result; the 30-minute run of the project's report is ``--timesteps 500000`` (or the CLI:
``vs-gym train --algo sac --time-limit 30 --out DIR``). Scoring uses the paper's setting (5 dots,
50 linked trajectories, noise 0 and 0.5 px) on seeds the training never saw.

    PYTHONPATH=. python examples/train_sac.py
    PYTHONPATH=. python examples/train_sac.py --timesteps 500000 --out /work/rl_runs/sac_example
"""

from __future__ import annotations

import argparse

import torch

from agents.experiments import compare, format_table
from agents.experiments.training import TrainConfig, train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--timesteps", type=int, default=50_000, help="env steps of training")
    parser.add_argument("--out", default="runs/sac_example", help="run directory of the trained model")
    parser.add_argument("--seeds", type=int, nargs="+", default=[100, 101], help="test seeds (not used in training)")
    args = parser.parse_args()
    torch.set_num_threads(1)  # small networks: one thread is fastest, and leaves a core free

    # Training envs use seeds 0 and 1, evaluation envs 1000 and 1001 (TrainConfig defaults).
    path = train(TrainConfig(algo="sac", timesteps=args.timesteps, eval_freq=10_000, out=args.out))
    records = compare(
        agents=[f"SB3:{path / 'model.zip'}", "FUNDMAT", "ORACLE"],
        points=[5],
        noise=[0.0, 0.5],
        seeds=args.seeds,
        trajectories=50,
        jobs=1,
    )
    print(format_table(records))


if __name__ == "__main__":
    main()
