"""RL layer: the observation wrapper, training with each algorithm, saving and reloading as an agent."""

from __future__ import annotations

import argparse
import os
import runpy
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import agents
import agents.sb3_agent

pytest.importorskip("stable_baselines3")
import torch  # noqa: E402

import vs_gym  # noqa: E402, F401
from agents.experiments import training  # noqa: E402
from agents.sb3_agent import SB3Agent  # noqa: E402
from vs_gym.metrics import EpisodeRecorder, summarize  # noqa: E402
from vs_gym.stage import Stage  # noqa: E402
from vs_gym.wrappers import ServoingObservation, servoing_observation  # noqa: E402

torch.set_num_threads(1)

TINY = {"n_points": 3, "n_trajectories": 1, "points_per_trajectory": 6}


def tiny_env(noise_std=0.0):
    return gym.make("vs_gym/StereoTracking-v0", noise_std=noise_std, **TINY)


# --- the observation transform ---------------------------------------------------------------
def test_servoing_observation_matches_elementwise_definition():
    rng = np.random.default_rng(0)
    features, desired, previous = (rng.uniform(0, 700, 12) for _ in range(3))
    joints = np.array([-60.0, 0.0, 15.0])
    lower, upper = [-60.0, -20.0, -30.0], [60.0, 20.0, 30.0]
    flat = servoing_observation(
        features, desired, previous, joints, joint_lower=lower, joint_upper=upper, feature_scale=4
    )
    expected = [(desired[i] - features[i]) / 4 for i in range(12)] + [(desired[i] - previous[i]) / 4 for i in range(12)]
    expected += [-1.0, 0.0, 0.5]  # lower end, middle, three quarters of each range
    assert flat.dtype == np.float32 and flat.shape == (27,)
    np.testing.assert_allclose(flat, expected, rtol=1e-6)
    batch = servoing_observation(
        np.stack([features, desired]), np.stack([desired, desired]), np.stack([previous, desired]),
        np.stack([joints, joints]), joint_lower=lower, joint_upper=upper, feature_scale=4,
    )  # fmt: skip
    np.testing.assert_array_equal(batch[0], flat)
    np.testing.assert_array_equal(batch[1, :24], 0.0)


def test_wrapper_follows_the_raw_env_and_remembers_the_previous_reference():
    raw, wrapped = tiny_env(0.5), ServoingObservation(tiny_env(0.5), feature_scale=5.0)
    observation, _ = raw.reset(seed=3)
    flat, _ = wrapped.reset(seed=3)
    assert wrapped.observation_space.contains(flat)
    m = raw.unwrapped.rig.n_features
    np.testing.assert_allclose(flat[:m], (observation["desired"] - observation["features"]) / 5.0, rtol=1e-6)
    np.testing.assert_array_equal(flat[m : 2 * m], 0.0)  # no reference change at reset
    action = np.array([0.2, -0.1, 0.05], dtype=np.float32)
    for _ in range(raw.unwrapped.episode_length):
        previous_desired = observation["desired"]
        observation, reward, terminated, _, info = raw.step(action)
        flat, wrapped_reward, wrapped_terminated, wrapped_truncated, _ = wrapped.step(action)
        np.testing.assert_allclose(flat[m : 2 * m], (observation["desired"] - previous_desired) / 5.0, rtol=1e-6)
        np.testing.assert_allclose(flat[2 * m :], observation["joints"] / np.array([60.0, 20.0, 30.0]), rtol=1e-6)
        assert wrapped.observation_space.contains(flat)
        assert wrapped_reward == reward
        if terminated:
            break
    # The references ran out: a time limit to a policy that does not see time.
    assert "termination_reason" not in info and terminated
    assert wrapped_truncated and not wrapped_terminated


def test_losing_a_dot_costs_the_exit_penalty():
    # The default workspace keeps every dot visible; a carriage range of +-300 mm does not.
    wide = {
        "stage": Stage(lower=(-300.0, -20.0, -30.0), upper=(300.0, 20.0, 30.0)),
        **TINY,
        "points_per_trajectory": 60,
    }
    raw = gym.make("vs_gym/StereoTracking-v0", **wide)
    wrapped = ServoingObservation(gym.make("vs_gym/StereoTracking-v0", **wide), exit_penalty_steps=7.0)
    raw.reset(seed=1)
    wrapped.reset(seed=1)
    push = np.array([1.0, 0.0, 0.0], dtype=np.float32)
    for _ in range(100):
        _, reward, terminated, _, info = raw.step(push)
        _, wrapped_reward, wrapped_terminated, wrapped_truncated, _ = wrapped.step(push)
        if terminated:
            break
    assert "termination_reason" in info
    assert wrapped_terminated and not wrapped_truncated
    assert wrapped_reward == pytest.approx(8.0 * reward) and reward < 0


