"""The world composed of stage, measurement and task: custom kinematics, registries, the task's two forms."""

import math

import gymnasium as gym
import numpy as np
import pytest

import vs_gym
from vs_gym.envs.stereo_servo_env import StereoServoEnv
from vs_gym.imaging import FeatureSensor, ProjectedSensor, available_sensors, make_sensor, register_sensor
from vs_gym.rig import StereoRig
from vs_gym.stage import DEG, FEW_POSES, Stage
from vs_gym.tasks import PositioningTask, Task, TrackingTask, available_tasks, make_task, register_task

TRACKING, POSITIONING = vs_gym.ENV_IDS


class LiftStage(Stage):
    """Other kinematics: the carriage lifts the tilt axis along world y, and the roll turns the
    plate about the world z axis *before* the tilt (roll about the arm's axis only at tilt 0).

    A point (x, y) of the plate: R_x(t) @ (R_z(r) (x, y, 0) + (0, 0, L)) composed as
    R_z(r) applied in the world after the tilt: X = R_z(r) R_x(t) (x, y, L) + (0, q0, 0).
    """

    n_terms = 13

    @staticmethod
    def _terms(carriage, tilt, roll, cos, sin, one):
        tilt, roll = tilt * DEG, roll * DEG
        ct, st, cr, sr = cos(tilt), sin(tilt), cos(roll), sin(roll)
        # R_z(r) R_x(t) = [[cr, -sr ct, sr st], [sr, cr ct, -cr st], [0, st, ct]]
        return (cr, sr * ct, sr * st, sr, cr * ct, cr * st, st, ct, carriage, one, sr, cr, 0.0 * cr)

    def joint_terms_derivative(self, joint_positions):
        q = np.asarray(joint_positions, dtype=float).reshape(-1, 3)
        step = 1e-6
        # Central differences of the terms: the test checks the Jacobian against differences
        # of the *features*, an independent quantity.
        columns = []
        for joint in range(3):
            offset = np.zeros(3)
            offset[joint] = step
            columns.append((self.joint_terms(q + offset) - self.joint_terms(q - offset)) / (2 * step))
        return np.stack(columns, axis=1)

    @property
    def plate_basis(self):
        basis = np.zeros((4, 4, self.n_terms))
        L = self.arm_length
        # x axis (first column of R_z R_x): (cr, sr, 0)
        basis[0, 0, 0], basis[0, 1, 3] = 1.0, 1.0
        # y axis: (-sr ct, cr ct, st)
        basis[1, 0, 1], basis[1, 1, 4], basis[1, 2, 6] = -1.0, 1.0, 1.0
        # normal: (sr st, -cr st, ct)
        basis[2, 0, 2], basis[2, 1, 5], basis[2, 2, 7] = 1.0, -1.0, 1.0
        # centre: L * normal + (0, q0, 0), homogeneous 1
        basis[3, 0, 2], basis[3, 1, 5], basis[3, 2, 7] = L, -L, L
        basis[3, 1, 8], basis[3, 3, 9] = 1.0, 1.0
        return basis


def lift_world_dots(rig, q):
    """The dots of :class:`LiftStage` composed from rotation matrices (independent of its basis)."""
    tilt, roll = math.radians(q[1]), math.radians(q[2])
    rx = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
    rz = np.array([[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0], [0, 0, 1]])
    local = rig.target.local_points() + [0.0, 0.0, rig.stage.arm_length]
    return local @ (rz @ rx).T + [0.0, q[0], 0.0]


def test_a_custom_stage_changes_the_features_and_the_jacobian_consistently():
    default, lifted = StereoRig(), StereoRig(stage=LiftStage())
    poses = lifted.stage.sample_positions(np.random.default_rng(0), 8, margin=0.2)
    for q in poses:
        expected = np.concatenate([camera.project(lift_world_dots(lifted, q)).ravel() for camera in lifted.cameras])
        np.testing.assert_allclose(lifted.features(q), expected, atol=1e-9)
        assert np.abs(lifted.features(q) - default.features(q)).max() > 1.0
        numeric = np.column_stack(
            [
                (lifted.features(q + 1e-4 * np.eye(3)[j]) - lifted.features(q - 1e-4 * np.eye(3)[j])) / 2e-4
                for j in range(3)
            ]
        )
        np.testing.assert_allclose(lifted.jacobian(q), numeric, atol=1e-4, rtol=1e-5)
        assert np.abs(lifted.jacobian(q) - default.jacobian(q)).max() > 0.1
    np.testing.assert_allclose(lifted.features_many(poses), [lifted.features(q) for q in poses], atol=1e-9)
    np.testing.assert_allclose(lifted.jacobian_many(poses), [lifted.jacobian(q) for q in poses], atol=1e-12)
    rotation, position = lifted.stage.plate_pose(poses[0])
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(
        lifted.target.world_points(rotation, position), lift_world_dots(lifted, poses[0]), atol=1e-9
    )


@pytest.mark.parametrize("env_id", vs_gym.ENV_IDS)
def test_an_env_with_a_custom_stage_servoes_on_its_kinematics(env_id):
    options = {"n_trajectories": 2, "points_per_trajectory": 5} if env_id == TRACKING else {}
    env = gym.make(env_id, stage=LiftStage(), detection_std=0.0, **options).unwrapped
    observation, _ = env.reset(seed=1)
    np.testing.assert_allclose(observation["features"], env.rig.features(observation["joints"]), atol=1e-9)
    step = np.linalg.lstsq(env.true_jacobian(), observation["desired"] - observation["features"], rcond=None)[0]
    np.testing.assert_allclose(env.true_jacobian(), StereoRig(stage=LiftStage()).jacobian(env.joints), atol=1e-12)
    observation, *_ = env.step(np.clip(step / env.joint_step_limit, -1, 1).astype(np.float32))
    np.testing.assert_allclose(observation["features"], env.rig.features(observation["joints"]), atol=1e-9)


