"""Measurement: the sensor, the added-noise model, the chunked drawing of their randomness.

:class:`Measurement` is the env's one source of what the controller sees: it owns the feature
sensor (:mod:`vs_gym.imaging`), the added-noise model (:mod:`vs_gym.noise`) and the teaching
protocol (``teach_noise``), draws the randomness of many measurements at once
(:meth:`Measurement.draw`), turns a pose and one drawn row into a measurement, and knows when
a measurement is visible without testing it (the workspace's visibility margin). The single
env (:class:`vs_gym.envs.stereo_servo_env.StereoServoEnv`) and the native vector env
(:class:`vs_gym.envs.vector.StereoServoVectorEnv`) are two drivers of the same object.

Randomness (common random numbers). Each episode has a detection stream and an added-noise
stream; their randomness is drawn in chunks of :meth:`Measurement.chunk_length` measurements,
in a fixed order independent of the poses, so two agents run on one seed see the same noise
realisation at every step whatever their actions, and the detection errors are the same
whatever the added noise (its model or level).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vs_gym.imaging import FeatureSensor
from vs_gym.noise import NoiseModel
from vs_gym.rig import StereoRig
from vs_gym.validation import check_integer, check_seed

#: The most measurements whose randomness is drawn at once (a chunk of 4096 x 20 float64 is 0.6 MB).
MAX_MEASUREMENT_CHUNK = 4096
#: Poses taught per batch (bounds the temporary arrays of teaching a long episode).
TEACH_CHUNK = 65536


@dataclass
class MeasurementDraws:
    """The drawn randomness of ``n`` measurements (one row each).

    Attributes
    ----------
    added_noise : ndarray, shape (n, m)
        The added noise (px).
    pixel_errors : ndarray, shape (n, 2 m), or None
        For an additive sensor: the detection error (first ``m``) and the detection error
        plus the added noise (last ``m``) (px), so that one sum gives both measurements.
    surely_visible : ndarray of bool, shape (n,), or None
        For an additive sensor: whether every coordinate's total noise is below the
        workspace's visibility margin (the measurement is then visible whatever the pose).
    sensor_draws : ndarray, or None
        For another sensor: its own draws (:meth:`vs_gym.imaging.FeatureSensor.draw`).
    """

    added_noise: np.ndarray
    pixel_errors: np.ndarray | None = None
    surely_visible: np.ndarray | None = None
    sensor_draws: np.ndarray | None = None
    #: :attr:`surely_visible` as a list of bools (a step reads one entry: cheaper than numpy's).
    surely_visible_list: list | None = None

    def __len__(self) -> int:
        return len(self.added_noise)


class Measurement:
    """Sensor, added noise and teaching protocol of a rig (see the module docstring).

    Parameters
    ----------
    rig : StereoRig
        The rig observed.
    sensor : FeatureSensor
        Its feature sensor (detection error included).
    noise_model : NoiseModel
        The added noise.
    teach_noise : bool
        Whether the taught references carry the added noise too (v0.1's protocol). Default
        False: the detection error only (the paper's).
    """

    def __init__(self, rig: StereoRig, sensor: FeatureSensor, noise_model: NoiseModel, teach_noise: bool = False):
        self.rig = rig
        self.sensor = sensor
        self.noise_model = noise_model
        self.teach_noise = bool(teach_noise)
        #: Noise below this bound (px) keeps every dot of every pose of the workspace visible.
        self.visibility_margin = rig.workspace_margin()
        self._m = rig.n_features

    def with_noise(self, noise_model: NoiseModel) -> Measurement:
        """This measurement (rig, sensor, teaching protocol) with another added-noise model."""
        return Measurement(self.rig, self.sensor, noise_model, self.teach_noise)

    def chunk_length(self, requested: int) -> int:
        """Measurements per chunk: ``requested``, at most ``sensor.chunk_size`` and :data:`MAX_MEASUREMENT_CHUNK`."""
        return min(self.sensor.chunk_size, requested, MAX_MEASUREMENT_CHUNK)

    def clip(self, features: np.ndarray) -> np.ndarray:
        """Features clipped to the images (a detector only reports centroids inside them) (px)."""
        return np.clip(features, self.rig.image_lower, self.rig.image_upper)

    def draw(self, detection_rng: np.random.Generator, noise_rng: np.random.Generator, n: int) -> MeasurementDraws:
        """The randomness of the next ``n`` measurements, from the episode's two streams.

        A model that adds nothing (:attr:`vs_gym.noise.NoiseModel.adds_nothing`, e.g. Gaussian
        of std 0) is not drawn: its stream is its own, so nothing else moves, and a measurement
        plus its zeros (of either sign, drawn) is that measurement, to the bit.
        """
        m = self.rig.n_features
        silent = self.noise_model.adds_nothing
        added_noise = np.zeros((n, m)) if silent else self.noise_model.sample(noise_rng, (n, m))
        if not self.sensor.additive:
            return MeasurementDraws(added_noise, sensor_draws=self.sensor.draw(detection_rng, n))
        pixel_errors = np.empty((n, 2 * m))
        detection = self.sensor.draw(detection_rng, n)
        pixel_errors[:, :m] = detection
        if silent:
            pixel_errors[:, m:] = detection
        else:
            np.add(detection, added_noise, out=pixel_errors[:, m:])
        measured = pixel_errors[:, m:]
        margin = self.visibility_margin
        # max |x| < margin by two reductions (no |x| array); False for NaN, as |x|'s maximum.
        if measured.max() < margin and -measured.min() < margin:
            # The usual case (noise well below the margin): every row is, without a per-row reduction.
            surely_visible = np.ones(n, dtype=bool)
            surely_list = [True] * n
        else:
            surely_visible = np.abs(measured).max(axis=1) < margin
            surely_list = surely_visible.tolist()
        return MeasurementDraws(added_noise, pixel_errors, surely_visible, surely_visible_list=surely_list)

    def measure_at(self, q: tuple, draws: MeasurementDraws, row: int) -> tuple[np.ndarray, np.ndarray, bool]:
        """At pose ``q`` (three floats, mm, deg, deg), with row ``row`` of ``draws``: the detected
        features (before the added noise), the measured ones (after it) (px), and whether all are
        visible. The single env's fast path; fresh arrays."""
        if draws.sensor_draws is None:
            # Both measurements in one sum (fresh arrays, in one buffer that nothing else holds).
            both, m = self.rig.features_twice_at(*q), self._m
            both += draws.pixel_errors[row]
            detected, features = both[:m], both[m:]
            return detected, features, draws.surely_visible_list[row] or self.rig.features_visible(features)
        detected = self.sensor.measure_drawn(np.array([q]), draws.sensor_draws[row : row + 1])[0]
        features = detected + draws.added_noise[row]
        return detected, features, self.rig.features_visible(features)

    def teach(self, reference_joints: np.ndarray, detection_rng, noise_rng) -> np.ndarray:
        """Teach-by-showing: the desired features measured with the stage at each reference.

        Returns, per reference, the features the observation shows (the first ``m`` values) and
        the taught features before the added noise (the last ``m``: the detection error only),
        shape (K, 2 m) (px). The two halves are equal under the paper's protocol
        (``teach_noise=False``); under ``teach_noise=True`` the first has the added noise drawn
        on top from ``noise_rng``. Consecutive equal references (the warm-up holds) are one pose
        of the stage, so they are taught by one measurement. Taught in batches of
        :data:`TEACH_CHUNK` poses, in order, so that a long episode's temporaries stay small.
        """
        new_pose = np.ones(len(reference_joints), dtype=bool)
        new_pose[1:] = np.any(reference_joints[1:] != reference_joints[:-1], axis=1)
        poses = reference_joints[new_pose]
        m = self.rig.n_features
        detected = np.empty((len(poses), m))
        noisy = np.empty((len(poses), m)) if self.teach_noise else detected
        for start in range(0, len(poses), TEACH_CHUNK):
            batch = slice(start, start + TEACH_CHUNK)
            detected[batch] = self.sensor.measure_many(poses[batch], detection_rng)
            if self.teach_noise:
                noisy[batch] = detected[batch] + self.noise_model.sample(noise_rng, detected[batch].shape)
        pose_of_reference = np.cumsum(new_pose) - 1
        taught = np.empty((len(reference_joints), 2 * m))
        # Clipped in place (the arrays are this call's own) and gathered straight into the result.
        lower, upper = self.rig.image_lower, self.rig.image_upper
        np.take(np.clip(noisy, lower, upper, out=noisy), pose_of_reference, axis=0, out=taught[:, :m], mode="clip")
        if noisy is detected:
            taught[:, m:] = taught[:, :m]
        else:
            np.take(
                np.clip(detected, lower, upper, out=detected), pose_of_reference, axis=0, out=taught[:, m:], mode="clip"
            )
        return taught

    def calibrate(self, n_poses: int = 30, seed: int | None = None):
        """Weak calibration with this sensor and noise (:func:`vs_gym.calibration.calibrate_fundamental_matrix`)."""
        from vs_gym.calibration import calibrate_fundamental_matrix

        return calibrate_fundamental_matrix(self.rig, self.sensor, self.noise_model, n_poses=n_poses, seed=seed)

    def measure_noise(self, n_frames: int = 10, seed: int | None = None) -> float:
        """The feature noise level (px) measured from still frames at a random visible pose.

        See :meth:`vs_gym.envs.stereo_servo_env.StereoServoEnv.measure_noise`.
        """
        n_frames = check_integer("n_frames", n_frames, low=2)
        rng = np.random.default_rng(check_seed("seed", seed))
        for _ in range(100):
            pose = self.rig.stage.sample_positions(rng, 1)
            if self.rig.poses_visible(pose)[0]:
                break
        else:
            raise RuntimeError("could not draw a joint position with every dot visible in both cameras")
        frames = self.sensor.measure_many(np.repeat(pose, n_frames, axis=0), rng)
        frames += self.noise_model.sample(rng, frames.shape)
        return float(math.sqrt(np.mean(np.var(frames, axis=0, ddof=1))))