def servo_to_goal(env, seed, max_steps=100):
    """Drive a positioning env (raw, or wrapped: error = first m entries x feature scale) with the true Jacobian."""
    observation, _ = env.reset(seed=seed)
    unwrapped = env.unwrapped
    m = unwrapped.rig.n_features
    for _ in range(max_steps):
        if isinstance(observation, dict):
            error = observation["desired"] - observation["features"]
        else:
            error = observation[:m] * env.observation_options["feature_scale"]
        step = np.linalg.pinv(unwrapped.true_jacobian()) @ error
        action = np.clip(step / unwrapped.joint_step_limit, -1, 1).astype(np.float32)
        observation, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return terminated, truncated, info
    raise AssertionError("the episode did not end")


def test_reaching_the_goal_is_terminal_and_only_the_time_limit_truncates():
    # Success: the raw env terminates with is_success; the wrapper must keep it terminal.
    raw = gym.make("vs_gym/StereoPositioning-v0", n_points=3)
    wrapped = ServoingObservation(gym.make("vs_gym/StereoPositioning-v0", n_points=3))
    raw_outcome, wrapped_outcome = servo_to_goal(raw, seed=4), servo_to_goal(wrapped, seed=4)
    assert raw_outcome[:2] == (True, False) and raw_outcome[2]["is_success"]
    assert wrapped_outcome[:2] == (True, False) and wrapped_outcome[2]["is_success"]
    # Time limit: a tolerance no controller reaches; the registered limit truncates.
    unreachable = ServoingObservation(gym.make("vs_gym/StereoPositioning-v0", n_points=3, tolerance=1e-9))
    terminated, truncated, info = servo_to_goal(unreachable, seed=4, max_steps=200)
    assert (terminated, truncated) == (False, True) and not info["is_success"]


