"""The SB3 adapter of the native vector env against SB3's DummyVecEnv of wrapped single envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
import torch  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

import vs_gym  # noqa: E402, F401
from agents.experiments.vec_env import ServoingVecEnv, make_servoing_vec_env  # noqa: E402
from vs_gym.stage import Stage  # noqa: E402
from vs_gym.wrappers import ServoingObservation  # noqa: E402

torch.set_num_threads(1)

TRACKING, POSITIONING = vs_gym.ENV_IDS
TINY = {"n_points": 3, "n_trajectories": 1, "points_per_trajectory": 6}  # 9-step episodes
#: A carriage range of +-300 mm lets the dots leave the images (the exit penalty).
WIDE = {"stage": Stage(lower=(-300.0, -20.0, -30.0), upper=(300.0, 20.0, 30.0))}


def dummy_vec_env(env_id, n_envs, noise, feature_scale=10.0, exit_penalty_steps=100.0, **options):
    """The independent path: SB3's DummyVecEnv over single envs in ServoingObservation, noise cycled."""

    def make(level):
        return lambda: ServoingObservation(
            gym.make(env_id, noise_std=level, **options), feature_scale, exit_penalty_steps
        )

    return DummyVecEnv([make(noise[index % len(noise)]) for index in range(n_envs)])


def assert_same_infos(got, expected, step):
    assert set(got) == set(expected), step
    for key, value in expected.items():
        if key == "joint_error":
            # The native env's batched norm can differ from the single env's in the last bit
            # (seen once, 3.6e-15 mm on 20.5 mm, after a joint limit); every other entry is exact.
            np.testing.assert_allclose(got[key], value, rtol=1e-15, atol=0, err_msg=f"step {step} {key}")
        else:
            np.testing.assert_array_equal(got[key], value, err_msg=f"step {step} {key}")


def assert_adapter_matches_dummy(env_id, n_envs, noise, n_steps, seed=5, push=0.0, **options):
    adapter = make_servoing_vec_env(env_id, n_envs, noise, feature_scale=7.0, exit_penalty_steps=3.0, **options)
    reference = dummy_vec_env(env_id, n_envs, noise, feature_scale=7.0, exit_penalty_steps=3.0, **options)
    assert adapter.observation_space == reference.observation_space
    assert adapter.action_space == reference.action_space
    assert adapter.seed(seed) == reference.seed(seed)
    np.testing.assert_array_equal(adapter.reset(), reference.reset())
    for index in range(n_envs):
        assert_same_infos(adapter.reset_infos[index], reference.reset_infos[index], "reset")
    actions = np.random.default_rng(seed).uniform(-1, 1, (n_steps, n_envs, 3))
    actions[..., 0] = np.clip(actions[..., 0] + push, -1, 1)  # a push along the carriage
    actions = actions.astype(np.float32)
    counts = {"done": 0, "terminated": 0, "truncated": 0}
    for step, action in enumerate(actions):
        observation, reward, done, info = adapter.step(action)
        expected_observation, expected_reward, expected_done, expected_info = reference.step(action)
        np.testing.assert_array_equal(observation, expected_observation, err_msg=f"step {step}")
        assert observation.dtype == expected_observation.dtype and reward.dtype == expected_reward.dtype
        np.testing.assert_array_equal(reward, expected_reward, err_msg=f"step {step}")
        np.testing.assert_array_equal(done, expected_done, err_msg=f"step {step}")
        for index in range(n_envs):
            assert_same_infos(info[index], expected_info[index], step)
            if done[index]:
                assert_same_infos(adapter.reset_infos[index], reference.reset_infos[index], step)
                counts["done"] += 1
                counts["truncated" if info[index]["TimeLimit.truncated"] else "terminated"] += 1
    return counts


def test_tracking_matches_dummy_vec_env_across_episode_ends_with_noise_levels_cycled():
    # 5 envs over 2 noise levels: native envs of 3 and 2 rows, interleaved.
    counts = assert_adapter_matches_dummy(TRACKING, 5, (0.0, 0.5), n_steps=20, **TINY)
    assert counts["done"] == 10 and counts["truncated"] == 10  # every env ended twice, a time limit to the policy


