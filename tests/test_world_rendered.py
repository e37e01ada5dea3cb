"""The rendered sensor against centroids computed independently, and against full-frame detection."""

import math

import cv2
import numpy as np
import pytest

from vs_gym.cameras import PinholeCamera, default_cameras
from vs_gym.rendered import RenderedSensor, measure_detection_error, projected_disc_centroids
from vs_gym.rig import StereoRig
from vs_gym.target import DotTarget


@pytest.fixture(scope="module")
def rig():
    return StereoRig()


@pytest.fixture(scope="module")
def sensor(rig):
    return RenderedSensor(rig)


def plate_frame(rig, q):
    """Plate rotation and dot centres by composing the joints (independent of the rig's closed forms)."""
    tilt, roll = math.radians(q[1]), math.radians(q[2])
    tilt_rotation = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
    roll_rotation = np.array([[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0], [0, 0, 1]])
    rotation = tilt_rotation @ roll_rotation
    origin = tilt_rotation @ [0.0, 0.0, rig.stage.arm_length] + [q[0], 0.0, 0.0]
    centres = [origin + rotation @ [x, y, 0.0] for x, y in rig.target.dot_centres[: rig.n_points]]
    return rotation, centres


def supersampled_centroids(rig, q, samples_per_px=10, half_window=12):
    """True disc centroids by dense rasterisation: back-project a fine pixel grid onto the plate."""
    rotation, centres = plate_frame(rig, q)
    normal, radius = rotation[:, 2], 0.5 * rig.target.dot_diameter
    offsets = (np.arange(2 * half_window * samples_per_px) + 0.5) / samples_per_px - half_window
    grid_u, grid_v = np.meshgrid(offsets, offsets)
    result = []
    for camera in rig.cameras:
        centre_of_projection = -camera.rotation.T @ camera.translation
        for dot_centre in centres:
            guess = camera.project(dot_centre[None])[0]
            u, v = guess[0] + grid_u.ravel(), guess[1] + grid_v.ravel()
            rays = (np.linalg.inv(camera.intrinsics) @ np.vstack([u, v, np.ones_like(u)])).T @ camera.rotation
            depth = (normal @ (dot_centre - centre_of_projection)) / (rays @ normal)
            points = centre_of_projection + depth[:, None] * rays
            inside = np.linalg.norm(points - dot_centre, axis=1) <= radius
            result.append([u[inside].mean(), v[inside].mean()])
    return np.array(result).ravel()


POSES = np.array([[0.0, 0.0, 0.0], [50.0, 18.0, -25.0], [-55.0, -19.0, 29.0], [20.0, -15.0, 10.0], [-30.0, 12.0, -5.0]])


def test_conic_centroids_match_supersampled_rasterisation(rig):
    for q in POSES[:3]:
        np.testing.assert_allclose(projected_disc_centroids(rig, q), supersampled_centroids(rig, q), atol=0.005)


def test_perspective_bias_is_real(rig):
    # The centroid of a projected disc is not the projection of its centre (the projected mode's simplification).
    q = POSES[1]
    bias = projected_disc_centroids(rig, q) - rig.features(q)
    assert 0.005 < np.abs(bias).max() < 0.2


def test_rendered_centroids_are_within_0_2_px_rms_of_the_true_ones(rig, sensor):
    rng = np.random.default_rng(0)
    measured = sensor.measure_many(POSES, rng)
    truth = np.array([supersampled_centroids(rig, q) for q in POSES])
    distances = np.hypot(*(measured - truth).reshape(-1, 2).T)
    rms = float(np.sqrt(np.mean(distances**2)))
    assert rms <= 0.2
    assert rms < 0.1  # in fact well inside the paper's bound with the default image noise


def test_reported_detection_error_and_detection_std(sensor):
    error = measure_detection_error(sensor, n_poses=40, seed=3)
    assert error.n_detections == 40 * 10
    assert 0.0 < error.rms_distance_px <= 0.2 and error.max_distance_px < 0.5
    assert error.rms_coordinate_px == pytest.approx(error.rms_distance_px / math.sqrt(2), rel=0.3)
    assert 0.0 < sensor.detection_std <= 0.2


def test_more_image_noise_gives_a_larger_detection_error(rig):
    quiet = measure_detection_error(RenderedSensor(rig, image_noise_std=0.0), n_poses=30, seed=1)
    noisy = measure_detection_error(RenderedSensor(rig, image_noise_std=40.0), n_poses=30, seed=1)
    assert noisy.rms_distance_px > 1.5 * quiet.rms_distance_px


