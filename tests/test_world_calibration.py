"""Weak calibration: the estimated F generalises to held-out points at the noise level."""

import numpy as np
import pytest

from vs_gym.calibration import calibrate_fundamental_matrix
from vs_gym.cameras import epipolar_distances
from vs_gym.imaging import ProjectedSensor
from vs_gym.noise import GaussianNoise
from vs_gym.rig import StereoRig


@pytest.fixture(scope="module")
def rig():
    return StereoRig()


def held_out_rms(rig, fundamental, seed, noise_std):
    """RMS point-to-line distance of fresh noisy correspondences, drawn independently of the calibration."""
    rng = np.random.default_rng(seed)
    features = rig.features_many(rig.stage.sample_positions(rng, 40)).reshape(-1, 2, rig.n_points, 2)
    x1 = features[:, 0].reshape(-1, 2) + noise_std * rng.standard_normal((40 * rig.n_points, 2))
    x2 = features[:, 1].reshape(-1, 2) + noise_std * rng.standard_normal((40 * rig.n_points, 2))
    return float(np.sqrt(np.mean(epipolar_distances(fundamental, x1, x2) ** 2)))


@pytest.mark.parametrize("noise_std", [0.1, 0.5])
def test_calibrated_f_is_within_twice_the_noise_on_held_out_points(rig, noise_std):
    sensor = ProjectedSensor(rig, detection_std=0.0)
    result = calibrate_fundamental_matrix(rig, sensor, GaussianNoise(noise_std), n_poses=30, seed=1)
    assert result.rms_distance_px <= 2 * noise_std
    assert held_out_rms(rig, result.fundamental_matrix, 99, noise_std) <= 2 * noise_std
    assert result.n_fit + result.n_held_out == 30 * rig.n_points


def test_noise_free_calibration_recovers_the_true_f(rig):
    result = calibrate_fundamental_matrix(rig, ProjectedSensor(rig, detection_std=0.0), n_poses=20, seed=2)
    true = rig.fundamental_matrix
    assert min(np.abs(result.fundamental_matrix - true).max(), np.abs(result.fundamental_matrix + true).max()) < 1e-5
    assert result.rms_distance_px < 1e-4


def test_env_calibration_uses_the_env_sensor_and_noise():
    import gymnasium as gym

    import vs_gym  # noqa: F401

    env = gym.make("vs_gym/StereoTracking-v0", noise_std=0.5)
    result = env.unwrapped.calibrate(n_poses=30, seed=0)
    assert 0.1 < result.rms_distance_px <= 2 * np.hypot(0.5, env.unwrapped.sensor.detection_std)
    again = env.unwrapped.calibrate(n_poses=30, seed=0)
    np.testing.assert_array_equal(result.fundamental_matrix, again.fundamental_matrix)


@pytest.mark.parametrize(
    "kwargs, name",
    [({"n_poses": 3}, "n_poses"), ({"method": "lmeds"}, "method"), ({"held_out_fraction": 0.0}, "held_out_fraction")],
)
def test_invalid_calibration_arguments(rig, kwargs, name):
    with pytest.raises(ValueError, match=name):
        calibrate_fundamental_matrix(rig, ProjectedSensor(rig), **kwargs)