def test_the_default_stage_terms_derivative_matches_finite_differences():
    stage = Stage()
    q = stage.sample_positions(np.random.default_rng(2), 5)
    for joint in range(3):
        offset = 1e-6 * np.eye(3)[joint]
        numeric = (stage.joint_terms(q + offset) - stage.joint_terms(q - offset)) / 2e-6
        np.testing.assert_allclose(stage.joint_terms_derivative(q)[:, joint], numeric, atol=1e-8)
    np.testing.assert_array_equal(stage.joint_terms_at(*q[0].tolist()), stage.joint_terms(q[:1])[0])


@pytest.mark.parametrize("stage", [Stage(), LiftStage()], ids=["default", "lift"])
def test_the_joint_terms_of_few_and_of_many_poses_are_those_of_each_pose(stage):
    """Up to FEW_POSES rows come from floats, more from numpy's arrays: every row is joint_terms_at's bits."""
    rng = np.random.default_rng(4)
    for size in (0, 1, 2, FEW_POSES, FEW_POSES + 1, 300):
        q = stage.sample_positions(rng, size, margin=-0.3)  # beyond the ranges too
        terms = stage.joint_terms(q)
        assert terms.shape == (size, stage.n_terms) and terms.dtype == np.float64
        expected = np.array([stage.joint_terms_at(*pose) for pose in q.tolist()]).reshape(size, stage.n_terms)
        np.testing.assert_array_equal(terms.view(np.int64), expected.view(np.int64))


@pytest.mark.parametrize(
    "task", [TrackingTask(2, 5, 3), TrackingTask(1, 2, 0), PositioningTask(1.5)], ids=["tracking", "no-warmup", "pos"]
)
def test_the_task_status_of_one_env_and_of_a_batch_agree(task):
    steps = np.arange(0, 20)
    errors = np.linspace(0.2, 3.0, len(steps))
    terminated, entries = task.status_many(steps, errors)
    for index, (step, error) in enumerate(zip(steps.tolist(), errors.tolist(), strict=True)):
        info = {}
        assert task.status(step, error, info) == terminated[index]
        assert set(info) == set(task.info_keys) == set(entries)
        for key, value in info.items():
            assert value == entries[key][index] and type(value) is type(
                entries[key][index].item() if hasattr(entries[key][index], "item") else entries[key][index]
            )


@pytest.mark.parametrize(
    "task", [TrackingTask(2, 5, 3), TrackingTask(1, 2, 0), PositioningTask(1.5)], ids=["tracking", "no-warmup", "pos"]
)
def test_the_task_status_of_a_batch_in_step_is_its_status_many(task):
    errors = np.linspace(0.2, 3.0, 7)
    for step in range(0, 20):
        terminated, entries = task.status_in_step(step, errors)
        expected_terminated, expected = task.status_many(np.full(len(errors), step), errors)
        np.testing.assert_array_equal(terminated, expected_terminated)
        assert terminated.dtype == np.bool_ and set(entries) == set(expected)
        for key, value in expected.items():
            np.testing.assert_array_equal(entries[key], value)
            assert entries[key].dtype == value.dtype, key


def test_tasks_and_sensors_are_registries_whose_classes_check_their_options():
    assert {"tracking", "positioning"} <= set(available_tasks())
    assert make_task("tracking(n_trajectories=2,warmup_steps=0)").episode_length == 60
    with pytest.raises(ValueError, match="n_trajectories must be an integer >= 1"):
        make_task("tracking(n_trajectories=0)")
    with pytest.raises(ValueError, match="tracking has no option tolerance; its options are n_trajectories"):
        make_task("tracking", tolerance=1)
    with pytest.raises(ValueError, match="task must be one of"):
        make_task("dance")
    with pytest.raises(ValueError, match="already registered"):
        register_task("tracking", PositioningTask)

    class OneShot(PositioningTask):
        name = "one_shot"

        def status(self, step_index, feature_error, info):
            super().status(step_index, feature_error, info)
            return step_index >= 1

        def status_many(self, step_index, feature_error):
            return step_index >= 1, super().status_many(step_index, feature_error)[1]

    register_task("one_shot", OneShot, replace=True)
    env = StereoServoEnv(task="one_shot(tolerance=0.5)")
    env.reset(seed=0)
    assert env.step(np.zeros(3, np.float32))[2] is True and isinstance(env.task, Task)

    assert available_sensors()[:2] == ["projected", "rendered"]
    rig = StereoRig()
    assert make_sensor("projected", rig, detection_std=None).detection_std == 0.1
    with pytest.raises(
        ValueError, match="has no option image_noise_std \\(image_noise_std applies to feature_mode='rendered'\\)"
    ):
        make_sensor("projected", rig, image_noise_std=2)
    with pytest.raises(ValueError, match="feature_mode must be one of 'projected', 'rendered'"):
        make_sensor("drawn", rig)
    with pytest.raises(ValueError, match="FeatureSensor"):
        register_sensor("bad", object)

    class Biased(ProjectedSensor):
        additive = False  # its measurement is not the projection plus its draws

        def measure_drawn(self, joint_positions, draws):
            return super().measure_drawn(joint_positions, draws) + 1.0

    register_sensor("biased", Biased, replace=True)
    assert issubclass(Biased, FeatureSensor)
    biased = StereoServoEnv(feature_mode="biased", detection_std=0.0)
    observation, _ = biased.reset(seed=0)
    np.testing.assert_allclose(observation["features"], biased.rig.features(observation["joints"]) + 1.0, atol=1e-9)