def test_tracking_windows_equal_full_frame_detection(rig):
    """What the windows claim: the same centroids as thresholding and cv2.moments on the full frames."""
    sensor = RenderedSensor(rig, image_noise_std=0.0)
    q = POSES[3]
    windows = sensor.measure(q, np.random.default_rng(0)).reshape(2, rig.n_points, 2)
    outlines = sensor.outlines(q[None])[0].reshape(2, rig.n_points, -1, 2)
    predicted = rig.features(q).reshape(2, rig.n_points, 2)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    for c, camera in enumerate(rig.cameras):
        frame = np.full((camera.height, camera.width), 230, np.uint8)
        for outline in outlines[c]:
            cv2.fillConvexPoly(frame, np.rint(outline * 256).astype(np.int32), 25, cv2.LINE_AA, 8)
        _, binary = cv2.threshold(frame, 127.5, 1, cv2.THRESH_BINARY_INV)
        count, labels, _, blob_centres = cv2.connectedComponentsWithStats(binary)
        assert count - 1 == rig.n_points
        for d in range(rig.n_points):
            label = 1 + int(np.argmin(np.linalg.norm(blob_centres[1:] - predicted[c, d], axis=1)))
            mask = cv2.dilate((labels == label).astype(np.uint8), kernel)
            moments = cv2.moments((230.0 - frame) * mask)
            full_frame = [moments["m10"] / moments["m00"], moments["m01"] / moments["m00"]]
            np.testing.assert_allclose(windows[c, d], full_frame, atol=1e-9)


def test_every_measurement_draws_the_same_randomness(sensor):
    assert sensor.draw(np.random.default_rng(0), 3).shape == (3, 10 * sensor.tile_size, sensor.tile_size)
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    sensor.measure(POSES[0], rng_a)
    sensor.measure(POSES[1], rng_b)
    assert rng_a.random() == rng_b.random()


def test_measurements_are_reproducible_and_noise_changes_them(sensor):
    first = sensor.measure(POSES[2], np.random.default_rng(9))
    np.testing.assert_array_equal(first, sensor.measure(POSES[2], np.random.default_rng(9)))
    assert not np.array_equal(first, sensor.measure(POSES[2], np.random.default_rng(10)))


def shifted_rig(u_offset):
    """A rig whose camera 1 is shifted so that dot 0 at rest sits near the left image border."""
    left, right = default_cameras()
    intrinsics = left.intrinsics.copy()
    at_rest = StereoRig(target=DotTarget(n_points=2)).features([0.0, 0.0, 0.0])
    intrinsics[0, 2] -= at_rest[0] - u_offset
    moved = PinholeCamera(intrinsics, left.rotation, left.translation)
    return StereoRig(target=DotTarget(n_points=2), cameras=(moved, right))


def test_a_dot_cut_by_the_image_border_is_measured_from_its_visible_part():
    rig = shifted_rig(u_offset=2.0)
    measured = RenderedSensor(rig, image_noise_std=0.0).measure([0.0, 0.0, 0.0], np.random.default_rng(0))
    truth = projected_disc_centroids(rig, [0.0, 0.0, 0.0])
    assert measured[0] > truth[0] + 1.0  # the part left of u = -0.5 is missing
    assert np.all(np.isfinite(measured))
    np.testing.assert_allclose(measured[2:], truth[2:], atol=0.2)


def test_a_dot_outside_the_image_is_reported_at_its_predicted_position():
    rig = shifted_rig(u_offset=-40.0)
    measured = RenderedSensor(rig, image_noise_std=0.0).measure([0.0, 0.0, 0.0], np.random.default_rng(0))
    np.testing.assert_allclose(measured[:2], rig.features([0.0, 0.0, 0.0])[:2], atol=1e-12)
    assert not rig.features_visible(measured)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"image_noise_std": -1.0}, "image_noise_std"),
        ({"tile_size": 16}, "tile_size"),
        ({"tile_size": 300}, "tile_size"),
        ({"outline_points": 4}, "outline_points"),
        ({"dot_level": 240}, "dot_level"),
        ({"shift_bits": 17}, "shift_bits"),
    ],
)
def test_invalid_sensor_arguments(rig, kwargs, name):
    with pytest.raises(ValueError, match=name):
        RenderedSensor(rig, **kwargs)


def test_too_small_tile_names_the_size_needed(rig):
    with pytest.raises(ValueError, match=r"at least \d+ px"):
        RenderedSensor(rig, tile_size=20)
