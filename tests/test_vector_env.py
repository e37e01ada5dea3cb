"""The native vector env against the single env: env i seeded s + i runs the single env seeded s + i, bit for bit."""

import gymnasium as gym
import numpy as np
import pytest

import vs_gym
import vs_gym.noise as noise_module
from vs_gym.noise import NoiseModel, available_noise, make_noise

TRACKING, POSITIONING = vs_gym.ENV_IDS
SHORT = {"n_trajectories": 1, "points_per_trajectory": 4}  # 3 + 4 steps: several autoresets in a test
#: A spec of every registered noise model (probabilities raised so that outliers occur).
SPECS = {
    "gaussian": "0.5",
    "contaminated": "contaminated(p=0.3,outlier=5)",
    "student_t": "student_t(nu=3,scale=0.5)",
    "gaussian_mixture": "gaussian_mixture(p=0.3)",
    "alpha_stable": "alpha_stable(alpha=1.2,scale=0.5)",
    "contaminated_gaussian": "contaminated_gaussian(outlier_probability=0.3)",
}


def options_for(env_id, **options):
    return {**(SHORT if env_id == TRACKING else {}), **options}


def single_runs(env_id, seeds, actions, per_env=None, **options):
    """Per env, the single env's records (gym.make, TimeLimit included), autoreset in Gymnasium's next-step mode;
    env ``i`` made with ``per_env[i]``'s options too."""
    records = []
    for index, seed in enumerate(seeds):
        env = gym.make(env_id, **options, **(per_env[index] if per_env else {}))
        observation, info = env.reset(seed=seed)
        rows = [(observation, 0.0, False, False, info)]
        done = False
        for action in actions[:, index]:
            if done:
                observation, info = env.reset()
                rows.append((observation, 0.0, False, False, info))
                done = False
                continue
            observation, reward, terminated, truncated, info = env.step(action)
            rows.append((observation, reward, terminated, truncated, info))
            done = terminated or truncated
        records.append(rows)
    return records


def assert_vector_matches_single(env_id, n_envs=3, n_steps=18, seed=10, scale=1.0, per_env=None, **options):
    """The vector env against single envs; ``per_env``: a dict of per-env option lists (env i's single env
    takes their ``i``-th values)."""
    options = options_for(env_id, **options)
    actions = (np.random.default_rng(seed).uniform(-1, 1, (n_steps, n_envs, 3)) * scale).astype(np.float32)
    singles_options = None
    if per_env:
        singles_options = [{key: values[index] for key, values in per_env.items()} for index in range(n_envs)]
    expected = single_runs(env_id, [seed + i for i in range(n_envs)], actions, singles_options, **options)
    envs = gym.make_vec(env_id, num_envs=n_envs, **options, **(per_env or {}))
    observation, info = envs.reset(seed=seed)
    got = [(observation, np.zeros(n_envs), np.zeros(n_envs, bool), np.zeros(n_envs, bool), info)]
    for action in actions:
        got.append(envs.step(action))
    ends = 0
    for step, batch in enumerate(got):
        for index in range(n_envs):
            single_observation, reward, terminated, truncated, single_info = expected[index][step]
            observation, rewards, terminateds, truncateds, info = batch
            for key in single_observation:
                np.testing.assert_array_equal(observation[key][index], single_observation[key], err_msg=f"{step} {key}")
            assert rewards[index] == reward and terminateds[index] == terminated and truncateds[index] == truncated
            ends += terminated or truncated
            present = {key for key in info if not key.startswith("_") and info[f"_{key}"][index]}
            assert present == set(single_info), step
            for key, value in single_info.items():
                np.testing.assert_array_equal(info[key][index], value, err_msg=f"step {step} env {index} {key}")
    envs.close()
    return ends


