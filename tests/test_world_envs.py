"""The Gymnasium environments: checkers, seeding, pickling, vector envs, validation and the task's rules."""

import copy
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import vs_gym
from vs_gym.envs import StereoPositioningEnv, StereoTrackingEnv

TRACKING, POSITIONING = vs_gym.ENV_IDS
SHORT = {"n_trajectories": 2, "points_per_trajectory": 5}  # a short tracking episode: 3 + 10 steps


def make(env_id, **kwargs):
    if env_id == TRACKING:
        kwargs = {**SHORT, **kwargs}
    return gym.make(env_id, **kwargs)


def rollout(env, actions, seed):
    observation, info = env.reset(seed=seed)
    records = [(observation, info)]
    for action in actions:
        observation, reward, terminated, truncated, info = env.step(action)
        records.append((observation, info, reward, terminated, truncated))
        if terminated or truncated:
            break
    return records


def assert_same_records(a, b):
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        for key in ra[0]:
            np.testing.assert_array_equal(ra[0][key], rb[0][key])
        assert ra[1].keys() == rb[1].keys()
        for key in ra[1]:
            np.testing.assert_array_equal(ra[1][key], rb[1][key])
        assert ra[2:] == rb[2:]


def actions_for(seed, n=12):
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 3)).astype(np.float32)


def true_jacobian_action(env, observation):
    unwrapped = env.unwrapped
    step = np.linalg.lstsq(unwrapped.true_jacobian(), observation["desired"] - observation["features"], rcond=None)[0]
    return np.clip(step / unwrapped.joint_step_limit, -1, 1).astype(np.float32)


# --- checkers ---------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
@pytest.mark.parametrize("feature_mode", ["projected", "rendered"])
def test_gymnasium_and_sb3_checkers_pass_without_warnings(env_id, feature_mode):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = make(env_id, feature_mode=feature_mode, render_mode="rgb_array")
        gymnasium_check_env(env.unwrapped)  # includes the render check
        sb3_check_env(make(env_id, feature_mode=feature_mode).unwrapped, warn=True)
        # through gym.make's wrappers too (the passive checker warns on shared data)
        rollout(make(env_id, feature_mode=feature_mode), actions_for(0, 3), seed=0)


def test_default_tracking_episode_passes_the_checker():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gymnasium_check_env(gym.make(TRACKING, n_points=3, noise_std=0.5, render_mode="rgb_array").unwrapped)


# --- seeding, pickling, vectorisation ----------------------------------------------------------
@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
@pytest.mark.parametrize("feature_mode", ["projected", "rendered"])
def test_same_seed_same_rollout_other_seed_differs(env_id, feature_mode):
    actions = actions_for(1)
    first = rollout(make(env_id, noise_std=0.5, feature_mode=feature_mode), actions, seed=3)
    second = rollout(make(env_id, noise_std=0.5, feature_mode=feature_mode), actions, seed=3)
    assert_same_records(first, second)
    other = rollout(make(env_id, noise_std=0.5, feature_mode=feature_mode), actions, seed=4)
    assert not np.array_equal(first[0][0]["desired"], other[0][0]["desired"])


def test_reset_without_seed_continues_the_stream_reproducibly():
    a, b = make(TRACKING, noise_std=0.5), make(TRACKING, noise_std=0.5)
    a.reset(seed=7), b.reset(seed=7)
    second_a, second_b = a.reset()[0], b.reset()[0]
    np.testing.assert_array_equal(second_a["desired"], second_b["desired"])


