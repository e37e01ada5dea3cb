"""The two-camera visual-servoing environment: rig, measurement and task composed into one env.

:class:`StereoServoEnv` joins three pieces, as panda-gym joins a robot, a task and a simulator:
the rig (:class:`vs_gym.rig.StereoRig`, whose stage owns the kinematics), the measurement
(:class:`vs_gym.measurement.Measurement`: sensor, added noise, teaching protocol and the
chunked drawing of their randomness) and a task (:mod:`vs_gym.tasks`: the references and the
episode's end). The concrete environments (:mod:`vs_gym.envs.stereo_tracking`,
:mod:`vs_gym.envs.stereo_positioning`) only choose their task; the native vector env
(:mod:`vs_gym.envs.vector`) drives the same pieces for a batch.

Randomness (common random numbers). ``reset`` spawns five generators from ``np_random``, each
with one job: planning the references, the teaching's detection error, the measurements'
detection error, the teaching's added noise (``teach_noise=True`` only), the measurements'
added noise. The measurement randomness is drawn ahead in chunks (the task's
``measurements_per_chunk``, at most :data:`vs_gym.measurement.MAX_MEASUREMENT_CHUNK`, so memory
stays bounded however long the episode), in a fixed order independent of the poses. So two
agents run on the same seed see the same desired features and the same noise realisation at
every step, whatever their actions; and since detection and added noise come from separate
streams, the taught references and every detection error are also the same whatever the added
noise (its model or level) under the default protocol. Drawing a chunk at a time is also what
makes a step cheap.
"""

from __future__ import annotations

import math
from collections import deque

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vs_gym.cameras import default_cameras
from vs_gym.imaging import make_sensor
from vs_gym.measurement import Measurement, MeasurementDraws
from vs_gym.noise import GaussianNoise, NoiseModel, make_noise
from vs_gym.rig import StereoRig
from vs_gym.stage import Stage
from vs_gym.target import DotTarget
from vs_gym.tasks import Task, make_task
from vs_gym.validation import check_choice, check_integer, check_number, check_seed

_sqrt = math.sqrt

#: How many past feature vectors ``render()`` draws as the recent path.
RENDER_PATH_LENGTH = 60
#: The most memory an episode's references may take (bytes, estimated): 2 GiB.
MAX_EPISODE_BYTES = 2 * 1024**3


def feature_error(desired: np.ndarray, features: np.ndarray, inverse_dot_count: float) -> float:
    """Mean distance between desired and measured centroids (px): the env's reward, negated.

    ``sqrt(du^2 + dv^2)`` per dot, summed left to right, times ``inverse_dot_count``: plain
    IEEE operations in a fixed order, so that :func:`feature_errors` of a batch gives the same
    bits (``math.hypot``, 0.2's form, has no batched twin with its rounding). On a list of
    floats, in a plain loop: for 10-20 coordinates, cheaper than numpy calls or ``map`` chains.
    """
    coordinates = iter((desired - features).tolist())
    total = 0.0  # 0 + the first distance is that distance: the sum is left to right from the first
    for du in coordinates:
        dv = next(coordinates)
        total += _sqrt(du * du + dv * dv)
    return total * inverse_dot_count


def feature_errors(desired: np.ndarray, features: np.ndarray, inverse_dot_count: float) -> np.ndarray:
    """:func:`feature_error` of each row of ``desired`` and ``features`` (N, m), shape (N,) (px); the same bits.

    The distances are laid out one dot per row, ``(m / 2, N)``, so that one reduction over
    the dots adds them left to right (numpy reduces an outer axis element by element in
    order; a test checks the bits against :func:`feature_error` for batches of 1 to many).
    They are transposed there by one copy of the squared distances (adding straight into a
    transposed array writes one element per env and dot: several times slower for many envs).
    """
    difference = np.subtract(desired, features)
    np.multiply(difference, difference, out=difference)
    distances = np.add(difference[:, 0::2], difference[:, 1::2]).T.copy()
    np.sqrt(distances, out=distances)
    if len(difference) < 2:
        # A single row is one contiguous run, which numpy would sum pairwise: add in order.
        total = distances[0].copy()
        for dot in range(1, len(distances)):
            total += distances[dot]
    else:
        total = np.add.reduce(distances, axis=0)
    total *= inverse_dot_count
    return total