def test_lost_dots_are_terminal_and_penalised_as_in_the_wrapper():
    options = {**TINY, **WIDE, "points_per_trajectory": 40}
    counts = assert_adapter_matches_dummy(TRACKING, 3, (0.5,), n_steps=60, seed=1, push=0.8, **options)
    assert counts["terminated"] >= 1  # some dot left an image


def test_positioning_success_and_time_limit_match():
    # Large random steps: episodes end by the time limit (100 steps); one level of Student-t-free noise.
    counts = assert_adapter_matches_dummy(POSITIONING, 2, (0.0, 0.5), n_steps=105, n_points=3)
    assert counts["truncated"] == 2


def test_the_adapter_rejects_mismatched_vector_envs_and_too_few_envs():
    envs = [gym.make_vec(TRACKING, num_envs=1, **TINY), gym.make_vec(TRACKING, num_envs=2, **TINY)]
    with pytest.raises(ValueError, match=r"vector_envs\[0\] must hold 2 envs"):
        ServoingVecEnv(envs)
    with pytest.raises(ValueError, match="n_envs"):
        make_servoing_vec_env(TRACKING, 1, (0.0, 0.5), **TINY)


@pytest.mark.parametrize("level", ["contaminated(p=0.3,outlier=5)", 0.5])
def test_one_noise_level_given_alone_is_every_envs(level):
    alone, listed = (make_servoing_vec_env(TRACKING, 3, noise, **TINY) for noise in (level, [level]))
    assert len(alone.vector_envs) == 1 and alone.vector_envs[0].noise_models == listed.vector_envs[0].noise_models
    alone.seed(2), listed.seed(2)
    np.testing.assert_array_equal(alone.reset(), listed.reset())
    action = np.full((3, 3), 0.4, np.float32)
    np.testing.assert_array_equal(alone.step(action)[0], listed.step(action)[0])


def test_a_second_reset_without_seeds_continues_the_streams_as_dummy_vec_env():
    adapter = make_servoing_vec_env(TRACKING, 3, (0.0, 0.5), **TINY)
    reference = dummy_vec_env(TRACKING, 3, (0.0, 0.5), **TINY)
    adapter.seed(4), reference.seed(4)
    for _ in range(3):  # seeded, then twice on the envs' own streams
        np.testing.assert_array_equal(adapter.reset(), reference.reset())


def test_a_bad_row_of_actions_steps_no_env_of_any_noise_level():
    """A non-finite or misshapen action is refused before any native vector env steps: the
    adapter then runs exactly as one that never saw it (the DummyVecEnv path)."""
    adapter = make_servoing_vec_env(TRACKING, 4, (0.0, 0.5), **TINY)
    reference = dummy_vec_env(TRACKING, 4, (0.0, 0.5), **TINY)
    adapter.seed(3), reference.seed(3)
    adapter.reset(), reference.reset()
    with_nan = np.zeros((4, 3), np.float32)
    with_nan[1, 0] = np.nan  # env 1: the second noise level's native env, stepped after the first's
    actions = np.random.default_rng(3).uniform(-1, 1, (12, 4, 3)).astype(np.float32)
    for step, action in enumerate(actions):
        for bad in (with_nan, np.zeros((3, 3)), np.zeros(4)):
            with pytest.raises(ValueError, match="actions must be"):
                adapter.step(bad)
        observation, reward, done, _ = adapter.step(action)
        expected_observation, expected_reward, expected_done, _ = reference.step(action)
        np.testing.assert_array_equal(observation, expected_observation, err_msg=f"step {step}")
        np.testing.assert_array_equal(reward, expected_reward, err_msg=f"step {step}")
        np.testing.assert_array_equal(done, expected_done, err_msg=f"step {step}")


def test_masked_reset_resets_only_the_masked_envs_on_their_own_streams(vector_and_singles):
    envs, singles = vector_and_singles(TRACKING, 3, 20, **TINY)
    action = np.full((3, 3), 0.3, dtype=np.float32)
    stepped, *_ = envs.step(action)
    for index, env in enumerate(singles):
        env.step(action[index])
    observation, info = envs.reset(options={"reset_mask": np.array([False, True, False])})
    expected, expected_info = singles[1].reset()
    for key in expected:
        np.testing.assert_array_equal(observation[key][1], expected[key])
        np.testing.assert_array_equal(observation[key][[0, 2]], stepped[key][[0, 2]])
    assert list(info["_feature_error"]) == [False, True, False]
    assert info["feature_error"][1] == expected_info["feature_error"]
    with pytest.raises(ValueError, match="reset_mask"):
        envs.reset(options={"reset_mask": np.array([1, 0, 1])})


