"""Residual policies on the classical controllers: the agent, its training task, saving, refusals, curves."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import agents

pytest.importorskip("stable_baselines3")
import torch  # noqa: E402

import vs_gym  # noqa: E402, F401
from agents.experiments import harness, training  # noqa: E402
from agents.experiments.learning_curve import CURVE_CSV, CURVE_PNG, plot_learning_curve, read_curve  # noqa: E402
from agents.experiments.residual_task import ResidualTask  # noqa: E402
from agents.residual import ResidualAgent, residual_observation  # noqa: E402

torch.set_num_threads(1)

TINY = {"n_points": 3, "n_trajectories": 2, "points_per_trajectory": 6}
SMOKE = {
    "sac": {"learning_starts": 50, "batch_size": 32, "policy_kwargs": {"net_arch": [16, 16]}},
    "ppo": {"n_steps": 64, "batch_size": 64, "n_epochs": 2, "n_envs": 2, "policy_kwargs": {"net_arch": [16, 16]}},
}


def tiny_env(noise_std=0.5, n_points=3):
    options = {**TINY, "n_points": n_points}
    return gym.make("vs_gym/StereoTracking-v0", noise_std=noise_std, **options)


def episode_actions(agent, env, seed):
    """The actions of ``agent`` over one whole episode from ``env.reset(seed=seed)``."""
    observation, _ = env.reset(seed=seed)
    actions, start, done = [], True, False
    while not done:
        action, _ = agent.predict(observation, episode_start=np.array([start]))
        start = False
        actions.append(np.array(action))
        observation, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
    return np.array(actions)


# --- the residual observation and the zero residual ---------------------------------------------
def test_residual_observation_is_the_servoing_observation_the_step_and_the_scaled_jacobian():
    rng = np.random.default_rng(4)
    servoing = rng.normal(size=(2, 2 * 12 + 3))
    base_action = rng.uniform(-1, 1, size=(2, 3))
    jacobian = rng.normal(size=(12, 3))
    limit = np.array([6.0, 3.0, 4.0])
    flat = residual_observation(servoing, base_action, [jacobian, None], limit, feature_scale=10.0)
    assert flat.dtype == np.float32 and flat.shape == (2, 27 + 3 + 36)
    np.testing.assert_allclose(flat[:, :27], servoing, rtol=1e-6)
    np.testing.assert_allclose(flat[:, 27:30], base_action, rtol=1e-6)
    # Entry (i, j): the change of feature i for a full step of joint j, in units of 10 px.
    expected = [jacobian[i, j] * limit[j] / 10.0 for i in range(12) for j in range(3)]
    np.testing.assert_allclose(flat[0, 30:], expected, rtol=1e-6)
    np.testing.assert_array_equal(flat[1, 30:], 0.0)  # exploring: no estimate yet


def zero_policy_model(env):
    """A SAC model on the residual task whose deterministic action is exactly zero (tanh(0))."""
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", env, seed=0, device="cpu", policy_kwargs={"net_arch": [8]})
    with torch.no_grad():
        model.actor.mu.weight.zero_()
        model.actor.mu.bias.zero_()
    return model


@pytest.mark.parametrize("base", ["RLS", "KALMAN(law=proportional)", "FUNDMAT(start='previous')"])
def test_a_zero_residual_is_its_base_action_for_action(base):
    env = tiny_env()
    context = agents.AgentContext.from_env(env, seed=3)
    expected = episode_actions(agents.make(base, context=context), env, seed=8)
    # Without a policy (agents.make's zero residual), and with a real policy that outputs zero.
    zero = agents.make("RESIDUAL", base=base, context=context)
    np.testing.assert_array_equal(episode_actions(zero, env, seed=8), expected)
    task = ResidualTask(tiny_env(), agents.make(base, context=context), scale=0.5)
    options = task.observation_options
    policy = ResidualAgent(agents.make(base, context=context), zero_policy_model(task), options, scale=0.5)
    np.testing.assert_array_equal(episode_actions(policy, env, seed=8), expected)
    assert len(expected) == env.unwrapped.episode_length and np.abs(expected).max() > 0.05


def test_the_training_task_with_a_zero_residual_is_the_base_run():
    """The wrapper plays the base's exploration in reset, then applies clip(base + scale * residual)."""
    raw = tiny_env()
    context = agents.AgentContext.from_env(raw, seed=1)
    base = agents.make("RLS", context=context)
    observation, _ = raw.reset(seed=5)
    moves, start, done = [], True, False
    while not done:
        action, _ = base.predict(observation, episode_start=np.array([start]))
        start = False
        observation, _, terminated, truncated, info = raw.step(action)
        moves.append(info["move"])
        done = terminated or truncated
    task = ResidualTask(tiny_env(), agents.make("RLS", context=context), scale=0.3)
    flat, _ = task.reset(seed=5)
    m = raw.unwrapped.rig.n_features
    assert task.observation_space.shape == (5 * m + 6,) and task.observation_space.contains(flat)
    np.testing.assert_allclose(flat[2 * m + 3 : 2 * m + 6], task.base_action, rtol=1e-6)
    assert np.abs(flat[2 * m + 6 :]).max() > 0  # the base has an estimate when the learner first acts
    task_moves, done = [], False
    while not done:
        _, _, terminated, truncated, info = task.step(np.zeros(3, dtype=np.float32))
        task_moves.append(info["move"])
        done = terminated or truncated
    n_explore = 3  # one exploratory move per joint, played inside reset
    np.testing.assert_array_equal(np.array(task_moves), np.array(moves[n_explore:]))
    # A residual r moves the applied step to clip(base + 0.3 r, -1, 1) times the step limit.
    task.reset(seed=5)
    residual = np.array([1.0, -1.0, 0.5], dtype=np.float32)
    expected = np.clip(task.base_action + 0.3 * residual, -1, 1) * raw.unwrapped.joint_step_limit
    _, _, _, _, info = task.step(residual)
    assert not info["step_clipped"]
    np.testing.assert_allclose(info["move"], expected, rtol=1e-5)


