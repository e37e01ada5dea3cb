"""Noise models: statistics, validation, and a fixed amount of randomness per draw."""

import math

import numpy as np
import pytest

from vs_gym.noise import ContaminatedGaussianNoise, GaussianNoise, make_noise_model


def test_gaussian_noise_has_the_requested_std_and_zero_mean():
    samples = GaussianNoise(0.5).sample(np.random.default_rng(0), (20000, 20))
    assert abs(samples.std() - 0.5) < 0.005 and abs(samples.mean()) < 0.005


def test_zero_noise_consumes_the_stream_like_nonzero_noise():
    rng_zero, rng_noisy = np.random.default_rng(4), np.random.default_rng(4)
    assert not GaussianNoise(0.0).sample(rng_zero, (3, 8)).any()
    GaussianNoise(0.5).sample(rng_noisy, (3, 8))
    assert rng_zero.random() == rng_noisy.random()


def test_contaminated_noise_outlier_fraction_and_pairs():
    model = ContaminatedGaussianNoise(inlier_std=0.5, outlier_probability=0.1, outlier_std=5.0)
    samples = model.sample(np.random.default_rng(1), (50000, 4))
    pairs = samples.reshape(-1, 2)
    # An outlier affects both coordinates of a dot; |x| > 3 px almost never comes from N(0, 0.5^2).
    fraction = (np.abs(pairs) > 3.0).any(axis=1).mean()
    inside = math.erf(3.0 / (5.0 * math.sqrt(2.0))) ** 2  # an outlier pair with both |x| <= 3 px
    inlier_inside = math.erf(3.0 / (0.5 * math.sqrt(2.0))) ** 2
    expected = 0.1 * (1 - inside) + 0.9 * (1 - inlier_inside)
    assert abs(fraction - expected) < 0.005  # 100000 pairs: the fraction's std is about 0.0009
    assert model.std == pytest.approx(np.sqrt(0.9 * 0.25 + 0.1 * 25.0))
    assert samples.std() == pytest.approx(model.std, rel=0.03)


@pytest.mark.parametrize("value", [-0.1, float("nan"), float("inf"), "0.5", None, True])
def test_negative_or_non_numeric_noise_std_is_rejected(value):
    with pytest.raises(ValueError, match="noise_std"):
        make_noise_model(value)


def test_contaminated_noise_validation():
    with pytest.raises(ValueError, match="outlier_probability"):
        ContaminatedGaussianNoise(outlier_probability=1.5)
    with pytest.raises(ValueError, match="outlier_std"):
        ContaminatedGaussianNoise(outlier_std=-1.0)


def test_make_noise_model_prefers_the_given_model_and_checks_its_type():
    model = ContaminatedGaussianNoise()
    assert make_noise_model(0.5, model) is model
    with pytest.raises(ValueError, match="noise_model"):
        make_noise_model(0.5, noise_model="gaussian")