@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
@pytest.mark.parametrize("noise", sorted(SPECS))
def test_env_i_seeded_s_plus_i_is_the_single_env_seeded_s_plus_i(env_id, noise):
    built_in = {
        cls.name for cls in vars(noise_module).values() if isinstance(cls, type) and issubclass(cls, NoiseModel)
    }
    assert set(SPECS) == built_in - {""} and set(SPECS) <= set(available_noise())  # every model of vs_gym.noise
    ends = assert_vector_matches_single(env_id, noise_model=make_noise(SPECS[noise]).spec)
    if env_id == TRACKING:
        assert ends >= 3  # autoreset boundaries crossed


#: Every noise model in one batch, and no added noise beside the paper's 0.5 px.
MIXED = ["0", *(make_noise(SPECS[name]).spec for name in sorted(SPECS)), "0"]


@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
def test_env_i_of_a_batch_of_mixed_noise_models_is_the_single_env_with_its_model(env_id):
    ends = assert_vector_matches_single(env_id, n_envs=len(MIXED), per_env={"noise_model": MIXED})
    if env_id == TRACKING:
        assert ends >= len(MIXED)  # autoreset boundaries crossed
    # The model of each env reaches its teaching too, with every model object as given.
    models = [make_noise(spec) for spec in MIXED[:3]]
    assert_vector_matches_single(env_id, n_envs=3, teach_noise=True, per_env={"noise_model": models})
    # noise_std per env, as a list or an array; a scalar noise_model beside it is every env's.
    assert_vector_matches_single(env_id, n_envs=2, per_env={"noise_std": [0.0, 0.5]})
    assert_vector_matches_single(env_id, n_envs=2, per_env={"noise_std": np.array([0.5, 0.0])})


def test_mixed_noise_models_in_the_rendered_mode_match_the_single_env():
    mixed = {"noise_model": ["0", "0.5"]}
    assert_vector_matches_single(TRACKING, n_envs=2, n_steps=6, feature_mode="rendered", per_env=mixed)


def test_each_env_measures_its_own_noise_and_calibrates_with_it():
    envs = gym.make_vec(TRACKING, num_envs=len(MIXED), noise_model=MIXED, **SHORT).unwrapped
    assert [model.spec for model in envs.noise_models] == MIXED
    levels = []
    for index, spec in enumerate(MIXED):
        single = gym.make(TRACKING, noise_model=spec, **SHORT).unwrapped
        levels.append(envs.measure_noise(seed=5, index=index))
        assert levels[-1] == single.measure_noise(seed=5)
        np.testing.assert_array_equal(
            envs.calibrate(n_poses=8, seed=2, index=index).fundamental_matrix,
            single.calibrate(n_poses=8, seed=2).fundamental_matrix,
        )
    # The models differ in what a still rig shows: no added noise measures the detection error only.
    assert levels[0] == levels[-1] < 0.2 < min(levels[1:-1])


def test_a_per_env_noise_of_the_wrong_length_or_with_both_keywords_is_refused():
    with pytest.raises(
        ValueError, match=r"noise_model must be one spec for every env or a sequence of num_envs=3 of them, got 2"
    ):
        gym.make_vec(TRACKING, num_envs=3, noise_model=["0", "0.5"])
    with pytest.raises(ValueError, match=r"noise_std must be one std \(px\) for every env .* num_envs=2 .*, got 3"):
        gym.make_vec(TRACKING, num_envs=2, noise_std=(0.0, 0.5, 1.0))
    with pytest.raises(ValueError, match="env 1: give noise_std or noise_model, not both"):
        gym.make_vec(TRACKING, num_envs=2, noise_std=[0.0, 0.5], noise_model="student_t")
    with pytest.raises(ValueError, match="env 2: noise_std must be"):
        gym.make_vec(TRACKING, num_envs=3, noise_std=[0.0, 0.5, -1.0])