@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
@pytest.mark.parametrize("feature_mode", ["projected", "rendered"])
def test_envs_pickle_and_keep_stepping_identically(env_id, feature_mode):
    env = make(env_id, noise_std=0.5, feature_mode=feature_mode)
    env.reset(seed=5)
    for action in actions_for(2, 3):
        env.step(action)
    clone = pickle.loads(pickle.dumps(env))
    for action in actions_for(3, 5):
        expected, got = env.step(action), clone.step(action)
        for key in expected[0]:
            np.testing.assert_array_equal(expected[0][key], got[0][key])
        assert expected[1:4] == got[1:4]


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec_works(mode):
    envs = gym.make_vec(TRACKING, num_envs=2, vectorization_mode=mode, noise_std=0.5, **SHORT)
    try:
        observations, _ = envs.reset(seed=[11, 12])
        assert observations["features"].shape == (2, 20) and observations["joints"].shape == (2, 3)
        single = make(TRACKING, noise_std=0.5).reset(seed=12)[0]
        np.testing.assert_array_equal(observations["desired"][1], single["desired"])
        for _ in range(20):  # past an episode end: autoreset
            observations, rewards, terminated, truncated, infos = envs.step(envs.action_space.sample())
        assert rewards.shape == (2,) and observations["desired"].shape == (2, 20)
    finally:
        envs.close()


# --- validation ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, name, allowed",
    [
        ({"n_points": 1}, "n_points", "[2, 5]"),
        ({"n_points": 6}, "n_points", "[2, 5]"),
        ({"noise_std": -0.5}, "noise_std", ">= 0"),
        ({"feature_mode": "raytraced"}, "feature_mode", "projected"),
        ({"detection_std": -1.0}, "detection_std", ">= 0"),
        ({"feature_mode": "rendered", "detection_std": 0.1}, "detection_std", "projected"),
        ({"image_noise_std": 2.0}, "image_noise_std", "rendered"),
        ({"feature_mode": "rendered", "image_noise_std": -2.0}, "image_noise_std", ">= 0"),
    ],
)
@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
def test_bad_arguments_raise_value_error_naming_them(env_id, kwargs, name, allowed):
    with pytest.raises(ValueError, match=name) as raised:
        make(env_id, **kwargs)
    assert allowed in str(raised.value)


@pytest.mark.parametrize(
    "kwargs, name",
    [({"n_trajectories": 0}, "n_trajectories"), ({"warmup_steps": -1}, "warmup_steps"), ({"bow": 0.9}, "bow")],
)
def test_bad_tracking_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make(TRACKING, **kwargs)


@pytest.mark.parametrize("env_class", [StereoTrackingEnv, StereoPositioningEnv])
def test_unknown_render_mode(env_class):
    with pytest.raises(ValueError, match="render_mode") as raised:
        env_class(render_mode="ansi")
    assert "rgb_array" in str(raised.value)


def test_bad_tolerance():
    with pytest.raises(ValueError, match="tolerance"):
        make(POSITIONING, tolerance=0.0)


BAD_ACTIONS = [
    np.zeros(2, np.float32),
    np.zeros((3, 1), np.float32),
    np.zeros(4),
    np.array([np.nan, 0, 0], np.float32),
    np.array([0, np.inf, 0]),
    [0.1, -np.inf, 0.2],
    "left",
    None,
    np.array([0.1, 0.2j, 0.0]),  # numpy's conversion to floats would drop the imaginary part
]


@pytest.mark.parametrize("bad_action", BAD_ACTIONS, ids=range(len(BAD_ACTIONS)))
@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
def test_a_rejected_action_raises_and_leaves_the_state_unchanged(env_id, bad_action):
    env, twin = make(env_id, noise_std=0.5), make(env_id, noise_std=0.5)
    env.reset(seed=2), twin.reset(seed=2)
    env.step(np.full(3, 0.3, np.float32)), twin.step(np.full(3, 0.3, np.float32))
    state_before = copy.deepcopy(env.unwrapped.__dict__)
    with pytest.raises(ValueError, match="action") as raised:
        env.step(bad_action)
    assert "(3,)" in str(raised.value) and "[-1, 1]" in str(raised.value)
    state_after = env.unwrapped.__dict__
    assert state_after["_q"] == state_before["_q"] and state_after["_step_index"] == state_before["_step_index"]
    assert state_after["_draw_row"] == state_before["_draw_row"]
    for action in actions_for(4, 6):
        expected, got = twin.step(action), env.step(action)
        for key in expected[0]:
            np.testing.assert_array_equal(expected[0][key], got[0][key])
        assert expected[1:4] == got[1:4]


