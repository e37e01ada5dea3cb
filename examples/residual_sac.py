"""Train a residual SAC on a classical controller, score it beside its base, and print paired differences.

The residual policy corrects the base's step (``agents.residual``); it starts exactly at the
base (a zero residual) and is scored under the paper's protocol (5 dots, 50 linked
trajectories, noise 0 and 0.5 px) on seeds that neither training nor its evaluation used. The
paired difference of Index 2 (residual - base, residual - FUNDMAT, same seed and noise) comes
with a 95% Student-t interval over the seeds. The default budget shows the pipeline; the
report's run (docs/rl.md) is the CLI with ``--time-limit 30``.

    python examples/residual_sac.py --out runs/residual_example
    python examples/residual_sac.py --score-only --out /work/rl_runs/residual_sac_kalman
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, fields

import numpy as np
import torch

from agents.experiments import compare, format_table
from agents.experiments.training import TrainConfig, TrainingInterrupted, train


@dataclass
class Args:
    """Everything the example depends on (each field is a command-line option)."""

    base: str = "KALMAN"  # the classical controller the residual corrects (best on tuning seeds 1000-1003)
    timesteps: int = 20_000  # env steps of training
    out: str = "runs/residual_example"  # run directory (must be new unless --score-only)
    seed: int = 2000  # training envs 2000, 2001; evaluation during training 3000, 3001
    eval_freq: int = 5_000  # env steps between evaluations (a learning-curve point each)
    test_seeds: str = "200,201,202,203,204"  # scoring seeds, disjoint from the above
    trajectories: int = 50  # linked trajectories per scoring run (the paper's 50)
    score_only: bool = False  # score the run in --out without training


def paired_difference(records, agent: str, reference: str, noise, index: str = "index_2") -> dict:
    """Mean and 95% Student-t half-width of ``index(agent) - index(reference)`` over the paired seeds.

    Returns ``{"mean", "half_width", "n", "better"}`` (``better``: seeds where the agent is lower).
    """
    from scipy import stats

    def by_seed(name):
        return {r["seed"]: r[index] for r in records if r["agent"] == name and float(r["noise"]) == float(noise)}

    ours, theirs = by_seed(agent), by_seed(reference)
    seeds = sorted(set(ours) & set(theirs))
    differences = np.array([ours[seed] - theirs[seed] for seed in seeds], dtype=float)
    n = len(differences)
    half = stats.t.ppf(0.975, n - 1) * differences.std(ddof=1) / math.sqrt(n) if n > 1 else math.nan
    better = int((differences < 0).sum())
    return {"mean": float(differences.mean()), "half_width": float(half), "n": n, "better": better}


def residual_sizes(path, seed=200, noise=0.5, trajectories=10, points=5, saturated=0.95) -> dict:
    """How large a residual run's corrections are on one scoring episode (the scoring seeds' first by default).

    ``r`` is the policy's output in [-1, 1] (the applied correction is ``scale * r`` of the joint
    step limit), recorded at every step of the episode from ``env.reset(seed=seed)``.

    Returns
    -------
    dict
        ``mean_abs`` (mean of ``|r|`` over steps and joints), ``rms``, ``saturated`` (share of
        entries with ``|r| > saturated``), ``steps``.
    """
    from agents.experiments import harness

    env = harness.make_env(points, str(noise), n_trajectories=trajectories)
    agent = harness.make_agent(f"SB3:{path}", env, seed=seed)
    outputs, predict = [], agent.model.predict

    def recording(observation, **options):
        action, state = predict(observation, **options)
        outputs.append(np.array(action, dtype=float).reshape(-1))
        return action, state

    agent.model.predict = recording
    harness.run_episode(env, agent, seed=seed)
    values = np.concatenate(outputs)
    return {
        "mean_abs": float(np.abs(values).mean()),
        "rms": float(np.sqrt(np.mean(values**2))),
        "saturated": float(np.mean(np.abs(values) > saturated)),
        "steps": len(outputs),
    }


def main(args: Args, hyperparams: dict | None = None) -> list[dict]:
    """Train (unless ``score_only``), compare, print the table and the paired differences."""
    torch.set_num_threads(1)
    path = args.out
    if not args.score_only:
        config = TrainConfig(
            algo="sac", residual_on=args.base, timesteps=args.timesteps, seed=args.seed, eval_seed=args.seed + 1000,
            eval_freq=args.eval_freq, out=args.out, hyperparams={"learning_starts": 2000, **(hyperparams or {})},
        )  # fmt: skip
        try:
            path = str(train(config))
        except TrainingInterrupted as interrupted:  # Ctrl-C: the run so far is saved; score it
            path = str(interrupted.path)
    residual = f"SB3:{path}"
    records = compare(
        agents=[residual, args.base, "FUNDMAT"],
        points=[5],
        noise=[0.0, 0.5],
        seeds=[int(seed) for seed in args.test_seeds.split(",")],
        trajectories=args.trajectories,
        jobs=1,
    )
    print(format_table(records))
    name = next(record["agent"] for record in records if record["agent"] not in (args.base, "FUNDMAT"))
    for noise in (0.0, 0.5):
        for reference in (args.base, "FUNDMAT"):
            result = paired_difference(records, name, reference, noise)
            print(
                f"noise {noise:g} px: Index 2 {name} - {reference} = {result['mean']:+.4f} "
                f"+- {result['half_width']:.4f} (95%, {result['n']} seeds; lower on {result['better']})"
            )
    sizes = residual_sizes(path, seed=int(args.test_seeds.split(",")[0]), trajectories=args.trajectories)
    print(
        f"residual size on seed {args.test_seeds.split(',')[0]}, 0.5 px ({sizes['steps']} steps): mean |r| "
        f"{sizes['mean_abs']:.3f}, rms {sizes['rms']:.3f}, |r| > 0.95 in {100 * sizes['saturated']:.0f}% of entries"
    )
    return records


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for field in fields(Args):
        if isinstance(field.default, bool):
            parser.add_argument(f"--{field.name.replace('_', '-')}", action="store_true")
        else:
            parser.add_argument(f"--{field.name.replace('_', '-')}", type=type(field.default), default=field.default)
    main(Args(**vars(parser.parse_args())))
