"""Cameras, stage and rig against independent derivations (OpenCV, finite differences, plain chains)."""

import math

import cv2
import numpy as np
import pytest

from vs_gym.cameras import PinholeCamera, default_cameras, epipolar_distances, fundamental_matrix
from vs_gym.rig import StereoRig
from vs_gym.stage import Stage
from vs_gym.target import DotTarget


def random_poses(rig, n, seed):
    return rig.stage.sample_positions(np.random.default_rng(seed), n, margin=0.0)


def world_dots(rig, q):
    """The dot centres in the world by composing the chain joint by joint (not the rig's closed form)."""
    carriage, tilt, roll = q[0], math.radians(q[1]), math.radians(q[2])
    tilt_rotation = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
    roll_rotation = np.array([[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0], [0, 0, 1]])
    arm = np.array([0.0, 0.0, rig.stage.arm_length])
    local = np.column_stack([np.array(rig.target.dot_centres[: rig.n_points], float), np.zeros(rig.n_points)])
    return np.array([tilt_rotation @ (roll_rotation @ p + arm) + [carriage, 0, 0] for p in local])


@pytest.mark.parametrize("camera_index", [0, 1])
def test_camera_projection_matches_cv2_project_points(camera_index):
    camera = default_cameras()[camera_index]
    points = np.random.default_rng(3).uniform([-80, -60, -40], [80, 60, 120], size=(50, 3))
    rvec, _ = cv2.Rodrigues(camera.rotation)
    expected, _ = cv2.projectPoints(points, rvec, camera.translation, camera.intrinsics, np.zeros(5))
    np.testing.assert_allclose(camera.project(points), expected.reshape(-1, 2), atol=1e-9)


def test_look_at_puts_target_on_the_principal_point_and_y_down():
    camera = PinholeCamera.look_at([100.0, 50.0, 700.0], [0.0, 0.0, 80.0], focal_length=1200.0)
    np.testing.assert_allclose(camera.project([[0.0, 0.0, 80.0]])[0], [383.5, 287.5], atol=1e-9)
    above = camera.project([[0.0, 10.0, 80.0]])[0]
    assert above[1] < 287.5  # world up is image up
    np.testing.assert_allclose(camera.centre, [100.0, 50.0, 700.0], atol=1e-9)


def test_noise_free_features_satisfy_the_epipolar_constraint_with_the_true_f():
    rig = StereoRig()
    fundamental = fundamental_matrix(*rig.cameras)
    features = rig.features_many(random_poses(rig, 200, 0)).reshape(-1, 2, rig.n_points, 2)
    distances = epipolar_distances(fundamental, features[:, 0].reshape(-1, 2), features[:, 1].reshape(-1, 2))
    assert distances.max() < 1e-6
    # and the constraint is not trivially satisfied: a shifted point violates it
    shifted = epipolar_distances(fundamental, features[:, 0].reshape(-1, 2), features[:, 1].reshape(-1, 2) + [0, 3])
    assert shifted.min() > 0.5


def test_true_f_agrees_with_opencv_eight_point_on_exact_correspondences():
    rig = StereoRig()
    features = rig.features_many(random_poses(rig, 40, 1)).reshape(-1, 2, rig.n_points, 2)
    x1, x2 = features[:, 0].reshape(-1, 2), features[:, 1].reshape(-1, 2)
    estimated, _ = cv2.findFundamentalMat(x1, x2, cv2.FM_8POINT)
    estimated /= np.linalg.norm(estimated)
    true = rig.fundamental_matrix
    assert min(np.abs(estimated - true).max(), np.abs(estimated + true).max()) < 1e-6
    assert np.linalg.matrix_rank(true, tol=1e-9) == 2


@pytest.mark.parametrize("n_points", [2, 3, 5])
def test_rig_features_match_the_composed_chain_and_the_cameras(n_points):
    rig = StereoRig(target=DotTarget(n_points=n_points))
    for q in random_poses(rig, 20, n_points):
        world = world_dots(rig, q)
        expected = np.concatenate([camera.project(world).ravel() for camera in rig.cameras])
        np.testing.assert_allclose(rig.features(q), expected, atol=1e-9)
        rotation, position = rig.stage.plate_pose(q)
        np.testing.assert_allclose(rig.target.world_points(rotation, position), world, atol=1e-9)