def test_wrapper_passes_the_env_checkers():
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = ServoingObservation(tiny_env(), feature_scale=8.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(env)
    # The wrapper is recorded in the spec, so gym.make can rebuild the wrapped env.
    assert env.spec.additional_wrappers[-1].kwargs == {"feature_scale": 8.0, "exit_penalty_steps": 100.0}


@pytest.mark.parametrize(("option", "value"), [("feature_scale", 0.0), ("exit_penalty_steps", -1.0)])
def test_wrapper_rejects_invalid_options(option, value):
    with pytest.raises(ValueError, match=option):
        ServoingObservation(tiny_env(), **{option: value})


# --- configuration ---------------------------------------------------------------------------
def test_hyperparameter_files_and_cli_arguments():
    for algo in ("sac", "td3", "ppo"):
        assert training.load_hyperparams(algo, "vs_gym/StereoTracking-v0")["n_timesteps"] > 0
    with pytest.raises(ValueError, match="env_id"):
        training.load_hyperparams("sac", "CartPole-v1")
    with pytest.raises(ValueError, match="algo"):
        training.load_hyperparams("dqn", "vs_gym/StereoTracking-v0")
    parser = argparse.ArgumentParser()
    training.add_arguments(parser)
    args = parser.parse_args(["--algo", "td3", "--noise", "0.5", "--hyperparams", "batch_size=64", "gamma=0.8"])
    config = training.config_from_args(args)
    assert (config.algo, config.noise, config.hyperparams) == ("td3", (0.5,), {"batch_size": 64, "gamma": 0.8})
    with pytest.raises(ValueError, match="KEY=VALUE"):
        training.config_from_args(parser.parse_args(["--hyperparams", "gamma"]))
    with pytest.raises(ValueError, match="path"):
        SB3Agent.load("/nonexistent/run")
    for invalid in ({"noise": ()}, {"noise": (-0.5,)}, {"timesteps": 0}):
        with pytest.raises(ValueError, match=next(iter(invalid))):
            training.fit(training.TrainConfig(**invalid))
    with pytest.raises(ValueError, match="n_envs"):
        training.fit(training.TrainConfig(noise=(0.0, 0.5, 1.0)))  # SAC's file runs 2 envs


# --- train, save, reload ---------------------------------------------------------------------
SMOKE = {
    "sac": {"learning_starts": 100, "batch_size": 32, "policy_kwargs": {"net_arch": [16, 16]}},
    "td3": {"learning_starts": 100, "batch_size": 32, "policy_kwargs": {"net_arch": [16, 16]}},
    "ppo": {"n_steps": 64, "batch_size": 64, "n_epochs": 2, "n_envs": 2, "policy_kwargs": {"net_arch": [16, 16]}},
}


def raw_and_flat_observations(n_steps, seed, observation_options):
    """Raw observations of a run of random actions, and the wrapper's flat ones for the same run."""
    raw, wrapped = tiny_env(0.5), ServoingObservation(tiny_env(0.5), observation_options["feature_scale"])
    observations, flats, starts = [], [], []
    observation, _ = raw.reset(seed=seed)
    flat, _ = wrapped.reset(seed=seed)
    rng = np.random.default_rng(seed)
    start = True
    for _ in range(n_steps):
        observations.append(observation)
        flats.append(flat)
        starts.append(start)
        action = rng.uniform(-0.3, 0.3, 3).astype(np.float32)
        observation, _, terminated, truncated, _ = raw.step(action)
        flat, _, wrapped_terminated, wrapped_truncated, _ = wrapped.step(action)
        assert (terminated or truncated) == (wrapped_terminated or wrapped_truncated)
        start = terminated or truncated
        if start:
            observation, _ = raw.reset()
            flat, _ = wrapped.reset()
    return observations, np.array(flats), starts


@pytest.mark.parametrize("algo", ["sac", "td3", "ppo"])
def test_train_save_reload_gives_the_same_actions(algo, tmp_path):
    config = training.TrainConfig(
        algo=algo, timesteps=256, noise=(0.0, 0.5), seed=5, eval_freq=128, eval_trajectories=1,
        out=str(tmp_path / algo), hyperparams=SMOKE[algo], **TINY,
    )  # fmt: skip
    model, venv, path = training.fit(config)
    assert {"model.zip", "vecnormalize.pkl", "config.yaml", "evaluations.npz"} <= {p.name for p in path.iterdir()}
    agent = SB3Agent.load(path)
    assert agent.name == algo.upper() and agent.config["hyperparams"]["batch_size"] == SMOKE[algo]["batch_size"]
    assert agent.config["training"]["env_steps_per_second"] > 0

    # The in-memory model and normaliser on the wrapper's observations, against the reloaded
    # agent on the raw observations of the same run (two episodes: the memory must reset).
    observations, flats, starts = raw_and_flat_observations(20, seed=11, observation_options=agent.observation_options)
    expected, _ = model.predict(venv.normalize_obs(flats), deterministic=True)
    actions = np.array(
        [agent.predict(obs, episode_start=[start])[0] for obs, start in zip(observations, starts, strict=True)]
    )
    assert sum(starts) == 3  # the tiny episodes last 9 steps
    np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-6)
    assert np.abs(expected).max() > 1e-3  # the policy's output is not trivially zero

    # Batched observations of two environments give each environment's own actions.
    batch = {key: np.stack([observations[5][key], observations[9][key]]) for key in observations[0]}
    batched_actions, _ = SB3Agent.load(path).predict(batch, episode_start=[True, True])
    np.testing.assert_allclose(
        batched_actions, [SB3Agent.load(path).predict(observations[i])[0] for i in (5, 9)], rtol=1e-5, atol=1e-6
    )

    # The best model of the evaluation loads on its own; the registry loads the same run.
    assert SB3Agent.load(path / "best").predict(observations[0])[0].shape == (3,)
    np.testing.assert_allclose(agents.make("SB3", path=path / "model.zip").predict(observations[0])[0], actions[0])

    # One scored episode, by hand with the recorder and through the experiments harness.
    env = tiny_env(0.5)
    recorder = EpisodeRecorder(env.unwrapped.n_trajectories)
    observation, info = env.reset(seed=21)
    recorder.record(observation, info)
    start, done, tracking_steps = True, False, 0
    while not done:
        action, _ = agent.predict(observation, episode_start=[start])
        start = False
        observation, _, terminated, truncated, info = env.step(action)
        recorder.record(observation, info)
        tracking_steps += info["phase"] == "tracking"
        done = terminated or truncated
    scores = summarize(recorder.log())
    assert scores["tracking_steps"] == tracking_steps >= 1 and np.isfinite(scores["index_0"])
    harness = pytest.importorskip("agents.experiments.harness")
    result = harness.run_episode(env, harness.make_agent(f"SB3:{path / 'model.zip'}", env), seed=21)
    assert result["index_0"] == pytest.approx(scores["index_0"])
    assert result["tracking_steps"] == scores["tracking_steps"]