@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
def test_teach_noise_action_delay_and_lost_dots_match_the_single_env(env_id):
    assert_vector_matches_single(env_id, noise_std=0.5, teach_noise=True, action_delay=2)
    # Outliers of 300 px put dots out of the images: the termination path, its clipping and its info.
    ends = assert_vector_matches_single(env_id, n_steps=12, noise_model="contaminated(p=0.05,outlier=300)", n_points=3)
    assert ends >= 3


def test_the_positioning_time_limit_and_success_match_the_single_env():
    assert assert_vector_matches_single(POSITIONING, n_steps=14, max_episode_steps=5, tolerance=400.0) >= 3


def test_the_rendered_mode_matches_the_single_env():
    assert_vector_matches_single(TRACKING, n_envs=2, n_steps=9, feature_mode="rendered", noise_std=0.5)


def test_privileged_channels_are_batched_per_env(vector_and_singles):
    envs, singles = vector_and_singles(TRACKING, 3, 4, noise_std=0.5, **SHORT)
    actions = np.random.default_rng(0).uniform(-1, 1, (3, 3)).astype(np.float32)
    envs.step(actions)
    for index, env in enumerate(singles):
        env.step(actions[index])
    jacobians, future = envs.unwrapped.true_jacobian(), envs.unwrapped.future_desired(2)
    assert jacobians.shape == (3, 20, 3) and future.shape == (3, 20)
    for index, env in enumerate(singles):
        np.testing.assert_allclose(jacobians[index], env.unwrapped.true_jacobian(), atol=1e-12)
        np.testing.assert_array_equal(future[index], env.unwrapped.future_desired(2))
        assert envs.unwrapped.measure_noise(seed=3, index=index) == env.unwrapped.measure_noise(seed=3)
    np.testing.assert_array_equal(
        envs.unwrapped.calibrate(n_poses=8, seed=1, index=2).fundamental_matrix,
        singles[2].unwrapped.calibrate(n_poses=8, seed=1).fundamental_matrix,
    )
    with pytest.raises(ValueError, match="index must be an integer in \\[0, 2\\]"):
        envs.unwrapped.calibrate(index=3)


def test_render_shows_the_first_env_and_bad_actions_change_nothing():
    envs = gym.make_vec(TRACKING, num_envs=2, render_mode="rgb_array", **SHORT)
    single = gym.make(TRACKING, render_mode="rgb_array", **SHORT)
    envs.reset(seed=0), single.reset(seed=0)
    action = np.full((2, 3), 0.2, np.float32)
    envs.step(action), single.step(action[0])
    np.testing.assert_array_equal(envs.render(), single.render())
    before = envs.unwrapped.joints
    for bad in (np.zeros((3, 3)), np.full((2, 3), np.nan), "left"):
        with pytest.raises(ValueError, match="actions must be"):
            envs.step(bad)
    np.testing.assert_array_equal(envs.unwrapped.joints, before)
    assert envs.observation_space["features"].shape == (2, 20) and envs.action_space.shape == (2, 3)