@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
def test_bad_reset_arguments_raise_value_error_and_change_nothing(env_id):
    env, twin = make(env_id, noise_std=0.5), make(env_id, noise_std=0.5)
    env.reset(seed=np.int64(4)), twin.reset(seed=4)  # numpy's integers are seeds too
    for seed, options, named in (
        (-1, None, "seed must be an integer >= 0"),
        (1.5, None, "seed must be an integer >= 0"),
        (None, {"reset_mask": np.array([True])}, "options must be None or an empty dict"),
        (None, [1], "options must be None or an empty dict"),
    ):
        with pytest.raises(ValueError, match=named):
            env.reset(seed=seed, options=options)
    for action in actions_for(4, 6):
        expected, got = twin.step(action), env.step(action)
        for key in expected[0]:
            np.testing.assert_array_equal(expected[0][key], got[0][key])
        assert expected[1:4] == got[1:4]
    env.reset(seed=4, options={})  # an empty options dict is Gymnasium's checkers' and SB3's
    twin.reset(seed=4)
    np.testing.assert_array_equal(env.step(np.zeros(3))[0]["features"], twin.step(np.zeros(3))[0]["features"])


def test_out_of_range_actions_are_clipped_and_flagged():
    env = make(TRACKING)
    observation, _ = env.reset(seed=0)
    limit = env.unwrapped.joint_step_limit
    _, _, _, _, info = env.step(np.array([0.5, 0.0, 0.0], np.float32))
    assert not info["step_clipped"]
    np.testing.assert_allclose(info["move"], [0.5 * limit[0], 0.0, 0.0], atol=1e-6)
    _, _, _, _, info = env.step(np.array([-3.0, 0.2, 7.0], np.float32))
    assert info["step_clipped"] and not info["at_joint_limit"]
    np.testing.assert_allclose(info["move"], [-limit[0], 0.2 * limit[1], limit[2]], atol=1e-6)


def test_joint_limits_stop_the_stage_and_are_flagged():
    env = make(TRACKING, n_trajectories=20)
    observation, _ = env.reset(seed=0)
    upper = env.unwrapped.rig.stage.upper_array
    flagged = False
    for _ in range(40):
        observation, _, _, _, info = env.step(np.ones(3, np.float32))
        flagged |= info["at_joint_limit"]
        assert np.all(observation["joints"] <= upper)
    np.testing.assert_allclose(observation["joints"], upper)
    assert flagged and not info["step_clipped"]
    np.testing.assert_array_equal(info["move"], np.zeros(3))


# --- the task -----------------------------------------------------------------------------------
@pytest.mark.parametrize("feature_mode", ["projected", "rendered"])
def test_desired_features_are_the_measurement_at_the_reference_joints(feature_mode):
    options = {"detection_std": 0.0} if feature_mode == "projected" else {"image_noise_std": 0.0}
    env = make(TRACKING, noise_std=0.0, feature_mode=feature_mode, **options)
    observation, info = env.reset(seed=1)
    unwrapped = env.unwrapped
    for _ in range(13):
        reference = info["desired_joints"]
        if feature_mode == "projected":
            expected = unwrapped.rig.features(reference)
        else:
            expected = unwrapped.sensor.measure(reference, np.random.default_rng(0))
        np.testing.assert_allclose(observation["desired"], expected, atol=1e-9)
        observation, _, terminated, _, info = env.step(true_jacobian_action(env, observation))
    assert terminated


def test_warmup_holds_then_tracking_runs_through_every_reference():
    env = make(TRACKING, warmup_steps=3)
    observation, info = env.reset(seed=2)
    start = observation["joints"].copy()
    phases, references = [info["phase"]], [info["desired_joints"]]
    desired = [observation["desired"]]
    steps, terminated = 0, False
    while not terminated:
        observation, _, terminated, truncated, info = env.step(np.zeros(3, np.float32))
        steps += 1
        assert not truncated
        phases.append(info["phase"])
        references.append(info["desired_joints"])
        desired.append(observation["desired"])
    assert steps == env.unwrapped.episode_length == 3 + 2 * 5
    assert phases[:4] == ["warmup"] * 4 and phases[4:] == ["tracking"] * 10
    for k in range(4):  # reset and the three warm-up steps hold the first reference
        np.testing.assert_array_equal(references[k], start)
        np.testing.assert_array_equal(desired[k], desired[0])
    trajectories = env.unwrapped.trajectories
    np.testing.assert_array_equal(np.array(references[3:]), trajectories.joint_positions)


