"""Env steps per second of ``vs-gym train --algo ppo --n-envs N``: native vector env against ``DummyVecEnv``.

``vs-gym train`` steps on-policy learners (PPO) on the native vector env behind
:class:`agents.experiments.vec_env.ServoingVecEnv`; before the scale issue it stepped SB3's
``DummyVecEnv`` of ``N`` single envs, which is still the path of off-policy and residual runs
and serves here as the reference, measured in the same run. Both are built by
:func:`agents.experiments.training.make_vec_env` with the run's own normalisation, so the two
columns time the same observations, rewards and episode records (a test checks they agree env
for env). Two measurements per path, in interleaved rounds, best round kept:

- **env only**: vector steps of sampled actions through ``VecNormalize`` (what the rollouts
  cost without the network);
- **PPO end to end**: ``model.learn`` over whole rollouts (``n_steps`` steps of ``N`` envs each,
  then ``n_epochs`` of gradient steps on them), the hyperparameters of ``ppo.yml`` with ``N``
  envs, one torch thread as ``vs-gym train`` sets it.

Run: ``PYTHONPATH=. python benchmarks/train_speed.py [--n-envs 64] [--rounds 3] [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def build(native: bool, n_envs: int, n_steps: int):
    """The training venv and PPO's hyperparameters of ``vs-gym train --algo ppo --n-envs n_envs``."""
    from agents.experiments.training import TrainConfig, check_config, make_vec_env

    config = TrainConfig(algo="ppo", n_envs=n_envs, out="unused", hyperparams={"n_steps": n_steps})
    params = dict(check_config(config))
    for key in ("n_timesteps", "env_wrapper", "n_envs"):
        params.pop(key, None)
    normalize = dict(params.pop("normalize"))
    normalize.setdefault("gamma", params["gamma"])
    venv = make_vec_env(config, n_envs, 0, config.n_trajectories, normalize, training=True, native=native)
    return venv, params


def env_steps_per_second(native: bool, n_envs: int, vector_steps: int) -> float:
    """Env steps/s of sampled actions through the run's ``VecNormalize``."""
    venv, _ = build(native, n_envs, 64)
    venv.reset()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(32, n_envs) + venv.action_space.shape).astype(np.float32)
    start = time.perf_counter()
    for step in range(vector_steps):
        venv.step(actions[step % len(actions)])
    elapsed = time.perf_counter() - start
    venv.close()
    return n_envs * vector_steps / elapsed


def ppo_steps_per_second(native: bool, n_envs: int, n_steps: int, rollouts: int) -> float:
    """Env steps/s of PPO's ``learn`` over ``rollouts`` whole rollouts (collection and updates)."""
    import torch

    from agents.experiments.training import build_model

    torch.set_num_threads(1)
    venv, params = build(native, n_envs, n_steps)
    model = build_model("ppo", params, venv, 0)
    model.learn(total_timesteps=n_envs * n_steps)  # warm-up rollout: allocations, first compile paths
    timesteps = rollouts * n_envs * n_steps
    start = time.perf_counter()
    model.learn(total_timesteps=timesteps, reset_num_timesteps=False)
    elapsed = time.perf_counter() - start
    venv.close()
    return timesteps / elapsed


def main() -> None:
    """Print env-only and PPO end-to-end steps/s of both paths and their ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-envs", type=int, default=64, help="training envs (default 64)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds, best kept (default 3)")
    parser.add_argument("--quick", action="store_true", help="short measurements (a smoke run)")
    args = parser.parse_args()
    if args.n_envs < 1 or args.rounds < 1:
        raise ValueError(f"--n-envs and --rounds must be >= 1, got {args.n_envs} and {args.rounds}")
    n_steps, rollouts, vector_steps = (16, 1, 50) if args.quick else (64, 2, 400)
    best = {}
    for _ in range(args.rounds):
        for native in (False, True):
            measured = {
                "env": env_steps_per_second(native, args.n_envs, vector_steps),
                "ppo": ppo_steps_per_second(native, args.n_envs, n_steps, rollouts),
            }
            for kind, value in measured.items():
                best[native, kind] = max(best.get((native, kind), 0.0), value)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"vs-gym train --algo ppo --n-envs {args.n_envs}; best of {args.rounds} rounds; load average {load:.2f}")
    print(f"PPO rollouts of n_steps={n_steps} x {args.n_envs} envs, {rollouts} timed per round, one torch thread")
    print(f"{'path':<34}{'env only steps/s':>18}{'PPO steps/s':>14}")
    for native, name in ((False, "DummyVecEnv of single envs (ref)"), (True, "native vector env")):
        print(f"{name:<34}{best[native, 'env']:>18,.0f}{best[native, 'ppo']:>14,.0f}")
    print(
        f"{'ratio native / reference':<34}{best[True, 'env'] / best[False, 'env']:>18.2f}"
        f"{best[True, 'ppo'] / best[False, 'ppo']:>14.2f}"
    )


if __name__ == "__main__":
    main()