def test_ppo_on_the_adapter_learns_exactly_what_it_learns_on_dummy_vec_env():
    settings = {"n_steps": 8, "batch_size": 16, "n_epochs": 2, "seed": 3, "device": "cpu"}
    models = []
    for venv in (
        make_servoing_vec_env(TRACKING, 4, (0.0, 0.5), **TINY),
        dummy_vec_env(TRACKING, 4, (0.0, 0.5), **TINY),
    ):
        model = PPO("MlpPolicy", venv, policy_kwargs={"net_arch": [16]}, **settings)
        model.learn(total_timesteps=64)
        models.append(model)
    assert models[0].num_timesteps == 64
    for got, expected in zip(models[0].policy.parameters(), models[1].policy.parameters(), strict=True):
        torch.testing.assert_close(got, expected, rtol=0, atol=0)


# --- vs-gym train on the adapter ---------------------------------------------------------------
def ppo_config(out, **changes):
    from agents.experiments import training

    hyperparams = {"n_steps": 8, "batch_size": 16, "n_epochs": 2, "policy_kwargs": {"net_arch": [8]}}
    settings = {"algo": "ppo", "timesteps": 64, "n_envs": 4, "noise": (0.0, 0.5), "seed": 4, "eval_freq": 0, **TINY}
    return training.TrainConfig(out=str(out), hyperparams=hyperparams, **{**settings, **changes})


def test_train_ppo_on_native_envs_is_the_dummy_vec_env_run_and_its_saved_run_scores(tmp_path, monkeypatch, capsys):
    from agents.experiments import cli, training

    assert training.uses_native_vec_env(ppo_config(tmp_path / "a"))
    assert not training.uses_native_vec_env(ppo_config(tmp_path / "a", algo="sac"))
    model, venv, path = training.fit(ppo_config(tmp_path / "native"))
    assert venv.venv.unwrapped.__class__ is ServoingVecEnv
    monkeypatch.setattr(training, "uses_native_vec_env", lambda config: False)
    old_model, old_venv, _ = training.fit(ppo_config(tmp_path / "dummy"))
    assert isinstance(old_venv.venv, DummyVecEnv)
    for got, expected in zip(model.policy.parameters(), old_model.policy.parameters(), strict=True):
        torch.testing.assert_close(got, expected, rtol=0, atol=0)
    np.testing.assert_array_equal(venv.obs_rms.mean, old_venv.obs_rms.mean)
    np.testing.assert_array_equal(venv.obs_rms.var, old_venv.obs_rms.var)
    assert model.ep_info_buffer and [info["r"] for info in model.ep_info_buffer] == pytest.approx(
        [info["r"] for info in old_model.ep_info_buffer], rel=1e-6
    )
    # The saved run is an agent of the comparison like any other.
    monkeypatch.undo()
    command = ["compare", "--agents", f"SB3:{path}", "--points", "3", "--trajectories", "1", "--seeds", "1"]
    command += ["--noise", "0", "--out", str(tmp_path / "scores"), "--no-figures", "--quiet"]
    assert cli.main(command) == 0
    assert (tmp_path / "scores").is_dir() and any((tmp_path / "scores").iterdir())


@pytest.mark.parametrize("value", [0, -3, 2.5, "8"])
def test_n_envs_must_be_an_integer_of_at_least_one(value, tmp_path):
    from agents.experiments import training

    with pytest.raises(ValueError, match="n_envs"):
        training.check_config(ppo_config(tmp_path / "run", n_envs=value))


def test_the_n_envs_option_sets_the_hyperparameter_and_names_itself_in_errors(tmp_path, capsys):
    from agents.experiments import cli, training

    assert training.check_config(ppo_config(tmp_path / "run", n_envs=64))["n_envs"] == 64
    with pytest.raises(SystemExit):
        cli.main(["train", "--algo", "ppo", "--n-envs", "0", "--out", str(tmp_path / "bad")])
    assert "--n-envs must be" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["train", "--algo", "ppo", "--n-envs", "1", "--noise", "0,0.5", "--out", str(tmp_path / "bad")])
    assert "raise --n-envs" in capsys.readouterr().err