def test_tracking_info_indices():
    env = make(TRACKING, warmup_steps=1)
    env.reset(seed=0)
    seen = [env.step(np.zeros(3, np.float32))[4] for _ in range(11)]
    assert [(i["trajectory"], i["reference"]) for i in seen] == [(-1, -1)] + [(0, r) for r in range(1, 6)] + [
        (1, r) for r in range(1, 6)
    ]


def test_references_are_inside_the_ranges_and_visible():
    env = make(TRACKING, n_trajectories=30, noise_std=0.5)
    env.reset(seed=4)
    unwrapped = env.unwrapped
    references = unwrapped._desired_joints
    stage = unwrapped.rig.stage
    assert np.all(references >= stage.lower_array) and np.all(references <= stage.upper_array)
    assert all(unwrapped.rig.visible(q) for q in references)


@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
def test_common_random_numbers_across_different_actions(env_id):
    """Same seed, different actions: same desired features and the same noise realisation at every step."""
    a, b = make(env_id, noise_std=0.5), make(env_id, noise_std=0.5)
    records_a = rollout(a, actions_for(10), seed=8)
    records_b = rollout(b, 0.5 * actions_for(11), seed=8)
    rig = a.unwrapped.rig
    assert len(records_a) == len(records_b) > 5
    for step, (ra, rb) in enumerate(zip(records_a, records_b, strict=True)):
        assert step == 0 or not np.allclose(ra[0]["joints"], rb[0]["joints"])  # the stages went different ways
        np.testing.assert_array_equal(ra[0]["desired"], rb[0]["desired"])
        noise_a = ra[0]["features"] - rig.features(ra[0]["joints"])
        noise_b = rb[0]["features"] - rig.features(rb[0]["joints"])
        np.testing.assert_allclose(noise_a, noise_b, atol=1e-9)
        assert 0.1 < np.std(noise_a) < 1.5


def test_rendered_mode_consumes_the_same_randomness_whatever_the_actions():
    a, b = make(TRACKING, feature_mode="rendered"), make(TRACKING, feature_mode="rendered")
    records_a, records_b = rollout(a, actions_for(12), seed=1), rollout(b, -actions_for(12), seed=1)
    for ra, rb in zip(records_a, records_b, strict=True):
        np.testing.assert_array_equal(ra[0]["desired"], rb[0]["desired"])
    assert a.unwrapped._detection_rng.random() == b.unwrapped._detection_rng.random()
    assert a.unwrapped._noise_rng.random() == b.unwrapped._noise_rng.random()


def test_rendered_features_are_close_to_the_projected_ones():
    env = make(TRACKING, feature_mode="rendered")
    observation, _ = env.reset(seed=0)
    for action in actions_for(5, 5):
        observation, *_ = env.step(action)
        error = observation["features"] - env.unwrapped.rig.features(observation["joints"])
        assert np.sqrt(np.mean(error**2)) < 0.2


def test_reward_observation_and_info_are_consistent():
    env = make(TRACKING, n_points=3, noise_std=0.5)
    observation, _ = env.reset(seed=9)
    for action in actions_for(6, 8):
        observation, reward, _, _, info = env.step(action)
        assert env.observation_space.contains(observation)
        difference = (observation["desired"] - observation["features"]).reshape(-1, 2)
        assert info["feature_error"] == pytest.approx(np.mean(np.linalg.norm(difference, axis=1)))
        assert reward == -info["feature_error"] and isinstance(reward, float)
        assert info["joint_error"] == pytest.approx(np.linalg.norm(info["desired_joints"] - observation["joints"]))
        assert type(info["step_clipped"]) is bool and type(info["at_joint_limit"]) is bool


