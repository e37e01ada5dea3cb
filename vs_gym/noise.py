"""Added feature noise: what the paper adds on top of the detection error.

A noise model is one small class with a ``sample(rng, shape)`` method returning additive pixel
noise. The paper's noisy runs use :class:`GaussianNoise` with a standard deviation of 0.5 px;
:class:`ContaminatedGaussianNoise` adds occasional gross errors (a mis-detected blob), the case
least-squares estimators are known to be fragile in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def check_non_negative(name: str, value, unit: str = "px") -> float:
    """``value`` as a float; ValueError naming ``name`` unless it is a finite real number >= 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a finite number >= 0 ({unit}), got {value!r}")
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0 ({unit}), got {value!r}")
    return float(value)


class NoiseModel:
    """Interface of an additive feature-noise model (px)."""

    #: Standard deviation of the model's noise (px), for controllers that need a noise level.
    std: float = 0.0

    def sample(self, rng: np.random.Generator, shape) -> np.ndarray:
        """Draw additive noise of the given shape (px)."""
        raise NotImplementedError


@dataclass(frozen=True)
class GaussianNoise(NoiseModel):
    """Independent zero-mean Gaussian noise on every coordinate.

    Parameters
    ----------
    std : float
        Standard deviation (px), at least 0. 0.5 in the paper's noisy experiments.
    """

    std: float = 0.5

    def __post_init__(self):
        check_non_negative("noise_std", self.std)

    def sample(self, rng, shape):
        """Draw ``N(0, std^2)`` noise of the given shape (px).

        The standard normals are drawn even when ``std`` is 0, so that a run with and a run
        without noise on the same seed consume the random stream alike.
        """
        noise = rng.standard_normal(size=shape)
        noise *= self.std
        return noise


@dataclass(frozen=True)
class ContaminatedGaussianNoise(NoiseModel):
    """Gaussian noise with a fraction of outliers drawn from a much wider Gaussian.

    Each dot detection (both of its coordinates together) is an outlier with probability
    ``outlier_probability``; its noise then has standard deviation ``outlier_std`` instead of
    ``inlier_std``.

    Parameters
    ----------
    inlier_std : float
        Standard deviation of ordinary detections (px). Default 0.5.
    outlier_probability : float
        Probability in [0, 1] that a detection is an outlier. Default 0.02.
    outlier_std : float
        Standard deviation of outliers (px). Default 5.
    """

    inlier_std: float = 0.5
    outlier_probability: float = 0.02
    outlier_std: float = 5.0

    def __post_init__(self):
        check_non_negative("inlier_std", self.inlier_std)
        check_non_negative("outlier_std", self.outlier_std)
        if not 0.0 <= self.outlier_probability <= 1.0:
            raise ValueError(f"outlier_probability must be in [0, 1], got {self.outlier_probability!r}")

    @property
    def std(self) -> float:
        """Overall standard deviation of the mixture (px)."""
        p = self.outlier_probability
        return math.sqrt((1 - p) * self.inlier_std**2 + p * self.outlier_std**2)

    def sample(self, rng, shape):
        """Draw mixture noise of the given shape (px); the last axis holds (u, v) pairs."""
        shape = tuple(np.atleast_1d(shape)) if not isinstance(shape, tuple) else shape
        standard = rng.standard_normal(size=shape)
        outlier = rng.random(size=shape[:-1] + (shape[-1] // 2,)) < self.outlier_probability
        scale = np.where(np.repeat(outlier, 2, axis=-1), self.outlier_std, self.inlier_std)
        return standard * scale


def make_noise_model(noise_std: float = 0.0, noise_model: NoiseModel | None = None) -> NoiseModel:
    """The added-noise model of an environment: ``noise_model`` if given, else Gaussian."""
    if noise_model is not None:
        if not isinstance(noise_model, NoiseModel):
            raise ValueError(f"noise_model must be a vs_gym.noise.NoiseModel, got {type(noise_model).__name__}")
        return noise_model
    return GaussianNoise(check_non_negative("noise_std", noise_std))