def test_vs_gym_train_command_saves_its_configuration(tmp_path, capsys):
    cli = pytest.importorskip("agents.experiments.cli")
    out = tmp_path / "ppo"
    command = ["train", "--algo", "ppo", "--timesteps", "64", "--points", "2", "--noise", "0.25", "--trajectories", "1"]
    command += ["--points-per-trajectory", "4", "--eval-freq", "0", "--seed", "3", "--out", str(out)]
    command += ["--hyperparams", "n_steps=32", "batch_size=32", "n_envs=1", "policy_kwargs={net_arch: [8]}"]
    assert cli.main(command) == 0
    assert capsys.readouterr().out.strip() == str(out)
    agent = SB3Agent.load(out)
    assert (agent.config["n_points"], agent.config["noise"], agent.config["seed"]) == (2, [0.25], 3)
    assert agent.config["hyperparams"]["policy_kwargs"] == {"net_arch": [8]}
    assert agent.config["training"]["trained_timesteps"] >= 64
    env = gym.make("vs_gym/StereoTracking-v0", n_points=2, n_trajectories=1, points_per_trajectory=4)
    observation, _ = env.reset(seed=0)
    assert env.action_space.contains(agent.predict(observation)[0])


# --- saved runs: describe, refuse a mismatching env, label ------------------------------------
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A PPO run of 128 steps on 3 dots (the fastest algorithm to train)."""
    out = tmp_path_factory.mktemp("runs") / "ppo3"
    config = training.TrainConfig(
        algo="ppo", timesteps=128, noise=(0.0, 0.5), seed=2, eval_freq=0, out=str(out), hyperparams=SMOKE["ppo"], **TINY
    )
    model, _, path = training.fit(config)
    return path, model


def test_describe_run_reads_the_saved_configuration_without_torch(tiny_run):
    path, model = tiny_run
    description = agents.sb3_agent.describe_run(path)
    assert description["format"] == "vs-gym train" and description["algo"] == "ppo"
    assert (description["points"], description["features"], description["noise"]) == (3, 12, [0.0, 0.5])
    assert (description["trajectories"], description["points_per_trajectory"]) == (1, 6)
    assert description["trained_timesteps"] == model.num_timesteps == 128 and description["interrupted"] is False
    assert agents.sb3_agent.describe_run(f"SB3:{path / 'model.zip'}")["points"] == 3
    # In a fresh interpreter: describing a run imports neither torch nor Stable-Baselines3.
    script = (
        "import sys; from agents.sb3_agent import describe_run; "
        f"assert describe_run({str(path)!r})['points'] == 3; "
        "assert 'torch' not in sys.modules and 'stable_baselines3' not in sys.modules, sorted(sys.modules)"
    )
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", script], cwd=root, env={**os.environ, "PYTHONPATH": str(root)}, check=True)


def test_describe_run_refuses_what_is_not_a_run(tmp_path, tiny_run):
    for missing in ("SB3:/no/such/run", str(tmp_path / "nothing"), ""):
        with pytest.raises(ValueError, match="no such run"):
            agents.sb3_agent.describe_run(missing)
    with pytest.raises(ValueError, match="not a saved run"):
        agents.sb3_agent.describe_run(tmp_path)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.yaml").write_text((tiny_run[0] / "config.yaml").read_text())
    with pytest.raises(ValueError, match="lacks model.zip, vecnormalize.pkl"):
        agents.sb3_agent.describe_run(broken)
    with pytest.raises(ValueError, match="no such run"):
        agents.make("SB3", path="/no/such/run")


def test_a_policy_refuses_an_env_of_another_point_count(tiny_run):
    path, _ = tiny_run
    five_points = gym.make("vs_gym/StereoTracking-v0", n_points=5, n_trajectories=1)
    for load in (lambda: SB3Agent.load(path, env=five_points), lambda: agents.make("SB3", path=path, env=five_points)):
        with pytest.raises(ValueError, match="trained with 3 points .12 features.; this env has 5 points"):
            load()
    # Loaded without an env, the first 5-point observation is refused, never a broadcast error.
    agent = SB3Agent.load(path)
    observation, _ = five_points.reset(seed=0)
    with pytest.raises(ValueError, match="trained with 3 points"):
        agent.predict(observation)
    # A stage with other joint ranges would give the policy wrongly scaled joints: refused too.
    other_stage = gym.make("vs_gym/StereoTracking-v0", stage=Stage(lower=(-50.0, -20.0, -30.0)), **TINY)
    with pytest.raises(ValueError, match="joint_lower"):
        SB3Agent.load(path, env=other_stage)
    matching = tiny_env()
    observation, _ = matching.reset(seed=0)
    assert matching.action_space.contains(SB3Agent.load(path, env=matching).predict(observation)[0])


def test_runs_with_the_same_folder_name_get_distinct_labels(tmp_path):
    run_label = agents.sb3_agent.run_label
    first, second = tmp_path / "a" / "sac", tmp_path / "b" / "sac"
    assert run_label(first) == "sac" and run_label(f"SB3:{first / 'model.zip'}") == "sac"
    labels = {run_label(run, [first, second]) for run in (first, second)}
    assert labels == {"a/sac", "b/sac"}
    assert run_label(first / "model.zip", [f"SB3:{second}/model.zip", first]) == "a/sac"
    deeper = tmp_path / "x" / "a" / "sac"
    assert len({run_label(run, [first, deeper]) for run in (first, deeper)}) == 2
    # rl-zoo3: the final model is the run; best_model.zip is another policy of it.
    zoo = tmp_path / "logs" / "ppo" / "vs_gym-StereoTracking-v0_1"
    (zoo / "vs_gym-StereoTracking-v0").mkdir(parents=True)
    assert run_label(zoo / "vs_gym-StereoTracking-v0.zip") == "vs_gym-StereoTracking-v0_1"
    assert run_label(zoo / "best_model.zip") == "best_model"
    assert run_label(zoo / "best_model.zip", [zoo / "vs_gym-StereoTracking-v0.zip"]) == "best_model"


def test_train_sac_example_trains_and_scores_beside_the_classical_agents(tmp_path, capsys):
    example = runpy.run_path(str(Path(__file__).resolve().parents[1] / "examples" / "train_sac.py"))
    args = example["Args"](timesteps=64, out=str(tmp_path / "sac"), eval_freq=0, test_seeds="100", trajectories=1)
    small = {"learning_starts": 32, "batch_size": 16, "policy_kwargs": {"net_arch": [8]}}
    records = example["main"](args, hyperparams=small)
    assert SB3Agent.load(tmp_path / "sac").config["training"]["trained_timesteps"] == 64
    assert len(records) == 3 * 2  # SB3, FUNDMAT, ORACLE at noise 0 and 0.5 px, one seed
    assert {record["agent"] for record in records} == {f"SB3:{tmp_path / 'sac'}", "FUNDMAT", "ORACLE"}
    assert "FUNDMAT" in capsys.readouterr().out


def test_a_policy_on_a_batch_refuses_an_episode_start_of_the_wrong_length_and_takes_one_for_all(tiny_run):
    path, _ = tiny_run
    envs = gym.make_vec("vs_gym/StereoTracking-v0", num_envs=3, n_points=3, n_trajectories=1, points_per_trajectory=6)
    agent, twin = SB3Agent.load(path, env=envs), SB3Agent.load(path, env=envs)
    observation, _ = envs.reset(seed=1)
    with pytest.raises(ValueError, match=r"episode_start must hold one bool per env \(3\)"):
        agent.predict(observation, episode_start=np.ones(2, bool))
    for step in range(4):
        actions, _ = agent.predict(observation, episode_start=step == 0)  # one value: every env's
        expected, _ = twin.predict(observation, episode_start=np.full(3, step == 0))
        np.testing.assert_array_equal(actions, expected, err_msg=f"step {step}")
        observation, *_ = envs.step(actions)