@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
def test_env_true_jacobian_matches_finite_differences(env_id):
    env = make(env_id)
    observation, _ = env.reset(seed=3)
    env.step(np.array([0.2, -0.4, 0.6], np.float32))
    joints, rig = env.unwrapped.joints, env.unwrapped.rig
    h = 1e-4
    numeric = np.column_stack(
        [(rig.features(joints + h * e) - rig.features(joints - h * e)) / (2 * h) for e in np.eye(3)]
    )
    np.testing.assert_allclose(env.unwrapped.true_jacobian(), numeric, atol=1e-5)


def test_a_dot_leaving_the_image_terminates_the_episode():
    from vs_gym.stage import Stage

    wide = Stage(lower=(-250.0, -20.0, -30.0), upper=(250.0, 20.0, 30.0))  # a carriage that can leave the view
    env = gym.make(TRACKING, stage=wide, n_trajectories=2, points_per_trajectory=50, bow=0.0)
    env.reset(seed=0)
    for _ in range(100):
        observation, _, terminated, _, info = env.step(np.ones(3, np.float32))
        assert env.observation_space.contains(observation)
        if terminated:
            break
    assert terminated and "termination_reason" in info


def test_a_gross_measurement_error_out_of_the_image_terminates_the_episode():
    from vs_gym.noise import ContaminatedGaussianNoise

    noise = ContaminatedGaussianNoise(inlier_std=0.5, outlier_probability=0.05, outlier_std=2000.0)
    env = make(TRACKING, noise_model=noise, n_trajectories=50)
    env.reset(seed=0)
    for _ in range(200):
        observation, _, terminated, _, info = env.step(np.zeros(3, np.float32))
        assert env.observation_space.contains(observation)
        if terminated:
            break
    assert terminated and "termination_reason" in info


# --- positioning -------------------------------------------------------------------------------
def test_positioning_succeeds_and_terminates_with_the_true_jacobian():
    env = make(POSITIONING, tolerance=1.0)
    observation, info = env.reset(seed=5)
    assert info["phase"] == "positioning" and not info["is_success"]
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        observation, _, terminated, truncated, info = env.step(true_jacobian_action(env, observation))
        steps += 1
    assert terminated and not truncated and info["is_success"] and steps < 100
    assert info["feature_error"] < 1.0


def test_positioning_is_truncated_at_100_steps():
    env = make(POSITIONING)
    env.reset(seed=6)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(np.zeros(3, np.float32))
        steps += 1
    assert truncated and not terminated and steps == 100 and not info["is_success"]


