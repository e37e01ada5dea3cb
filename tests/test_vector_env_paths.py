"""The native vector env's cheap paths of a step against the single env: actions at and beyond the
limits, arrays the user changes, envs out of step."""

import gymnasium as gym
import numpy as np
import pytest

import vs_gym

TRACKING, POSITIONING = vs_gym.ENV_IDS
SHORT = {"n_trajectories": 1, "points_per_trajectory": 4}


def test_infinite_actions_are_refused_and_huge_finite_ones_are_clipped_as_the_single_env_clips_them(
    vector_and_singles,
):
    envs, singles = vector_and_singles(TRACKING, 2, 1, **SHORT)
    before = envs.unwrapped.joints
    for bad in (np.array([[0.0, np.inf, 0.0], [0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 0.0], [-np.inf, 0.0, np.nan]])):
        with pytest.raises(ValueError, match="non-finite"):
            envs.step(bad)
    np.testing.assert_array_equal(envs.unwrapped.joints, before)
    huge = np.array([[1e300, -1e308, 0.5], [-3.0, 2.0, 1e-300]])
    observation, reward, _, _, info = envs.step(huge)
    for index, env in enumerate(singles):
        single_observation, single_reward, _, _, single_info = env.step(huge[index])
        np.testing.assert_array_equal(observation["joints"][index], single_observation["joints"])
        assert reward[index] == single_reward
        assert info["step_clipped"][index] == single_info["step_clipped"]
        assert info["at_joint_limit"][index] == single_info["at_joint_limit"]
    assert info["step_clipped"].all()


@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
def test_arrays_the_user_changes_do_not_change_the_envs(env_id):
    """The observation and info arrays are the user's: zeroing them all leaves each env's run the single env's."""
    options = {**(SHORT if env_id == TRACKING else {"max_episode_steps": 4}), "noise_std": 0.5}
    envs = gym.make_vec(env_id, num_envs=2, **options)
    singles = [gym.make(env_id, **options) for _ in range(2)]
    observation, info = envs.reset(seed=3)
    for index, env in enumerate(singles):
        env.reset(seed=3 + index)
    actions = np.random.default_rng(0).uniform(-1, 1, (12, 2, 3)).astype(np.float32)
    done = [False, False]
    for step, action in enumerate(actions):
        for value in (*observation.values(), *info.values()):
            if value.dtype != object and value.flags.writeable:
                value[...] = 0
        observation, reward, terminated, truncated, info = envs.step(action)
        for index, env in enumerate(singles):
            if done[index]:
                single_observation, _ = env.reset()
                done[index] = False
            else:
                single_observation, single_reward, single_terminated, single_truncated, _ = env.step(action[index])
                assert reward[index] == single_reward
                done[index] = single_terminated or single_truncated
            for key in single_observation:
                np.testing.assert_array_equal(observation[key][index], single_observation[key], err_msg=f"{step} {key}")