# --- training, saving and reloading the whole residual agent ---------------------------------------
@pytest.fixture(scope="module", params=["sac", "ppo"])
def residual_run(request, tmp_path_factory):
    """A tiny residual run on KALMAN (3 dots), with evaluation: its learning curve is written too."""
    algo = request.param
    out = tmp_path_factory.mktemp("residual") / algo
    config = training.TrainConfig(
        algo=algo, timesteps=128, noise=(0.0, 0.5), seed=4, eval_freq=64, eval_trajectories=1,
        residual_on="KALMAN", residual_scale=0.5, out=str(out), hyperparams=SMOKE[algo], **TINY,
    )  # fmt: skip
    model, venv, path = training.fit(config)
    return config, model, venv, path


def test_a_residual_run_reloads_as_the_whole_agent_with_identical_actions(residual_run):
    config, model, venv, path = residual_run
    saved = agents.sb3_agent.describe_run(path)["residual"]
    assert saved == {"base": "KALMAN", "base_name": "KALMAN", "base_options": {}, "scale": 0.5, "penalty": 0.0}
    env = tiny_env(0.5)
    context = agents.AgentContext.from_env(env, seed=0)
    # In memory: the trained model and a snapshot of its statistics on a base built for this env.
    from agents.experiments.learning_curve import policy_agent

    in_memory = policy_agent(config, model, venv, env, seed=0)
    expected = episode_actions(in_memory, env, seed=30)
    for loaded in (
        agents.make("SB3", path=path, env=env),
        agents.make("RESIDUAL", path=str(path), base="KALMAN", env=env),
        agents.make("SB3", path=path / "model.zip", context=context),
    ):
        assert isinstance(loaded, ResidualAgent) and loaded.base.name == "KALMAN" and loaded.scale == 0.5
        np.testing.assert_allclose(episode_actions(loaded, env, seed=30), expected, rtol=1e-5, atol=1e-6)
    base_actions = episode_actions(agents.make("KALMAN", context=context), env, seed=30)
    assert np.abs(expected - base_actions).max() > 1e-3  # the residual is not trivially zero
    # The comparison harness builds the same agent (with its run's context) and scores it.
    record = harness.run_episode(env, harness.make_agent(f"SB3:{path}", env, seed=0), seed=30)
    assert record["failures"] == 0 and np.isfinite(record["index_2"])
    assert np.isfinite(record["jacobian_error_median"])  # the base's estimate is measured