_ACTION_RULE = "a normalised joint step of shape (3,) with finite values, clipped to [-1, 1]"


class StereoServoEnv(gym.Env):
    """A 3-DOF stage with a dot plate seen by two fixed cameras, servoing on a task.

    Parameters
    ----------
    task : Task or str
        The task (:func:`vs_gym.tasks.make_task` spec: ``"tracking"``,
        ``"positioning(tolerance=2)"``, or a :class:`vs_gym.tasks.Task`).
    n_points, noise_std, feature_mode, render_mode, noise_model, detection_std, image_noise_std
        As for tracking.
    stage, cameras, teach_noise, action_delay
        See :class:`vs_gym.envs.stereo_tracking.StereoTrackingEnv`, which describes the
        spaces, the arguments and the noise protocol in full.

    Attributes
    ----------
    rig : StereoRig
    measurement : Measurement
    task : Task
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(
        self,
        task: Task | str = "tracking",
        n_points: int = 5,
        noise_std: float = 0.0,
        feature_mode: str = "projected",
        render_mode: str | None = None,
        noise_model: NoiseModel | float | str | None = None,
        detection_std: float | None = None,
        image_noise_std: float | None = None,
        stage: Stage | None = None,
        cameras=None,
        teach_noise: bool = False,
        action_delay: int = 0,
    ):
        self.task = make_task(task)
        check_choice("render_mode", render_mode, (None, *self.metadata["render_modes"]))
        if not isinstance(teach_noise, (bool, np.bool_)):
            raise ValueError(f"teach_noise must be True or False, got {teach_noise!r}")
        self.action_delay = check_integer("action_delay", action_delay, low=0)
        self.render_mode = render_mode
        self.rig = StereoRig(
            stage=stage if stage is not None else Stage(),
            target=DotTarget(n_points=n_points),
            cameras=cameras if cameras is not None else default_cameras(),
        )
        sensor = make_sensor(feature_mode, self.rig, detection_std=detection_std, image_noise_std=image_noise_std)
        self.measurement = Measurement(self.rig, sensor, self._noise_model(noise_std, noise_model), teach_noise)
        self.feature_mode = feature_mode
        self._check_episode_memory(self.task.n_references)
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
        self._n_features = m
        self._q = (0.0, 0.0, 0.0)
        self._features = np.zeros(m)
        self._step_index = self._row = 0
        # The taught features of every reference, shown (first m) and before the added noise (last m),
        # side by side so that a step copies both with one call; _desired and _desired_detected view them.
        self._desired_pair = np.zeros((1, 2 * m))
        self._desired, self._desired_detected = self._desired_pair[:, :m], self._desired_pair[:, m:]
        self._last_row = 0
        self._desired_joints = np.zeros((1, stage.n_joints))
        self._desired_joint_rows = self._desired_joints.tolist()
        self._detection_rng = self._noise_rng = np.random.default_rng(0)
        self._draws = MeasurementDraws(np.zeros((0, m)))
        self._draw_row = self._draw_count = 0
        # Commands not applied yet (action_delay > 0), oldest first.
        self._pending_commands: deque | None = None
        self._path: deque = deque(maxlen=RENDER_PATH_LENGTH)

    # --- the pieces' parts, under the names of v0.1 ------------------------------------------
    @property
    def sensor(self):
        """The feature sensor (``measurement.sensor``)."""
        return self.measurement.sensor

    @sensor.setter
    def sensor(self, value):
        self.measurement.sensor = value

    @property
    def noise_model(self) -> NoiseModel:
        """The added-noise model (``measurement.noise_model``)."""
        return self.measurement.noise_model

    @noise_model.setter
    def noise_model(self, value):
        self.measurement.noise_model = value

    @property
    def teach_noise(self) -> bool:
        """Whether the taught references carry the added noise (``measurement.teach_noise``)."""
        return self.measurement.teach_noise

    @staticmethod
    def _noise_model(noise_std, noise_model) -> NoiseModel:
        """The added-noise model: ``noise_model`` (a :func:`vs_gym.noise.make_noise` spec) or Gaussian ``noise_std``."""
        noise_std = check_number("noise_std", noise_std, low=0, unit="px")
        if noise_model is None:
            return GaussianNoise(noise_std)
        if noise_std != 0:
            raise ValueError(
                f"give noise_std or noise_model, not both (got noise_std={noise_std:g} and noise_model={noise_model!r})"
            )
        return make_noise(noise_model, "noise_model")

    def _check_episode_memory(self, n_references: int) -> None:
        """Refuse an episode whose references would not fit in memory (estimated against :data:`MAX_EPISODE_BYTES`).

        Per reference: its joint positions, the taught features (twice with ``teach_noise``:
        with and without the added noise), and the planning's and teaching's temporaries.
        """
        per_reference = 8 * (24 + self.rig.n_features * (4 if self.teach_noise else 3))
        needed = n_references * per_reference
        if needed > MAX_EPISODE_BYTES:
            raise ValueError(
                f"an episode of {n_references} references needs about {needed / 1024**3:.1f} GiB for its references "
                f"and taught features, more than the {MAX_EPISODE_BYTES / 1024**3:g} GiB allowed: use at most about "
                f"{MAX_EPISODE_BYTES // per_reference} references per episode (fewer n_trajectories or "
                "points_per_trajectory), and several episodes"
            )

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

    def future_desired(self, steps: int = 1) -> np.ndarray:
        """The taught features of the reference ``steps`` control periods ahead, shape ``(m,)`` (px).

        A privileged channel (the references' future is unknown to a real controller): for the
        laws that measure what preview of the trajectory is worth. ``future_desired(k)`` now is
        ``observation["desired"]`` ``k`` steps later; past the episode's last reference it is
        the last reference (which the open-ended tasks keep showing). ``steps=0`` is the
        current reference.

        Raises
        ------
        ValueError
            If ``steps`` is not an integer >= 0.
        """
        steps = check_integer("steps", steps, low=0)
        return self._desired[min(self._step_index + steps, self._last_row)].copy()

    def calibrate(self, n_poses: int = 30, seed: int | None = None):
        """Weak calibration of this rig: estimate ``F`` from features at random stage poses.

        Measurements use the environment's own sensor and noise model, as calibrating the
        real rig would. See :func:`vs_gym.calibration.calibrate_fundamental_matrix`.
        """
        return self.measurement.calibrate(n_poses=n_poses, seed=seed)

    def measure_noise(self, n_frames: int = 10, seed: int | None = None) -> float:
        """The feature noise level (px) a user of the rig would measure with the stage at rest.

        The stage is put at a random pose with every dot visible, ``n_frames`` still frames are
        measured (the sensor's detection error plus the added noise, as in a step), and the
        result is the pooled standard deviation of every coordinate about its own mean over the
        frames: ``sqrt(mean_i var_i)`` with ``ddof=1``. For Gaussian noise it estimates
        ``hypot(detection_std, noise_std)``, with ``m (n_frames - 1)`` degrees of freedom.
        What a still rig cannot show (the rendered mode's perspective bias, a constant per pose)
        is not in it.

        It draws from its own generator (``numpy.random.default_rng(seed)``; fresh entropy
        when ``seed`` is None, as :meth:`calibrate`) and leaves the episode untouched: its
        state, its streams and the stage's pose.

        Parameters
        ----------
        n_frames : int
            Still frames, >= 2. Default 10.
        seed : int, optional
            Seed of the pose and of the frames' noise.

        Returns
        -------
        float
        """
        return self.measurement.measure_noise(n_frames=n_frames, seed=seed)

    # --- gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Plan and teach a new episode; the stage starts at the task's start pose.

        Raises
        ------
        ValueError
            If ``options`` is not None or an empty dict (the env takes no reset options), or
            ``seed`` is not None or an integer >= 0; the env is unchanged.
        """
        if options is not None and (not isinstance(options, dict) or options):
            raise ValueError(f"options must be None or an empty dict (the env takes none), got {options!r}")
        super().reset(seed=check_seed("seed", seed))
        start, self._desired_joints, self._desired_pair, self._detection_rng, self._noise_rng = self._begin_episode(
            self.np_random
        )
        m = self.rig.n_features
        self._desired, self._desired_detected = self._desired_pair[:, :m], self._desired_pair[:, m:]
        # The reference joints as floats: a step reads three of them (cheaper than a numpy row).
        self._desired_joint_rows = self._desired_joints.tolist()
        self._last_row = len(self._desired_pair) - 1
        self._draws = MeasurementDraws(np.zeros((0, m)))
        self._draw_row = self._draw_count = 0
        self._pending_commands = deque([(0.0, 0.0, 0.0)] * self.action_delay) if self.action_delay else None
        self._q = tuple(float(value) for value in start)
        self._step_index = self._row = 0
        detected, features, visible = self._measure_next()
        if not visible:
            # A detector only reports centroids inside the image, as in step().
            detected, features = self._clip(detected), self._clip(features)
        self._features = features
        self._path.clear()
        if self.render_mode is not None:
            self._path.append(self._features)
        pair, m = self._desired_pair[0].copy(), self.rig.n_features
        desired, desired_detected = pair[:m], pair[m:]
        error = feature_error(desired, self._features, self._inverse_dot_count)
        q0, q1, q2 = self._q
        joints, info = self._info(q0, q1, q2, 0.0, 0.0, 0.0, False, False, error, detected, desired_detected, 0)
        self.task.status(0, error, info)
        observation = {"features": self._features.copy(), "joints": joints, "desired": desired}
        return observation, info

    def step(self, action):
        """Move the joints by ``action * joint_step_limit`` and measure the features.

        With ``action_delay = d > 0`` the move applied is the command given ``d`` steps
        earlier (zero during the first ``d`` steps of an episode).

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
        if self._pending_commands is not None:
            self._pending_commands.append((c0, c1, c2))
            c0, c1, c2 = self._pending_commands.popleft()
        (l0, l1, l2), (b0, b1, b2) = self._step_limit, self._joint_bounds
        p0, p1, p2 = self._q
        t0, t1, t2 = p0 + c0 * l0, p1 + c1 * l1, p2 + c2 * l2
        q0 = b0[0] if t0 < b0[0] else (b0[1] if t0 > b0[1] else t0)
        q1 = b1[0] if t1 < b1[0] else (b1[1] if t1 > b1[1] else t1)
        q2 = b2[0] if t2 < b2[0] else (b2[1] if t2 > b2[1] else t2)
        at_joint_limit = q0 != t0 or q1 != t1 or q2 != t2
        self._q = q = (q0, q1, q2)
        self._step_index = step_index = self._step_index + 1
        row = self._draw_row
        if row < self._draw_count:
            # _measure_next's usual case, inline (a call less on the hot path).
            self._draw_row = row + 1
            detected, features, visible = self.measurement.measure_at(q, self._draws, row)
        else:
            detected, features, visible = self._measure_next()
        if not visible:
            # A detector only reports centroids inside the image.
            detected, features = self._clip(detected), self._clip(features)
        if self.render_mode is not None:
            # The render's own copy: the observation's array is the user's, who may change it.
            self._features = features.copy()
            self._path.append(self._features)
        last_row = self._last_row
        # The references' last row stays desired once the steps pass it (open-ended tasks).
        self._row = row = step_index if step_index < last_row else last_row
        # Fresh arrays in every observation and info (users keep them): both in one copy.
        pair, m = self._desired_pair[row].copy(), self._n_features
        desired, desired_detected = pair[:m], pair[m:]
        error = feature_error(desired, features, self._inverse_dot_count)
        joints, info = self._info(
            q0,
            q1,
            q2,
            q0 - p0,
            q1 - p1,
            q2 - p2,
            step_clipped,
            at_joint_limit,
            error,
            detected,
            desired_detected,
            row,
        )
        terminated = self.task.status(step_index, error, info)
        if not visible:
            terminated = True
            info["termination_reason"] = "a dot left the image of a camera"
        observation = {"features": features, "joints": joints, "desired": desired}
        return observation, -error, terminated, False, info

    def render(self):
        """Both camera views side by side: current dots, desired dots and the recent path.

        Returns None, with Gymnasium's warning, when the env was made without a render mode.
        """
        if self.render_mode is None:
            env_id = self.spec.id if self.spec is not None else "vs_gym/StereoTracking-v0"
            gym.logger.warn(
                "You are calling render method without specifying any render mode, so it returns None. "
                f'Make the env with one, e.g. gym.make("{env_id}", render_mode="rgb_array")'
            )
            return None
        from vs_gym.rendering import draw_stereo_views

        return draw_stereo_views(self.rig, self._features, self._desired[self._row], self._path)

    # --- internals ------------------------------------------------------------------------
    @staticmethod
    def _action_values(action) -> tuple[float, float, float]:
        """The three action values as floats, or ValueError naming the allowed shape and range."""
        if np.iscomplexobj(action):  # numpy's conversion would drop the imaginary parts
            raise ValueError(f"action must be {_ACTION_RULE}; got complex values {action!r}")
        try:
            values = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action must be {_ACTION_RULE}; got {action!r}") from None
        if values.shape != (3,):
            raise ValueError(f"action must be {_ACTION_RULE}; got shape {values.shape}")
        return tuple(values.tolist())

    def _clip(self, features: np.ndarray) -> np.ndarray:
        return self.measurement.clip(features)

    def _begin_episode(self, np_random: np.random.Generator, measurement: Measurement | None = None):
        """Plan and teach an episode from ``np_random``: the start pose, the reference joints,
        the taught pairs (:meth:`vs_gym.measurement.Measurement.teach`), and the episode's
        detection and added-noise streams. The one episode start of the single and the vector env
        (which passes each env's ``measurement``; None: this env's)."""
        # Spawned in v0.1's order for the first three (so that without added noise an episode is
        # v0.1's to the last bit), then the two streams of the added noise.
        plan_rng, teach_rng, detection_rng, teach_noise_rng, noise_rng = np_random.spawn(5)
        start, reference_joints = self.task.plan(self.rig, plan_rng)
        desired_joints = np.array(reference_joints, dtype=float)
        measurement = self.measurement if measurement is None else measurement
        desired_pair = measurement.teach(desired_joints, teach_rng, teach_noise_rng)
        desired_joints.flags.writeable = False
        desired_pair.flags.writeable = False
        return start, desired_joints, desired_pair, detection_rng, noise_rng

    def _measure_next(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """At the current pose, with the next row of the drawn randomness: the detected features
        (before the added noise), the measured ones (after it) (px), and whether all are visible."""
        row = self._draw_row
        if row >= self._draw_count:
            n = self.measurement.chunk_length(self.task.measurements_per_chunk)
            self._draws = self.measurement.draw(self._detection_rng, self._noise_rng, n)
            self._draw_count, row = len(self._draws), 0
        self._draw_row = row + 1
        return self.measurement.measure_at(self._q, self._draws, row)

    def _info(
        self, q0, q1, q2, m0, m1, m2, step_clipped, at_joint_limit, feature_error, detected, desired_detected, row
    ):
        """The observation's joints and the step's info, at pose ``(q0, q1, q2)`` after the move
        ``(m0, m1, m2)``, at reference ``row``: the three joint vectors in one fresh array."""
        d0, d1, d2 = self._desired_joint_rows[row]
        vectors = np.array((q0, q1, q2, m0, m1, m2, d0, d1, d2), dtype=float)
        # Squares as products: x * x is one correctly rounded operation, as the vector env's, where
        # x ** 2 goes through the C library's pow (not always correctly rounded: 1 in ~1000 differs).
        e0, e1, e2 = d0 - q0, d1 - q1, d2 - q2
        return vectors[:3], {
            "desired_joints": vectors[6:],
            "move": vectors[3:6],
            "feature_error": feature_error,
            "joint_error": math.sqrt(e0 * e0 + e1 * e1 + e2 * e2),
            "step_clipped": step_clipped,
            "at_joint_limit": at_joint_limit,
            "features_detected": detected,
            "desired_detected": desired_detected,
        }