@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
def test_bad_reset_arguments_and_actions_raise_value_error_and_change_nothing(env_id):
    """Every refused call names its argument, and the envs then step as a fresh batch under the same actions."""
    options = options_for(env_id, noise_std=[0.0, 0.5], render_mode="rgb_array")
    envs, twin = gym.make_vec(env_id, num_envs=2, **options), gym.make_vec(env_id, num_envs=2, **options)
    envs.reset(seed=[np.int64(5), np.int64(6)])  # numpy's integers, as a single seed's
    twin.reset(seed=5)
    actions = np.random.default_rng(5).uniform(-1, 1, (12, 2, 3)).astype(np.float32)
    for step, action in enumerate(actions):
        for seed, reset_options, named in (
            ([5, -1], None, r"seed\[1\] must be an integer >= 0"),
            ([5, 1.5], None, r"seed\[1\] must be an integer >= 0"),
            ([1, 2, 3], None, "a list of 2 seeds, got 3"),
            (-1, None, r"seed must be None, an integer >= 0 \(env i then gets seed \+ i\) or a list of 2 seeds"),
            (np.array([5, 6]), None, "or a list of 2 seeds, got array"),
            (None, {"resetmask": np.array([True, False])}, "options may only hold 'reset_mask', got 'resetmask'"),
            (None, [1], "options must be None or a dict"),
            (None, {"reset_mask": np.array([1, 0])}, r"reset_mask'\] must be a boolean array of shape \(2,\)"),
            (None, {"reset_mask": np.zeros(2, bool)}, r"reset_mask'\] must hold at least one True value"),
        ):
            with pytest.raises(ValueError, match=named):
                envs.reset(seed=seed, options=reset_options)
        for bad in (np.zeros((2, 3), complex), np.full((2, 3), np.inf), np.zeros(3)):
            with pytest.raises(ValueError, match="actions must be"):
                envs.step(bad)
        got, expected = envs.step(action), twin.step(action)
        for key in expected[0]:
            np.testing.assert_array_equal(got[0][key], expected[0][key], err_msg=f"step {step} {key}")
        for got_values, expected_values in zip(got[1:4], expected[1:4], strict=True):
            np.testing.assert_array_equal(got_values, expected_values)
    np.testing.assert_array_equal(envs.render(), twin.render())


@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
def test_a_reset_without_a_seed_continues_each_envs_stream_as_the_single_envs_does(env_id):
    """Seeded once, then reset() per episode (Gymnasium's usage): env i runs the single env seeded
    s + i and reset without a seed, whatever the steps in between."""
    options = options_for(env_id, noise_std=0.5)
    envs = gym.make_vec(env_id, num_envs=2, **options)
    singles = [gym.make(env_id, **options) for _ in range(2)]
    got = [envs.reset(seed=7)[0]]
    expected = [[single.reset(seed=7 + index)[0] for index, single in enumerate(singles)]]
    envs.step(np.full((2, 3), 0.3)), [single.step(np.full(3, 0.3)) for single in singles]
    for _ in range(2):
        got.append(envs.reset()[0])
        expected.append([single.reset()[0] for single in singles])
    for episode, (observation, single_observations) in enumerate(zip(got, expected, strict=True)):
        for index, single_observation in enumerate(single_observations):
            for key, value in single_observation.items():
                np.testing.assert_array_equal(observation[key][index], value, err_msg=f"{episode} {index} {key}")


def test_a_step_or_a_masked_reset_before_the_first_reset_is_refused():
    envs = gym.make_vec(TRACKING, num_envs=2)
    with pytest.raises(gym.error.ResetNeeded):
        envs.step(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="needs a first reset"):
        envs.reset(options={"reset_mask": np.array([True, False])})
    observation, _ = envs.reset(seed=0)
    single, _ = gym.make(TRACKING).reset(seed=1)
    np.testing.assert_array_equal(observation["features"][1], single["features"])


@pytest.mark.parametrize("n_points", [2, 3, 5])
def test_batched_projection_and_reward_have_the_single_env_bits(n_points):
    """The vector env's batched pieces against the single env's, bit for bit, for batches of 1 to many."""
    from vs_gym.envs.stereo_servo_env import feature_error, feature_errors
    from vs_gym.rig import StereoRig
    from vs_gym.target import DotTarget

    rig = StereoRig(target=DotTarget(n_points=n_points))
    rng = np.random.default_rng(n_points)
    for size in (1, 2, 3, 17, 256):
        poses = rig.stage.sample_positions(rng, size, margin=-0.2)  # beyond the ranges too
        projected = rig.features_at_each(poses)
        single = np.array([rig.features_at(*pose) for pose in poses.tolist()])
        np.testing.assert_array_equal(projected.view(np.int64), single.view(np.int64))
        desired = projected + rng.normal(0.0, 3.0, projected.shape)
        errors = feature_errors(desired, projected, 1.0 / (2 * n_points))
        expected = [feature_error(d, f, 1.0 / (2 * n_points)) for d, f in zip(desired, projected, strict=True)]
        np.testing.assert_array_equal(errors, expected)


