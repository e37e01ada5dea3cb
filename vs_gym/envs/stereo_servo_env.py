"""The shared machinery of the two-camera visual-servoing environments.

:class:`StereoServoEnv` composes the rig (:mod:`vs_gym.rig`), a feature sensor
(:mod:`vs_gym.imaging`) and an added-noise model (:mod:`vs_gym.noise`) with a task that says
where the references are. The concrete environments (:mod:`vs_gym.envs.stereo_tracking`,
:mod:`vs_gym.envs.stereo_positioning`) only plan their references.
"""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vs_gym.cameras import default_cameras
from vs_gym.imaging import make_sensor
from vs_gym.noise import NoiseModel, make_noise_model
from vs_gym.rig import StereoRig
from vs_gym.stage import Stage
from vs_gym.target import DotTarget

#: How many past feature vectors ``render()`` draws as the recent path.
RENDER_PATH_LENGTH = 60


class StereoServoEnv(gym.Env):
    """Base class: a 3-DOF stage with a dot plate seen by two fixed cameras.

    Subclasses implement :meth:`_plan_references`. See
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
        stage: Stage | None = None,
        cameras=None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.rig = StereoRig(
            stage=stage if stage is not None else Stage(),
            target=DotTarget(n_points=n_points),
            cameras=cameras if cameras is not None else default_cameras(),
        )
        sensor_options = {} if detection_std is None else {"detection_std": detection_std}
        self.sensor = make_sensor(feature_mode, self.rig, **sensor_options)
        self.feature_mode = feature_mode
        self.noise_model = make_noise_model(noise_std, noise_model)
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
        self._joints = np.zeros(stage.n_joints)
        self._features = np.zeros(m)
        self._step_index = 0
        self._desired = np.zeros((1, m))
        self._desired_joints = np.zeros((1, stage.n_joints))
        self._measurement_rng = np.random.default_rng(0)
        self._path: deque = deque(maxlen=RENDER_PATH_LENGTH)

    # --- what a task provides -------------------------------------------------------------
    def _plan_references(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Return the start pose (3,) and the reference joint positions, one row per reference."""
        raise NotImplementedError

    def _reference_row(self, step_index: int) -> int:
        """Row of the references that is desired at a step."""
        return min(step_index, len(self._desired) - 1)

    def _step_status(self, feature_error: float) -> tuple[bool, dict]:
        """Whether the task ends at the current step, and the task's own info entries."""
        raise NotImplementedError

    # --- privileged channels (ground truth; controllers other than ORACLE never read them) -
    def true_jacobian(self) -> np.ndarray:
        """The true image Jacobian ``ds/dq`` at the current pose, shape ``(m, 3)``.

        Ground truth from the simulator (px/mm, px/deg, px/deg) for tests and for the ORACLE
        agent, which is the upper bound on what an estimator can reach. It is never part of the
        observation.
        """
        return self.rig.jacobian(self._joints)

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
        self._desired_joints = reference_joints
        self._desired = self._teach(reference_joints, teach_rng)
        self._desired_joints.flags.writeable = False
        self._desired.flags.writeable = False
        self._measurement_rng = measurement_rng
        self._joints = np.array(start, dtype=float)
        self._step_index = 0
        self._features = self._measure(self._joints)
        self._path.clear()
        observation = self._observation()
        feature_error = self._feature_error(observation)
        _, task_info = self._step_status(feature_error)
        info = self._info(np.zeros(3), False, False, feature_error, task_info)
        return observation, info

    def step(self, action):
        """Move the joints by ``action * joint_step_limit`` and measure the features.

        Raises
        ------
        ValueError
            If ``action`` does not have shape (3,) or is not finite; the state is unchanged.
        """
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (3,):
            raise ValueError(
                f"action must have shape (3,) (normalised joint step in [-1, 1]), got shape {action.shape}"
            )
        if not np.isfinite(action).all():
            raise ValueError(f"action must be finite (normalised joint step in [-1, 1]), got {action}")
        clipped_action = np.clip(action, -1.0, 1.0)
        step_clipped = bool(np.any(clipped_action != action))
        target = self._joints + clipped_action * self.joint_step_limit
        joints = np.clip(target, self.rig.stage.lower_array, self.rig.stage.upper_array)
        at_joint_limit = bool(np.any(joints != target))
        move = joints - self._joints
        self._joints = joints
        self._step_index += 1
        self._features = self._measure(joints)
        visible = self.rig.features_visible(self._features)
        if not visible:
            # A detector only reports centroids inside the image.
            self._features = np.clip(self._features, self.rig.image_lower, self.rig.image_upper)
        observation = self._observation()
        feature_error = self._feature_error(observation)
        terminated, task_info = self._step_status(feature_error)
        if not visible:
            terminated = True
            task_info["termination_reason"] = "a dot left the image of a camera"
        info = self._info(move, step_clipped, at_joint_limit, feature_error, task_info)
        return observation, -feature_error, terminated, False, info

    def render(self):
        """Both camera views side by side: current dots, desired dots and the recent path."""
        if self.render_mode != "rgb_array":
            return None
        from vs_gym.rendering import draw_stereo_views

        return draw_stereo_views(
            self.rig, self._features, self._desired[self._reference_row(self._step_index)], self._path
        )

    # --- internals ------------------------------------------------------------------------
    def _teach(self, reference_joints: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Teach-by-showing: the desired features are measured with the stage at each reference."""
        unique, inverse = np.unique(reference_joints, axis=0, return_inverse=True)
        measured = np.array([self._measure(q, rng) for q in unique])
        return np.clip(measured, self.rig.image_lower, self.rig.image_upper)[inverse.ravel()]

    def _measure(self, joints: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        rng = self._measurement_rng if rng is None else rng
        return self.sensor.measure(joints, rng) + self.noise_model.sample(rng, self.rig.n_features)

    def _observation(self) -> dict:
        if self.render_mode is not None:
            self._path.append(self._features)
        return {
            "features": self._features,
            "joints": self._joints.copy(),
            "desired": self._desired[self._reference_row(self._step_index)],
        }

    def _feature_error(self, observation: dict) -> float:
        """Mean distance between desired and measured centroids, over dots and cameras (px)."""
        difference = observation["desired"] - observation["features"]
        squared = difference * difference
        return float(np.sqrt(squared[0::2] + squared[1::2]).mean())

    def _info(self, move, step_clipped, at_joint_limit, feature_error, task_info) -> dict:
        desired_joints = self._desired_joints[self._reference_row(self._step_index)]
        info = {
            "desired_joints": desired_joints,
            "move": move,
            "feature_error": feature_error,
            "joint_error": float(np.linalg.norm(desired_joints - self._joints)),
            "step_clipped": step_clipped,
            "at_joint_limit": at_joint_limit,
        }
        info.update(task_info)
        return info
