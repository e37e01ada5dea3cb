"""Image formation: from a stage pose to measured dot centroids.

A sensor turns joint positions into the features a vision system would report, including
its detection error but not the added noise of :mod:`vs_gym.noise`. Two modes:

- ``"projected"`` (:class:`ProjectedSensor`): the projected dot centres plus Gaussian
  detection error, 0.1 px by default (the paper estimates its detection error below 0.2 px).
  It ignores that the centroid of a projected disc is not the projection of its centre.
- ``"rendered"`` (:class:`vs_gym.rendered.RenderedSensor`): both camera images are drawn with
  OpenCV and the dots detected and their centroids measured, so the detection error is the
  real one of a blob detector, perspective bias included.

Every sensor draws the same amount of randomness at every call whatever the pose, so that two
controllers run on the same seed see the same noise (common random numbers).
"""

from __future__ import annotations

import numpy as np

from vs_gym.rig import StereoRig

#: The valid values of ``feature_mode``.
FEATURE_MODES = ("projected", "rendered")


class FeatureSensor:
    """Interface of a feature sensor."""

    #: The rig the sensor observes.
    rig: StereoRig
    #: Nominal standard deviation of the detection error (px).
    detection_std: float

    def measure(self, q, rng: np.random.Generator) -> np.ndarray:
        """Measured features at joint positions ``q`` ``(mm, deg, deg)``, shape ``(m,)`` (px)."""
        raise NotImplementedError


class ProjectedSensor(FeatureSensor):
    """Projected dot centres plus Gaussian detection error.

    Parameters
    ----------
    rig : StereoRig
        The rig to observe.
    detection_std : float
        Standard deviation of the detection error (px), at least 0. Default 0.1.
    """

    def __init__(self, rig: StereoRig, detection_std: float = 0.1):
        if not np.isfinite(detection_std) or detection_std < 0:
            raise ValueError(f"detection_std must be a finite number >= 0 (px), got {detection_std!r}")
        self.rig = rig
        self.detection_std = float(detection_std)

    def measure(self, q, rng):
        """Projected centres at ``q`` plus ``N(0, detection_std^2)`` per coordinate (px)."""
        return self.rig.features(q) + self.detection_std * rng.standard_normal(self.rig.n_features)


def make_sensor(feature_mode: str, rig: StereoRig, **kwargs) -> FeatureSensor:
    """The sensor for a ``feature_mode`` (one of :data:`FEATURE_MODES`)."""
    if feature_mode == "projected":
        return ProjectedSensor(rig, **kwargs)
    if feature_mode == "rendered":
        from vs_gym.rendered import RenderedSensor

        return RenderedSensor(rig, **kwargs)
    raise ValueError(f"feature_mode must be one of {FEATURE_MODES}, got {feature_mode!r}")