def test_a_residual_run_is_refused_for_another_base_or_point_count(residual_run):
    _, _, _, path = residual_run
    with pytest.raises(ValueError, match=r"trained on the base 'KALMAN', not 'RLS'"):
        agents.make("RESIDUAL", path=str(path), base="RLS", env=tiny_env())
    with pytest.raises(ValueError, match=r"trained with 3 points .* score it at 3 points"):
        agents.make("SB3", path=path, env=tiny_env(n_points=4))
    five_points = agents.AgentContext.from_env(tiny_env(n_points=5), seed=0)
    with pytest.raises(ValueError, match=r"trained with 3 points .*this rig has 5 points"):
        agents.make("SB3", path=path, context=five_points)
    with pytest.raises(ValueError, match="needs env= or context="):
        agents.make("SB3", path=path)
    with pytest.raises(ValueError, match="keeps the scale it was trained with"):
        agents.make("RESIDUAL", path=str(path), scale=0.1, env=tiny_env())
    # The comparison skips the cells of another point count, with one line each.
    from agents.experiments.comparison import CompareConfig

    skipped = CompareConfig(agents=(f"SB3:{path}", "KALMAN"), points=(3, 5), seeds=(0,)).skipped_cells()
    assert len(skipped) == 1 and "trained on 3 points" in skipped[0]


def test_the_learning_curve_is_written_with_the_run(residual_run):
    config, _, _, path = residual_run
    curve = read_curve(path / CURVE_CSV)
    assert list(curve["timesteps"]) == [64, 128]
    assert np.all(np.diff(curve["wall_time_s"]) >= 0)
    for key in ("eval_reward", "index_2", "index_2_noise_0", "index_2_noise_0.5", "base_index_2"):
        assert np.isfinite(curve[key]).all(), key
    np.testing.assert_allclose(curve["index_2"], (curve["index_2_noise_0"] + curve["index_2_noise_0.5"]) / 2)
    # The base's Index 2 on the same evaluation episode, scored independently through the harness.
    env = gym.make("vs_gym/StereoTracking-v0", noise_std=0.0, n_points=3, n_trajectories=1, points_per_trajectory=6)
    seed = config.seed + 1000
    base = agents.make("KALMAN", context=agents.AgentContext.from_env(env, seed=seed))
    assert curve["base_index_2_noise_0"][0] == pytest.approx(harness.run_episode(env, base, seed=seed)["index_2"])
    assert (path / CURVE_PNG).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_learning_curve_draws_a_png_from_a_csv(tmp_path):
    csv_path = tmp_path / CURVE_CSV
    csv_path.write_text(
        "timesteps,wall_time_s,eval_reward,index_2,index_2_noise_0,base_index_2,base_index_2_noise_0\n"
        "100,1.5,-50,0.4,0.4,,\n200,3.0,-40,0.3,0.3,,\n"
    )
    png = plot_learning_curve(csv_path, tmp_path / "curve.png", title="plain")
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 10_000
    assert np.isnan(read_curve(csv_path)["base_index_2"]).all()


# --- refusals before anything is built -----------------------------------------------------------
@pytest.mark.parametrize(
    ("base", "message"),
    [
        ("ORACLE", "must not be privileged"),
        ("RLS(law=feedforward)", "must not be privileged"),
        ("SB3", "classical agent spec"),
        ("NOPE", "unknown agent 'NOPE'"),
        ("RLS(nope=1)", "unknown option"),
    ],
)
def test_train_refuses_a_base_that_is_not_a_plain_classical_agent(base, message, tmp_path):
    config = training.TrainConfig(residual_on=base, out=str(tmp_path / "run"))
    with pytest.raises(ValueError, match=message) as error:
        training.check_config(config, training.OPTION_NAMES)
    assert str(error.value).startswith("--residual-on")
    with pytest.raises(ValueError, match="--residual-scale"):
        training.check_config(training.TrainConfig(residual_on="RLS", residual_scale=0.0), training.OPTION_NAMES)