def test_features_many_and_features_at_agree_with_features():
    rig = StereoRig()
    poses = random_poses(rig, 30, 2)
    many = rig.features_many(poses)
    for q, row in zip(poses, many, strict=True):
        np.testing.assert_allclose(rig.features(q), row, atol=1e-9)
        np.testing.assert_allclose(rig.features_at(*q.tolist()), row, atol=1e-9)


@pytest.mark.parametrize("n_points", [2, 5])
def test_true_jacobian_matches_central_finite_differences(n_points):
    rig = StereoRig(target=DotTarget(n_points=n_points))
    steps = np.array([1e-4, 1e-4, 1e-4])
    for q in random_poses(rig, 10, 7):
        numeric = np.column_stack(
            [
                (rig.features(q + steps[j] * np.eye(3)[j]) - rig.features(q - steps[j] * np.eye(3)[j])) / (2 * steps[j])
                for j in range(3)
            ]
        )
        np.testing.assert_allclose(rig.jacobian(q), numeric, atol=1e-5, rtol=1e-6)


def test_stage_derivatives_match_finite_differences():
    stage = Stage()
    q = np.array([12.0, -7.0, 18.0])
    _, _, d_rotation, d_position = stage.plate_pose_and_derivatives(q)
    for j in range(3):
        step = 1e-5 * np.eye(3)[j]
        (r_plus, p_plus), (r_minus, p_minus) = stage.plate_pose(q + step), stage.plate_pose(q - step)
        np.testing.assert_allclose(d_rotation[j], (r_plus - r_minus) / 2e-5, atol=1e-7)
        np.testing.assert_allclose(d_position[j], (p_plus - p_minus) / 2e-5, atol=1e-6)


def test_visibility_follows_the_image_margin():
    rig = StereoRig(target=DotTarget(n_points=2))
    features = rig.features([0.0, 0.0, 0.0])
    assert rig.features_visible(features)
    for index, value in [(0, 9.9), (1, 9.9), (2, 757.1), (7, 565.1)]:
        moved = features.copy()
        moved[index] = value
        assert not rig.features_visible(moved)
        assert not rig.features_visible_many(moved[None])[0]
    at_edge = features.copy()
    at_edge[0], at_edge[3] = 10.0, 565.0
    assert rig.features_visible(at_edge)


def test_every_pose_of_the_default_workspace_is_visible():
    rig = StereoRig()
    poses = random_poses(rig, 2000, 11)
    assert rig.features_visible_many(rig.features_many(poses)).all()


@pytest.mark.parametrize("n_points", [0, 1, 6, 2.5, True])
def test_target_rejects_n_points_outside_two_to_five(n_points):
    with pytest.raises(ValueError, match="n_points"):
        DotTarget(n_points=n_points)


def test_stage_rejects_bad_ranges_and_steps():
    with pytest.raises(ValueError, match="lower"):
        Stage(lower=(0, 0, 0), upper=(0, 1, 1))
    with pytest.raises(ValueError, match="max_step"):
        Stage(max_step=(1, 0, 1))
    with pytest.raises(ValueError, match="arm_length"):
        Stage(arm_length=-1.0)


def test_workspace_margin_is_a_lower_bound_of_the_distance_to_the_visibility_bounds():
    rig = StereoRig()
    margin = rig.workspace_margin()
    features = rig.features_many(random_poses(rig, 20000, 12))
    lower, upper = rig.image_lower + rig.image_margin, rig.image_upper - rig.image_margin
    distance = np.minimum(features - lower, upper - features).min()
    assert 0 < margin <= distance
    assert rig.workspace_margin(samples_per_joint=17) > margin  # a finer grid gives a tighter bound


def test_workspace_margin_is_negative_when_the_workspace_leaves_the_images():
    rig = StereoRig(stage=Stage(lower=(-250.0, -20.0, -30.0), upper=(250.0, 20.0, 30.0)))
    assert rig.workspace_margin() < 0
