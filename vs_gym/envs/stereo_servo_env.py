"""The shared machinery of the two-camera visual-servoing environments.

:class:`StereoServoEnv` composes the rig (:mod:`vs_gym.rig`), a feature sensor
(:mod:`vs_gym.imaging`) and an added-noise model (:mod:`vs_gym.noise`) with a task that says
where the references are. The concrete environments (:mod:`vs_gym.envs.stereo_tracking`,
:mod:`vs_gym.envs.stereo_positioning`) only plan their references.

Randomness (common random numbers). ``reset`` spawns three generators from ``np_random``: one
plans the references, one teaches them, one measures. The measurement noise (the sensor's
detection randomness and the added noise) is drawn ahead in chunks, a chunk of
``_measurements_per_chunk()`` measurements at a time in a fixed order, independent of the
poses; so two agents run on the same seed see the same desired features and the same noise
realisation at every step, whatever their actions. Drawing a whole tracking episode's noise at
reset is also what makes a step cheap.
"""

from __future__ import annotations

import math
from collections import deque

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vs_gym.cameras import default_cameras
from vs_gym.imaging import FEATURE_MODES, ProjectedSensor, make_sensor
from vs_gym.noise import GaussianNoise, NoiseModel, make_noise_model
from vs_gym.rig import StereoRig
from vs_gym.stage import Stage
from vs_gym.target import DotTarget

#: How many past feature vectors ``render()`` draws as the recent path.
RENDER_PATH_LENGTH = 60

_ACTION_RULE = "a normalised joint step of shape (3,) with finite values, clipped to [-1, 1]"