def test_vs_gym_train_residual_on_the_command_line(tmp_path, capsys):
    cli = pytest.importorskip("agents.experiments.cli")
    with pytest.raises(SystemExit) as exit_status:
        cli.main(["train", "--residual-on", "ORACLE", "--out", str(tmp_path / "refused")])
    assert exit_status.value.code == 2 and "--residual-on" in capsys.readouterr().err
    out = tmp_path / "td3"
    command = ["train", "--algo", "td3", "--residual-on", "RLS(forgetting_factor=0.98)", "--residual-scale", "0.1"]
    command += ["--timesteps", "64", "--points", "2", "--trajectories", "1", "--points-per-trajectory", "4"]
    command += ["--eval-freq", "0", "--out", str(out), "--hyperparams", "learning_starts=32", "batch_size=16"]
    assert cli.main(command) == 0
    agent = agents.make("SB3", path=out, env=gym.make("vs_gym/StereoTracking-v0", n_points=2, n_trajectories=1))
    assert agent.base.name == "RLS(forgetting_factor=0.98)" and agent.scale == 0.1
    assert agent.name == "RESIDUAL-TD3(base=RLS(forgetting_factor=0.98))"


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_an_untrained_residual_run_starts_exactly_at_its_base(algo, tmp_path):
    config = training.TrainConfig(
        algo=algo, timesteps=16, noise=(0.5,), eval_freq=0, residual_on="RLS", out=str(tmp_path / algo),
        hyperparams={"learning_starts": 1000, "n_envs": 1, "batch_size": 16, "policy_kwargs": {"net_arch": [8]}},
        **TINY,
    )  # fmt: skip
    with pytest.warns(UserWarning, match="nothing will be learnt"):
        training.fit(config)
    env = tiny_env()
    context = agents.AgentContext.from_env(env, seed=0)
    expected = episode_actions(agents.make("RLS", context=context), env, seed=12)
    np.testing.assert_array_equal(episode_actions(agents.make("SB3", path=config.out, env=env), env, seed=12), expected)
    if algo == "sac":  # the example's measure of the corrections: exactly none
        sizes = _example()["residual_sizes"](config.out, seed=12, trajectories=2, points=3)
        assert sizes["mean_abs"] == 0.0 and sizes["saturated"] == 0.0 and sizes["steps"] > 3


def test_a_residual_ppo_policy_starts_at_a_zero_mean():
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = tiny_env()
    task = ResidualTask(env, agents.make("RLS", env=env))
    model = training.build_model(
        "ppo", {"n_steps": 16, "policy_kwargs": {"net_arch": [8]}}, DummyVecEnv([lambda: task]), 0
    )
    observations = np.random.default_rng(0).normal(size=(5, *task.observation_space.shape)).astype(np.float32)
    assert np.abs(model.predict(observations, deterministic=True)[0]).max() > 0  # SB3's initialisation
    training.zero_output_layer(model)
    np.testing.assert_array_equal(model.predict(observations, deterministic=True)[0], 0.0)


# --- the example -------------------------------------------------------------------------------
def _example():
    import runpy
    from pathlib import Path

    return runpy.run_path(str(Path(__file__).resolve().parents[1] / "examples" / "residual_sac.py"))


def test_paired_difference_matches_scipys_paired_t_interval():
    from scipy import stats

    rng = np.random.default_rng(7)
    ours, theirs = rng.normal(0.30, 0.02, 5), rng.normal(0.32, 0.02, 5)
    records = [{"agent": "R", "noise": "0.5", "seed": s, "index_2": v} for s, v in enumerate(ours)]
    records += [{"agent": "B", "noise": 0.5, "seed": s, "index_2": v} for s, v in enumerate(theirs)]
    records += [{"agent": "B", "noise": 0.0, "seed": 0, "index_2": 9.0}]  # another noise level: not paired
    result = _example()["paired_difference"](records, "R", "B", 0.5)
    interval = stats.ttest_rel(ours, theirs).confidence_interval(0.95)
    assert result["n"] == 5 and result["better"] == int((ours < theirs).sum())
    assert result["mean"] == pytest.approx((interval.low + interval.high) / 2)
    assert result["half_width"] == pytest.approx((interval.high - interval.low) / 2)


def test_residual_example_trains_and_scores_beside_its_base(tmp_path, capsys):
    example = _example()
    args = example["Args"](timesteps=64, out=str(tmp_path / "run"), eval_freq=0, test_seeds="0", trajectories=1)
    records = example["main"](
        args, hyperparams={"learning_starts": 32, "batch_size": 16, "policy_kwargs": {"net_arch": [8]}}
    )
    names = {record["agent"] for record in records}
    assert {"KALMAN", "FUNDMAT"} <= names and len(names) == 3 and len(records) == 6
    printed = capsys.readouterr().out
    assert "Index 2 " in printed and "residual size on seed 0, 0.5 px" in printed