def test_a_batch_of_one_env_matches_the_single_env():
    assert_vector_matches_single(TRACKING, n_envs=1, noise_std=0.5)
    assert_vector_matches_single(POSITIONING, n_envs=1, n_steps=14, max_episode_steps=5, tolerance=400.0)


def test_envs_in_and_out_of_step_draw_their_next_chunk_of_noise_like_the_single_env(vector_and_singles):
    # Positioning draws 128 measurements at a time: 140 steps cross a chunk inside an episode
    # with every env in step (the sliced path).
    assert_vector_matches_single(POSITIONING, n_envs=2, n_steps=140, max_episode_steps=300, noise_std=0.5)
    # A masked reset of env 0 after 20 steps puts the envs out of step (the gathered path) before
    # each crosses its chunk; env 0 then runs as a single env reset without a seed.
    options = {"max_episode_steps": 300, "noise_std": 0.5}
    actions = np.random.default_rng(3).uniform(-1, 1, (150, 2, 3)).astype(np.float32)
    envs, singles = vector_and_singles(POSITIONING, 2, 7, **options)
    for step, action in enumerate(actions):
        if step == 20:
            observation, _ = envs.reset(options={"reset_mask": np.array([True, False])})
            single_observation, _ = singles[0].reset()
            np.testing.assert_array_equal(observation["features"][0], single_observation["features"])
        observation, reward, terminated, _, _ = envs.step(action)
        assert not terminated.any()
        for index, env in enumerate(singles):
            single_observation, single_reward, *_ = env.step(action[index])
            for key in single_observation:
                np.testing.assert_array_equal(observation[key][index], single_observation[key], err_msg=f"{step} {key}")
            assert reward[index] == single_reward
    assert envs.unwrapped._common_step is None  # the gathered path was taken


@pytest.mark.parametrize("env_id", [TRACKING, POSITIONING])
def test_changing_a_returned_observation_in_place_changes_nothing_the_env_returns_or_draws_later(env_id):
    """A user's in-place change of an observation's arrays must not reach a masked reset's untouched
    envs, nor the render: against a twin env stepped alike whose observations are left alone."""
    options = {"noise_std": 0.5, "render_mode": "rgb_array", "max_episode_steps": 300}
    changed, twin = (gym.make_vec(env_id, num_envs=3, **options) for _ in range(2))
    actions = np.random.default_rng(5).uniform(-1, 1, (12, 3, 3))
    for envs in (changed, twin):
        envs.reset(seed=40)
    for action in actions:
        observation, *_ = changed.step(action)
        for value in observation.values():
            value[:] = -1.0  # the user's arrays, overwritten
        twin_observation, *_ = twin.step(action)
    np.testing.assert_array_equal(changed.render(), twin.render())
    mask = {"reset_mask": np.array([True, False, True])}
    got, _ = changed.reset(options=mask)
    expected, _ = twin.reset(options=mask)
    for key in expected:
        np.testing.assert_array_equal(got[key], expected[key], err_msg=key)
    # The untouched env's rows are its last step's (the twin's), not the changed arrays.
    np.testing.assert_array_equal(got["features"][1], twin_observation["features"][1])
    np.testing.assert_array_equal(changed.render(), twin.render())


def test_changing_a_single_envs_observation_in_place_leaves_its_render_alone():
    changed, twin = (gym.make(TRACKING, noise_std=0.5, render_mode="rgb_array") for _ in range(2))
    for env in (changed, twin):
        env.reset(seed=8)
    for action in np.random.default_rng(6).uniform(-1, 1, (6, 3)):
        observation, *_ = changed.step(action)
        observation["features"][:] = 0.0
        twin.step(action)
    np.testing.assert_array_equal(changed.render(), twin.render())