class StereoServoEnv(gym.Env):
    """Base class: a 3-DOF stage with a dot plate seen by two fixed cameras.

    Subclasses implement :meth:`_plan_references` and :meth:`_task_status`. See
    :class:`vs_gym.envs.stereo_tracking.StereoTrackingEnv` for the full description of the
    spaces and the arguments.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(
        self,
        n_points: int = 5,
        noise_std: float = 0.0,
        feature_mode: str = "projected",
        render_mode: str | None = None,
        noise_model: NoiseModel | None = None,
        detection_std: float | None = None,
        image_noise_std: float | None = None,
        stage: Stage | None = None,
        cameras=None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        if feature_mode not in FEATURE_MODES:
            raise ValueError(f"feature_mode must be one of {FEATURE_MODES}, got {feature_mode!r}")
        self.render_mode = render_mode
        self.rig = StereoRig(
            stage=stage if stage is not None else Stage(),
            target=DotTarget(n_points=n_points),
            cameras=cameras if cameras is not None else default_cameras(),
        )
        self.noise_model = make_noise_model(noise_std, noise_model)
        self.sensor = make_sensor(
            feature_mode, self.rig, **self._sensor_options(feature_mode, detection_std, image_noise_std)
        )
        self.feature_mode = feature_mode
        m = self.rig.n_features
        stage = self.rig.stage
        self.observation_space = spaces.Dict(
            {
                "features": spaces.Box(self.rig.image_lower, self.rig.image_upper, dtype=np.float64),
                "joints": spaces.Box(stage.lower_array, stage.upper_array, dtype=np.float64),
                "desired": spaces.Box(self.rig.image_lower, self.rig.image_upper, dtype=np.float64),
            }
        )
        # Normalised joint step: the move is action * joint_step_limit, so [-1, 1] is exactly
        # what the stage can do in one control period.
        self.action_space = spaces.Box(-1.0, 1.0, shape=(stage.n_joints,), dtype=np.float32)
        self.joint_step_limit = stage.max_step_array
        # Plain floats for the step's scalar arithmetic (numpy on 3-vectors costs more than it does).
        self._step_limit = tuple(self.joint_step_limit.tolist())
        self._joint_bounds = tuple(zip(stage.lower, stage.upper, strict=True))
        self._inverse_dot_count = 1.0 / (m // 2)
        self._q = (0.0, 0.0, 0.0)
        self._features = np.zeros(m)
        self._step_index = self._row = 0
        self._desired = np.zeros((1, m))
        self._last_row = 0
        self._desired_joints = np.zeros((1, stage.n_joints))
        self._measurement_rng = np.random.default_rng(0)
        self._pixel_noise = np.zeros((0, m))
        self._sensor_draws = None
        self._surely_visible: list | None = None
        self._draw_row = 0
        # Noise below this bound (px) keeps every dot of every pose of the workspace visible.
        self._visibility_margin = self.rig.workspace_margin()
        self._path: deque = deque(maxlen=RENDER_PATH_LENGTH)

    @staticmethod
    def _sensor_options(feature_mode: str, detection_std, image_noise_std) -> dict:
        if feature_mode == "projected":
            if image_noise_std is not None:
                raise ValueError(
                    "image_noise_std applies to feature_mode='rendered' only; the projected mode takes detection_std"
                )
            return {} if detection_std is None else {"detection_std": detection_std}
        if detection_std is not None:
            raise ValueError(
                "detection_std applies to feature_mode='projected' only; the rendered mode measures its own "
                "detection error (set image_noise_std, grey levels, instead)"
            )
        return {} if image_noise_std is None else {"image_noise_std": image_noise_std}

    # --- what a task provides -------------------------------------------------------------
    def _plan_references(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Return the start pose (3,) and the reference joint positions, one row per reference."""
        raise NotImplementedError

    def _task_status(self, feature_error: float, info: dict) -> bool:
        """Whether the task ends at the current step; adds the task's own entries to ``info``."""
        raise NotImplementedError

    def _measurements_per_chunk(self) -> int:
        """How many measurements' noise to draw at once (at most the sensor's ``chunk_size``)."""
        return 128

    # --- privileged channels (ground truth; controllers other than ORACLE never read them) -
    @property
    def joints(self) -> np.ndarray:
        """Current joint positions ``(mm, deg, deg)`` (a copy)."""
        return np.array(self._q)

    def true_jacobian(self) -> np.ndarray:
        """The true image Jacobian ``ds/dq`` at the current pose, shape ``(m, 3)``.

        Ground truth from the simulator (px/mm, px/deg, px/deg) for tests and for the ORACLE
        agent, which is the upper bound on what an estimator can reach. It is never part of the
        observation.
        """
        return self.rig.jacobian(self._q)

    def calibrate(self, n_poses: int = 30, seed: int | None = None):
        """Weak calibration of this rig: estimate ``F`` from features at random stage poses.

        Measurements use the environment's own sensor and noise model, as calibrating the
        real rig would. See :func:`vs_gym.calibration.calibrate_fundamental_matrix`.
        """
        from vs_gym.calibration import calibrate_fundamental_matrix

        return calibrate_fundamental_matrix(self.rig, self.sensor, self.noise_model, n_poses=n_poses, seed=seed)

    # --- gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Plan and teach a new episode; the stage starts at the task's start pose."""
        super().reset(seed=seed)
        plan_rng, teach_rng, measurement_rng = self.np_random.spawn(3)
        start, reference_joints = self._plan_references(plan_rng)
        self._desired_joints = np.array(reference_joints, dtype=float)
        self._desired = self._teach(self._desired_joints, teach_rng)
        self._desired_joints.flags.writeable = False
        self._desired.flags.writeable = False
        self._last_row = len(self._desired) - 1
        self._measurement_rng = measurement_rng
        self._pixel_noise = np.zeros((0, self.rig.n_features))
        self._draw_row = 0
        self._q = tuple(float(value) for value in start)
        self._step_index = self._row = 0
        features, visible = self._measure_next()
        # A detector only reports centroids inside the image, as in step().
        self._features = features if visible else np.clip(features, self.rig.image_lower, self.rig.image_upper)
        self._path.clear()
        if self.render_mode is not None:
            self._path.append(self._features)
        desired = self._desired[0]
        feature_error = self._feature_error(desired, self._features)
        info = self._info((0.0, 0.0, 0.0), False, False, feature_error)
        self._task_status(feature_error, info)
        observation = {"features": self._features.copy(), "joints": np.array(self._q), "desired": desired.copy()}
        return observation, info

    def step(self, action):
        """Move the joints by ``action * joint_step_limit`` and measure the features.

        Raises
        ------
        ValueError
            If ``action`` does not have shape (3,) or is not finite; the state is unchanged.
        """
        if type(action) is np.ndarray and action.shape == (3,) and action.dtype.kind == "f":
            a0, a1, a2 = action.tolist()
        else:
            a0, a1, a2 = self._action_values(action)
        if not (math.isfinite(a0) and math.isfinite(a1) and math.isfinite(a2)):
            raise ValueError(f"action must be {_ACTION_RULE}; got non-finite values {[a0, a1, a2]}")
        c0 = -1.0 if a0 < -1.0 else (1.0 if a0 > 1.0 else a0)
        c1 = -1.0 if a1 < -1.0 else (1.0 if a1 > 1.0 else a1)
        c2 = -1.0 if a2 < -1.0 else (1.0 if a2 > 1.0 else a2)
        step_clipped = c0 != a0 or c1 != a1 or c2 != a2
        (l0, l1, l2), (b0, b1, b2) = self._step_limit, self._joint_bounds
        p0, p1, p2 = self._q
        t0, t1, t2 = p0 + c0 * l0, p1 + c1 * l1, p2 + c2 * l2
        q0 = b0[0] if t0 < b0[0] else (b0[1] if t0 > b0[1] else t0)
        q1 = b1[0] if t1 < b1[0] else (b1[1] if t1 > b1[1] else t1)
        q2 = b2[0] if t2 < b2[0] else (b2[1] if t2 > b2[1] else t2)
        at_joint_limit = q0 != t0 or q1 != t1 or q2 != t2
        self._q = (q0, q1, q2)
        self._step_index = step_index = self._step_index + 1
        features, visible = self._measure_next()
        if not visible:
            # A detector only reports centroids inside the image.
            features = np.clip(features, self.rig.image_lower, self.rig.image_upper)
        self._features = features
        if self.render_mode is not None:
            self._path.append(features)
        last_row = self._last_row
        # The references' last row stays desired once the steps pass it (open-ended tasks).
        self._row = row = step_index if step_index < last_row else last_row
        desired = self._desired[row]
        feature_error = self._feature_error(desired, features)
        move = (q0 - p0, q1 - p1, q2 - p2)
        info = self._info(move, step_clipped, at_joint_limit, feature_error, row)
        terminated = self._task_status(feature_error, info)
        if not visible:
            terminated = True
            info["termination_reason"] = "a dot left the image of a camera"
        # Fresh arrays in every observation and info: users keep them.
        observation = {"features": features, "joints": np.array(self._q), "desired": desired.copy()}
        return observation, -feature_error, terminated, False, info

    def render(self):
        """Both camera views side by side: current dots, desired dots and the recent path."""
        if self.render_mode != "rgb_array":
            return None
        from vs_gym.rendering import draw_stereo_views

        return draw_stereo_views(self.rig, self._features, self._desired[self._row], self._path)

    # --- internals ------------------------------------------------------------------------
    @staticmethod
    def _action_values(action) -> tuple[float, float, float]:
        """The three action values as floats, or ValueError naming the allowed shape and range."""
        try:
            values = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action must be {_ACTION_RULE}; got {action!r}") from None
        if values.shape != (3,):
            raise ValueError(f"action must be {_ACTION_RULE}; got shape {values.shape}")
        return tuple(values.tolist())

    def _teach(self, reference_joints: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Teach-by-showing: the desired features are measured with the stage at each reference.

        Consecutive equal references (the warm-up holds) are one pose of the stage, so they
        are taught by one measurement.
        """
        new_pose = np.ones(len(reference_joints), dtype=bool)
        new_pose[1:] = np.any(reference_joints[1:] != reference_joints[:-1], axis=1)
        poses = reference_joints[new_pose]
        if self.sensor.additive:
            measured = self.rig.features_many(poses) + self._pixel_errors(rng, len(poses))
        else:
            added = self.noise_model.sample
            measured = self.sensor.measure_many(poses, rng) + added(rng, (len(poses), self.rig.n_features))
        return np.clip(measured, self.rig.image_lower, self.rig.image_upper)[np.cumsum(new_pose) - 1]

    def _pixel_errors(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """An additive sensor's detection errors plus the added noise of ``n`` measurements, (n, m) (px).

        When both are Gaussian (the projected sensor and :class:`vs_gym.noise.GaussianNoise`),
        their sum is drawn as one Gaussian of standard deviation ``hypot(detection_std,
        noise_std)``: the same distribution with half the random numbers.
        """
        shape = (n, self.rig.n_features)
        if type(self.sensor) is ProjectedSensor and type(self.noise_model) is GaussianNoise:
            errors = rng.standard_normal(shape)
            errors *= math.hypot(self.sensor.detection_std, self.noise_model.std)
            return errors
        return self.sensor.draw(rng, n) + self.noise_model.sample(rng, shape)

    def _draw_measurement_noise(self) -> None:
        """Draw the next chunk of measurement randomness (the sensor's, then the added noise)."""
        n = min(self.sensor.chunk_size, self._measurements_per_chunk())
        if self.sensor.additive:
            # The sensor's draws are pixel errors too: one sum per step instead of a call. And
            # where every coordinate's noise is below the workspace's visibility margin, the
            # measurement is visible whatever the pose: no test needed at that step.
            self._pixel_noise, self._sensor_draws = self._pixel_errors(self._measurement_rng, n), None
            self._surely_visible = (np.abs(self._pixel_noise).max(axis=1) < self._visibility_margin).tolist()
        else:
            self._sensor_draws = self.sensor.draw(self._measurement_rng, n)
            self._pixel_noise = self.noise_model.sample(self._measurement_rng, (n, self.rig.n_features))
            self._surely_visible = None
        self._draw_row = 0

    def _measure_next(self) -> tuple[np.ndarray, bool]:
        """Measured features at the current pose, with the next row of the drawn noise (px); all visible?"""
        row = self._draw_row
        if row >= len(self._pixel_noise):
            self._draw_measurement_noise()
            row = 0
        self._draw_row = row + 1
        if self._sensor_draws is None:
            features = self.rig.features_at(*self._q) + self._pixel_noise[row]
            return features, self._surely_visible[row] or self.rig.features_visible(features)
        features = self.sensor.measure_drawn(np.array([self._q]), self._sensor_draws[row : row + 1])[0]
        features += self._pixel_noise[row]
        return features, self.rig.features_visible(features)

    def _feature_error(self, desired: np.ndarray, features: np.ndarray) -> float:
        """Mean distance between desired and measured centroids, over dots and cameras (px)."""
        # On a list of floats: for 10-20 coordinates, cheaper than three numpy calls.
        difference = (desired - features).tolist()
        return sum(map(math.hypot, difference[0::2], difference[1::2])) * self._inverse_dot_count

    def _info(self, move, step_clipped, at_joint_limit, feature_error, row: int = 0) -> dict:
        desired_joints = self._desired_joints[row]
        d0, d1, d2 = desired_joints.tolist()
        q0, q1, q2 = self._q
        return {
            "desired_joints": desired_joints.copy(),
            "move": np.array(move),
            "feature_error": feature_error,
            "joint_error": math.sqrt((d0 - q0) ** 2 + (d1 - q1) ** 2 + (d2 - q2) ** 2),
            "step_clipped": step_clipped,
            "at_joint_limit": at_joint_limit,
        }