# --- issue 10: a clear error where a traceback was -----------------------------------------------
def _camera():
    from vs_gym.cameras import default_cameras

    return default_cameras()[0]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"bow": "x"}, "bow must be a finite number in [0, 0.5]"),
        ({"bow": None}, "bow must be a finite number in [0, 0.5]"),
        ({"bow": float("nan")}, "bow must be a finite number in [0, 0.5]"),
        ({"stage": "foo"}, "stage must be a vs_gym.stage.Stage"),
        ({"cameras": "foo"}, "cameras must be 2 vs_gym.cameras.PinholeCamera"),
        ({"cameras": (None, None)}, "cameras must be 2 vs_gym.cameras.PinholeCamera"),
        ({"n_trajectories": 2.0}, "n_trajectories must be an integer >= 1"),
        ({"n_trajectories": True}, "n_trajectories must be an integer >= 1"),
        ({"points_per_trajectory": "30"}, "points_per_trajectory must be an integer >= 2"),
        ({"n_points": 3.0}, "n_points must be an integer in [2, 5]"),
        ({"noise_std": "0.5"}, "noise_std must be a finite number >= 0 (px)"),
        ({"noise_model": "no_such_noise"}, "noise_model model must be one of"),
        ({"noise_model": "contaminated(p=2)"}, "contaminated: p must be a finite number in [0, 1]"),
        ({"noise_model": 0.5, "noise_std": 0.5}, "give noise_std or noise_model, not both"),
        ({"detection_std": "x"}, "detection_std must be a finite number >= 0 (px)"),
        ({"teach_noise": "yes"}, "teach_noise must be True or False"),
        ({"feature_mode": ["projected"]}, "feature_mode must be one of 'projected', 'rendered'"),
    ],
)
def test_bad_env_arguments_are_one_clear_value_error(kwargs, message):
    with pytest.raises(ValueError) as raised:
        make(TRACKING, **kwargs)
    assert message in str(raised.value)


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: __import__("vs_gym.stage").stage.Stage(lower="abc"), "lower must have 3 entries"),
        (lambda: __import__("vs_gym.stage").stage.Stage(max_step=(1.0, 2.0)), "max_step must have 3 entries"),
        (lambda: __import__("vs_gym.stage").stage.Stage(max_step=(1.0, 0.0, 1.0)), "max_step[1] must be a finite"),
        (lambda: __import__("vs_gym.stage").stage.Stage(upper=(60, "x", 30)), "upper[1] must be a finite number"),
        (lambda: __import__("vs_gym.stage").stage.Stage(arm_length="x"), "arm_length must be a finite number > 0"),
        (lambda: __import__("vs_gym.target").target.DotTarget(dot_diameter=None), "dot_diameter must be a finite"),
        (lambda: __import__("vs_gym.target").target.DotTarget(dot_centres="ab"), "dot_centres must be at least 2"),
        (lambda: _camera().__class__(np.eye(3), np.eye(3), np.zeros(3), width="x"), "width must be an integer >= 1"),
        (lambda: _camera().__class__(np.eye(2), np.eye(3), np.zeros(3)), "intrinsics must be a finite array"),
        (lambda: __import__("vs_gym.rig").rig.StereoRig(image_margin=-1), "image_margin must be a finite number >= 0"),
        (lambda: __import__("vs_gym.rig").rig.StereoRig(cameras=(_camera(),)), "cameras must be 2"),
    ],
)
def test_bad_stage_target_camera_and_rig_arguments(build, message):
    with pytest.raises(ValueError) as raised:
        build()
    assert message in str(raised.value)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"seed": "a"}, "seed must be an integer >= 0"),
        ({"seed": -1}, "seed must be an integer >= 0"),
        ({"n_poses": 3}, "n_poses must be an integer >= 4"),
        ({"n_poses": 30.0}, "n_poses must be an integer >= 4"),
    ],
)
def test_bad_calibration_arguments(kwargs, message):
    with pytest.raises(ValueError) as raised:
        make(TRACKING).unwrapped.calibrate(**kwargs)
    assert message in str(raised.value)


def test_bad_calibration_method_and_held_out_fraction():
    from vs_gym.calibration import calibrate_fundamental_matrix

    env = make(TRACKING).unwrapped
    with pytest.raises(ValueError, match="method must be one of '8point', 'ransac'"):
        calibrate_fundamental_matrix(env.rig, env.sensor, method="lmeds")
    with pytest.raises(ValueError, match=r"held_out_fraction must be a finite number in \(0, 0.9\]"):
        calibrate_fundamental_matrix(env.rig, env.sensor, held_out_fraction="x")


def test_bad_rendered_sensor_and_drawing_arguments():
    from vs_gym.rendered import RenderedSensor, measure_detection_error
    from vs_gym.rendering import draw_stereo_views

    env = make(TRACKING).unwrapped
    with pytest.raises(ValueError, match=r"tile_size must be an integer in \[8, 256\]"):
        RenderedSensor(env.rig, tile_size=4)
    with pytest.raises(ValueError, match="image_noise_std must be a finite number >= 0 \\(grey levels\\)"):
        RenderedSensor(env.rig, image_noise_std="2")
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        measure_detection_error(RenderedSensor(env.rig), 1, "a")
    with pytest.raises(ValueError, match=r"scale must be a finite number in \(0, 1\]"):
        draw_stereo_views(env.rig, np.zeros(20), np.zeros(20), scale="x")


def test_the_package_ships_its_type_marker():
    from importlib.resources import files

    assert files("vs_gym").joinpath("py.typed").is_file()
