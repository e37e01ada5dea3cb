"""The native vector environments: N rigs stepped as numpy arrays.

``gym.make_vec("vs_gym/StereoTracking-v0", num_envs=N)`` builds a
:class:`StereoTrackingVectorEnv` (``gym.make_vec("vs_gym/StereoPositioning-v0", ...)`` a
:class:`StereoPositioningVectorEnv`). They drive the same pieces as the single env (its rig and
stage kinematics, its :class:`vs_gym.measurement.Measurement`, its task, and its episode start
:meth:`~vs_gym.envs.stereo_servo_env.StereoServoEnv._begin_episode`), batched: one product for
every rig's features, one gather for every env's drawn noise and reference.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector.utils import batch_space

from vs_gym.envs.stereo_positioning import StereoPositioningEnv
from vs_gym.envs.stereo_servo_env import _ACTION_RULE, RENDER_PATH_LENGTH, StereoServoEnv, feature_errors
from vs_gym.envs.stereo_tracking import StereoTrackingEnv
from vs_gym.validation import check_integer, check_seed

#: The info entry of an episode that ended because a dot left an image, as the single env's.
_LEFT_THE_IMAGE = "a dot left the image of a camera"
#: The entries of every step's info besides the task's, as the single env's, in ``_info``'s order of their values.
_STEP_INFO_KEYS = (
    "desired_joints",
    "move",
    "feature_error",
    "joint_error",
    "step_clipped",
    "at_joint_limit",
    "features_detected",
    "desired_detected",
)
#: Their "_key" masks' keys.
_STEP_MASK_KEYS = tuple(f"_{key}" for key in _STEP_INFO_KEYS)


class StereoServoVectorEnv(gym.vector.VectorEnv):
    """
    ## Description

    ``num_envs`` copies of a vs-gym servoing environment stepped together as numpy arrays:
    one rig, one sensor and one task shared by all, and per env its added-noise model (one for
    all, or one each), its pose, its episode's references and its own random streams. Env
    ``i`` reset with seed ``s + i`` (``reset(seed=s)``) runs exactly the single env with env
    ``i``'s noise model reset with seed ``s + i`` under the same actions, autoresets included
    (common random numbers; a test checks it to the bit, for every noise model, mixed in one
    batch too, and both ids).

    ## Action Space

    ``Box(-1, 1, (num_envs, 3), float32)``: each env's normalised joint step, as the single
    env's. A wrong shape or a non-finite value raises ``ValueError`` and leaves every env
    unchanged.

    ## Observation Space

    The single env's ``Dict`` batched: ``features`` and ``desired`` ``(num_envs, m)`` (px),
    ``joints`` ``(num_envs, 3)`` ``(mm, deg, deg)``.

    ## Rewards, Starting State, Episode End

    As the single env's (:class:`vs_gym.envs.stereo_tracking.StereoTrackingEnv`,
    :class:`vs_gym.envs.stereo_positioning.StereoPositioningEnv`); the positioning task is
    truncated after ``max_episode_steps`` (100 at registration), as ``gym.make``'s ``TimeLimit``
    does. Gymnasium 1.x's next-step autoreset: the step after an env's episode ended returns
    that env's reset observation and info, reward 0, and neither terminated nor truncated (its
    action is ignored).

    ## Info

    Gymnasium's dict of arrays: every entry of the single env's info stacked over the envs
    (strings as object arrays), each with its ``"_key"`` mask saying which envs have it
    (``termination_reason`` only the envs that lost a dot).

    Privileged channels, batched (ground truth, for the experiment layer and privileged
    agents): :meth:`true_jacobian` ``(num_envs, m, 3)``, :meth:`future_desired`
    ``(num_envs, m)``. What a user of the rig can measure: :meth:`calibrate` and
    :meth:`measure_noise` of env ``index`` (the shared rig and sensor, with env ``index``'s
    added noise). ``noise_models``: each env's model.

    ## Arguments

    ```python
    import gymnasium as gym
    import vs_gym
    envs = gym.make_vec("vs_gym/StereoTracking-v0", num_envs=256, noise_std=0.5)
    mixed = gym.make_vec("vs_gym/StereoTracking-v0", num_envs=2, noise_model=["0", "student_t(nu=3)"])
    ```

    `num_envs` (>= 1) and every keyword of the single env; `max_episode_steps` (None or >= 1).
    `noise_model` may be a list or tuple of `num_envs` specs (anything the single env's
    `noise_model` takes), and `noise_std` a list, tuple or 1-d array of `num_envs` stds (px):
    env `i` takes the `i`-th (a scalar is every env's; a wrong length is a `ValueError`).
    ``render_mode="rgb_array"`` renders the first env.

    ## Version History

    - v0 (0.3): initial release.
    """

    #: The single env class whose pieces this vector env drives.
    single_env_class: type[StereoServoEnv] = StereoServoEnv
    metadata = {"render_modes": ["rgb_array"], "render_fps": 25, "autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, max_episode_steps: int | None = None, **env_options):
        self.num_envs = check_integer("num_envs", num_envs, low=1)
        self.max_episode_steps = (
            None if max_episode_steps is None else check_integer("max_episode_steps", max_episode_steps, low=1)
        )
        noise_options = _noise_options_per_env(self.num_envs, env_options)
        #: The single env whose rig, sensor and task every env of the batch uses (with env 0's noise).
        self.env = self.single_env_class(**{**env_options, **noise_options[0]})
        self.rig, self.measurement, self.task = self.env.rig, self.env.measurement, self.env.task
        #: Each env's measurement: the shared rig, sensor and teaching protocol with its own added noise.
        self._measurements = self._measurements_of(noise_options)
        #: Each env's added-noise model (:mod:`vs_gym.noise`).
        self.noise_models = tuple(measurement.noise_model for measurement in self._measurements)
        self.render_mode = self.env.render_mode
        self.single_observation_space = self.env.observation_space
        self.single_action_space = self.env.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.joint_step_limit = self.env.joint_step_limit
        n, m = self.num_envs, self.rig.n_features
        self._m = m
        self._envs = np.arange(n)
        self._q = np.zeros((n, 3))
        # The bounds of a step's arithmetic, one row per env: an operation on two (N, 3) arrays
        # runs numpy's contiguous loop, where a (3,) row broadcast loops three values per env.
        stage = self.rig.stage
        self._command_bounds = np.full((n, 3), -1.0), np.full((n, 3), 1.0)
        self._joint_bounds = np.tile(stage.lower_array, (n, 1)), np.tile(stage.upper_array, (n, 1))
        self._step_limits = np.tile(self.joint_step_limit, (n, 1))
        self._step_index = np.zeros(n, dtype=np.int64)
        # Per-episode arrays are stored row (reference or drawn measurement) first, env second,
        # so that a step of envs in step reads one contiguous block instead of N scattered rows;
        # the pairs (shown / before the added noise; detection error / plus the added noise) as
        # two (N, m) blocks, so that the observation's arrays are contiguous.
        n_references = self.task.n_references
        self._desired_pairs = np.zeros((n_references, 2, n, m))
        self._desired_joints = np.zeros((n_references, n, 3))
        #: The last reference row: every episode of the task has ``n_references`` references.
        self._last_row = n_references - 1
        self._chunk = self.measurement.chunk_length(self.task.measurements_per_chunk)
        self._additive = self.measurement.sensor.additive
        self._added_noise = None if self._additive else np.zeros((self._chunk, n, m))
        self._pixel_errors = np.zeros((self._chunk, 2, n, m)) if self._additive else None
        self._surely_visible = np.zeros((self._chunk, n), dtype=bool)
        # While the envs draw together (a common draw row): per row, whether every env's
        # measurement is surely visible, as bools (a step reads one: cheaper than numpy's all()).
        self._rows_surely_visible: list = []
        self._sensor_draws: list | None = None if self._additive else [None] * n
        self._draw_row = np.full(n, self._chunk, dtype=np.int64)
        # While every env is at the same step and draw row (they started together: the usual
        # case), those rows as ints, so that a step slices instead of gathering; else None.
        self._common_step: int | None = None
        self._common_draw_row: int | None = None
        self._detection_rngs: list = [None] * n
        self._noise_rngs: list = [None] * n
        self._np_randoms: list = [None] * n
        self._delay = self.env.action_delay
        self._pending = np.zeros((n, self._delay, 3))
        self._pending_head = 0
        self._autoreset = np.zeros(n, dtype=bool)
        self._any_autoreset = False
        # Whether reset() was called: a step before it has no episode to step.
        self._has_reset = False
        # The envs' last measured features, the env's own copy (a masked reset's untouched envs, the render).
        self._features = np.zeros((n, m))
        # The "_key" mask of an entry every env has: one read-only array shared by those entries.
        self._every_env = np.ones(n, dtype=bool)
        self._every_env.flags.writeable = False
        self._projected = np.empty((n, m))  # the noise-free features of a step (work array)
        # Per env and joint, whether its command was clipped (row 0) and its move stopped at a
        # joint limit (row 1) (work array). An env's three flags and a fourth always False are
        # one 32-bit word, nonzero when any flag is (whatever the byte order): one comparison
        # gives both info entries (a reduction over three joints costs a loop per env).
        self._joint_flags = np.zeros((2, n, 4), dtype=bool)
        self._joint_flag_words = self._joint_flags.view(np.uint32).reshape(2, n)
        self._path: list = []

    # --- privileged channels and measurements of the rig ------------------------------------
    @property
    def joints(self) -> np.ndarray:
        """Every env's joint positions ``(num_envs, 3)`` ``(mm, deg, deg)`` (a copy)."""
        return self._q.copy()

    def true_jacobian(self) -> np.ndarray:
        """Every env's true image Jacobian at its current pose, ``(num_envs, m, 3)`` (px/mm, px/deg, px/deg)."""
        return self.rig.jacobian_many(self._q)

    def future_desired(self, steps: int = 1) -> np.ndarray:
        """Every env's taught features ``steps`` periods ahead (the last one past the end), ``(num_envs, m)`` (px).

        Raises
        ------
        ValueError
            If ``steps`` is not an integer >= 0.
        """
        steps = check_integer("steps", steps, low=0)
        rows = np.minimum(self._step_index + steps, self._last_row)
        return self._desired_pairs[rows, 0, self._envs]

    def calibrate(self, n_poses: int = 30, seed: int | None = None, index: int = 0):
        """Weak calibration of env ``index`` (:meth:`StereoServoEnv.calibrate`): the shared rig and
        sensor with env ``index``'s added noise."""
        index = check_integer("index", index, 0, self.num_envs - 1)
        return self._measurements[index].calibrate(n_poses=n_poses, seed=seed)

    def measure_noise(self, n_frames: int = 10, seed: int | None = None, index: int = 0) -> float:
        """The feature noise at rest of env ``index`` (px) (:meth:`StereoServoEnv.measure_noise`),
        with its own added noise."""
        index = check_integer("index", index, 0, self.num_envs - 1)
        return self._measurements[index].measure_noise(n_frames=n_frames, seed=seed)

    # --- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        """Reset every env: env ``i`` from seed ``seed + i`` (a list: one seed per env; None: each env
        continues its own random stream, as the single env's ``reset()``, from fresh entropy the first time).

        ``options={"reset_mask": mask}`` (Gymnasium's convention; a boolean array ``(num_envs,)``)
        resets only the envs of ``mask``, at once: each continues its own random stream, as the
        single env's ``reset()`` without a seed does, unless ``seed`` gives it one; the other
        envs keep their state and their rows of the observation are their last ones; the info
        holds the reset envs' entries only (the others masked out).

        Raises
        ------
        ValueError
            If ``seed`` is not an integer >= 0, None, or a list of ``num_envs`` such seeds (or
            None), ``options`` holds another key than ``reset_mask``, or ``reset_mask`` is not a
            boolean array of shape ``(num_envs,)`` with a True value or comes before the first
            reset; no env changes.
        """
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"options must be None or a dict, got {options!r}")
        unknown = sorted(str(key) for key in (options or {}) if key != "reset_mask")
        if unknown:
            # A misspelt reset_mask would otherwise reset every env.
            raise ValueError(f"options may only hold 'reset_mask', got {', '.join(map(repr, unknown))}")
        mask = None if options is None else options.get("reset_mask")
        if mask is not None:
            mask = np.asarray(mask)
            if mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
                raise ValueError(
                    f"options['reset_mask'] must be a boolean array of shape ({self.num_envs},), "
                    f"got {mask.dtype} of shape {mask.shape}"
                )
            if not mask.any():  # as Gymnasium's SyncVectorEnv
                raise ValueError(f"options['reset_mask'] must hold at least one True value, got {mask}")
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs:
                raise ValueError(f"seed must be an integer or a list of {self.num_envs} seeds, got {len(seed)} seeds")
            # Every seed checked before any env is reseeded (numpy's integers as Python's, as a single seed).
            seeds = [check_seed(f"seed[{index}]", env_seed) for index, env_seed in enumerate(seed)]
        else:
            try:
                first = check_integer("seed", seed, low=0)
            except ValueError:
                raise ValueError(
                    f"seed must be None, an integer >= 0 (env i then gets seed + i) or a list of "
                    f"{self.num_envs} seeds, got {seed!r}"
                ) from None
            seeds = [first + i for i in range(self.num_envs)]
        if mask is not None and not self._has_reset:
            raise ValueError("options['reset_mask'] needs a first reset() of every env")
        self._has_reset = True
        if mask is not None:
            indices = np.flatnonzero(mask)
            for index in indices.tolist():
                if seeds[index] is not None:
                    self._np_randoms[index], _ = seeding.np_random(seeds[index])
            self._autoreset[indices] = False
            self._any_autoreset = bool(self._autoreset.any())
            _, info = self._reset_envs(indices)
            # The others' last observation, from the env's own state (not from the arrays the
            # user was given, which they may have changed).
            rows = np.minimum(self._step_index, self._last_row)
            observation = {
                "features": self._features.copy(),
                "joints": self._q.copy(),
                "desired": self._desired_pairs[rows, 0, self._envs],
            }
            return observation, info
        for index, env_seed in enumerate(seeds):
            # Without a seed an env continues its own stream, as the single env's reset() does
            # (fresh entropy only for an env never seeded).
            if env_seed is not None or self._np_randoms[index] is None:
                self._np_randoms[index], _ = seeding.np_random(env_seed)
        self._autoreset[:] = False
        self._any_autoreset = False
        self._pending_head = 0
        return self._reset_envs(self._envs)

    def step(self, actions):
        """Step every env (the envs whose episode ended at the last step are reset instead).

        Raises
        ------
        ValueError
            If ``actions`` does not have shape ``(num_envs, 3)`` or is not finite; no env changes.
        gymnasium.error.ResetNeeded
            If ``reset()`` was not called yet (as ``gym.make``'s envs raise).
        """
        if not self._has_reset:
            raise gym.error.ResetNeeded("Cannot call step() before calling reset()")
        commands = _commands(actions, self.num_envs)
        n = self.num_envs
        any_resetting = self._any_autoreset
        resetting = self._autoreset
        # np.clip's values, through the two ufuncs (np.clip's Python layer costs more than both).
        low, high = self._command_bounds
        clipped = np.maximum(commands, low)
        np.minimum(clipped, high, out=clipped)
        flags, flag_words = self._joint_flags, self._joint_flag_words
        np.not_equal(clipped, commands, out=flags[0, :, :3])
        # A non-finite command is one that clipping changes (inf to 1, NaN != NaN): the full
        # test only when some command was clipped, before any state changes.
        if np.count_nonzero(flag_words[0]) and not np.isfinite(commands).all():
            raise ValueError(f"actions must be, per env, {_ACTION_RULE}; got non-finite values")
        if self._delay:
            stepping = ~resetting
            applied = self._pending[:, self._pending_head].copy()
            self._pending[stepping, self._pending_head] = clipped[stepping]
            self._pending_head = (self._pending_head + 1) % self._delay
            clipped = applied
        previous = self._q
        target = clipped
        target *= self._step_limits
        target += previous
        # The pose, the move and the reference joints in one fresh array, as the single env's:
        # the observation's joints and the info's move and desired_joints view it.
        vectors = np.empty((3, n, 3))
        observed = vectors[0]
        lower, upper = self._joint_bounds
        np.maximum(target, lower, out=observed)
        np.minimum(observed, upper, out=observed)
        np.not_equal(observed, target, out=flags[1, :, :3])
        # (Rows by index, not by unpacking: unpacking an array looks for a third row, whose
        # IndexError costs more than the two rows.)
        joint_flags = np.not_equal(flag_words, 0)
        step_clipped, at_joint_limit = joint_flags[0], joint_flags[1]
        np.subtract(observed, previous, out=vectors[1])
        if any_resetting:
            observed[resetting] = previous[resetting]
            stepping = ~resetting
            self._step_index += stepping
            self._common_step = None  # set again by the reset below if every env resets
        else:
            self._step_index += 1
            if self._common_step is not None:
                self._common_step += 1
        self._q = observed.copy()  # the env's own (the user may change the observation's)
        detected, features, visible = self._measure(self._envs)
        if self._common_step is not None:
            row = min(self._common_step, self._last_row)
            pair = self._desired_pairs[row].copy()
            desired, desired_detected = pair[0], pair[1]
            vectors[2] = self._desired_joints[row]
        else:
            rows = np.minimum(self._step_index, self._last_row)
            desired, desired_detected = (
                self._desired_pairs[rows, 0, self._envs],
                self._desired_pairs[rows, 1, self._envs],
            )
            vectors[2] = self._desired_joints[rows, self._envs]
        feature_error = self._feature_errors(desired, features)
        terminated, info = self._info(
            vectors, step_clipped, at_joint_limit, feature_error, detected, desired_detected, visible
        )
        reward = np.negative(feature_error)
        truncated = (
            self._step_index >= self.max_episode_steps
            if self.max_episode_steps is not None
            else np.zeros(self.num_envs, dtype=bool)
        )
        observation = {"features": features, "joints": observed, "desired": desired}
        if any_resetting:
            indices = np.flatnonzero(resetting)
            reset_observation, reset_info = self._reset_envs(indices)
            for key in observation:
                observation[key][indices] = reset_observation[key][indices]
            info = _merge_reset_info(info, reset_info, resetting)
            reward[indices] = 0.0
            terminated[indices] = False
            truncated[indices] = False
        # The env's own copy (a partial reset's untouched envs, the render): the observation's
        # array is the user's, who may change it.
        np.copyto(self._features, features)
        if self.render_mode is not None:
            self._path.append(features[0].copy())
            if resetting[0]:
                self._path = [features[0].copy()]
            del self._path[:-RENDER_PATH_LENGTH]
        self._autoreset = autoreset = terminated | truncated
        self._any_autoreset = np.count_nonzero(autoreset) > 0  # (cheaper than any() on a short array)
        return observation, reward, terminated, truncated, info

    def render(self):
        """Both camera views of the first env (as the single env's ``render``), or None without a render mode."""
        if self.render_mode is None:
            gym.logger.warn("You are calling render method without specifying any render mode, so it returns None.")
            return None
        from vs_gym.rendering import draw_stereo_views

        row = min(int(self._step_index[0]), self._last_row)
        return draw_stereo_views(self.rig, self._features[0], self._desired_pairs[row, 0, 0], self._path)

    # --- internals ----------------------------------------------------------------------------
    def _measurements_of(self, noise_options: list[dict]) -> list:
        """Per env, the shared measurement with that env's noise model (one object per distinct model)."""
        first = self.measurement
        if len(noise_options) == 1 or all(options == noise_options[0] for options in noise_options):
            return [first] * self.num_envs
        by_model = {first.noise_model: first}
        measurements = []
        for index, options in enumerate(noise_options):
            try:
                model = self.single_env_class._noise_model(options.get("noise_std", 0.0), options.get("noise_model"))
            except ValueError as error:
                raise ValueError(f"env {index}: {error}") from None
            try:
                measurement = by_model.get(model)
                if measurement is None:
                    measurement = by_model[model] = first.with_noise(model)
            except TypeError:  # an unhashable custom model: its own measurement
                measurement = first.with_noise(model)
            measurements.append(measurement)
        return measurements

    def _reset_envs(self, indices: np.ndarray):
        """Start a new episode in the envs ``indices`` (their ``np_random`` continues); the batch's
        observation and info with those envs' rows filled."""
        m = self._m
        for index in indices.tolist():
            start, joints, pairs, self._detection_rngs[index], self._noise_rngs[index] = self.env._begin_episode(
                self._np_randoms[index], self._measurements[index]
            )
            self._desired_joints[:, index], self._desired_pairs[:, :, index] = joints, pairs.reshape(-1, 2, m)
            self._q[index] = start
            self._draw_row[index] = self._chunk
        self._step_index[indices] = 0
        every = len(indices) == self.num_envs
        # Envs reset together are in step until one of them resets alone.
        self._common_step = 0 if every else None
        self._common_draw_row = self._chunk if every else None
        if self._delay:
            self._pending[indices] = 0.0
        detected, features, visible = self._measure(indices)
        desired, desired_detected = self._desired_pairs[0, 0, indices], self._desired_pairs[0, 1, indices]
        feature_error = self._feature_errors(desired, features)
        # The pose, no move, the first reference's joints (as _info takes them).
        vectors = np.zeros((3, len(indices), 3))
        vectors[0], vectors[2] = self._q[indices], self._desired_joints[0, indices]
        no_flags = np.zeros(len(indices), dtype=bool)
        # A reset's info has no termination entry (the single env ignores an invisible start too).
        _, info = self._info(
            vectors, no_flags, no_flags.copy(), feature_error, detected, desired_detected, None, indices
        )
        self._features[indices] = features
        if self.render_mode is not None and indices[0] == 0:
            self._path = [features[0].copy()]
        observation = {
            "features": np.zeros((self.num_envs, m)),
            "joints": self._q.copy(),
            "desired": np.zeros((self.num_envs, m)),
        }
        observation["features"][indices], observation["desired"][indices] = features, desired
        if every:
            return observation, info
        return observation, _expand_info(info, indices, self.num_envs)

    def _measure(self, indices: np.ndarray):
        """The envs ``indices``' measurements at their poses with their next drawn rows: detected
        (before the added noise) and measured features (px), clipped where a dot is out of view,
        and whether every dot is visible (None: all of them)."""
        every = indices is self._envs or len(indices) == self.num_envs
        row = self._common_draw_row if every else None
        if row is not None:
            if row >= self._chunk:
                self._draw(indices)
                row = 0
                if self._additive:
                    self._rows_surely_visible = self._surely_visible.all(axis=1).tolist()
            self._common_draw_row = row + 1
            self._draw_row += 1
            rows = None
        else:
            exhausted = indices[self._draw_row[indices] >= self._chunk]
            if len(exhausted):
                self._draw(exhausted)
            rows = self._draw_row[indices]
            self._draw_row[indices] += 1
        q = self._q if every else self._q[indices]
        if self._additive:
            # Both measurements in one sum: the projections broadcast against [detection error,
            # detection error + added noise] (the single env's one sum, row by row).
            projected = self.rig.features_at_each(q, out=self._projected if every else None)
            if rows is None:
                errors = self._pixel_errors[row]
            else:
                errors = np.stack((self._pixel_errors[rows, 0, indices], self._pixel_errors[rows, 1, indices]))
            both = np.add(projected, errors)
            detected, features = both[0], both[1]
            if rows is None and self._rows_surely_visible[row]:
                return detected, features, None
            surely = self._surely_visible[row] if rows is None else self._surely_visible[rows, indices]
            if surely.all():
                return detected, features, None
            visible = surely.copy()
            unsure = np.flatnonzero(~visible)
            visible[unsure] = self.rig.features_visible_many(features[unsure])
        else:
            rows = np.full(len(indices), row) if rows is None else rows
            pairs = zip(indices.tolist(), rows.tolist(), strict=True)
            draws = np.stack([self._sensor_draws[index][row] for index, row in pairs])
            detected = self.measurement.sensor.measure_drawn(q, draws)
            features = detected + self._added_noise[rows, indices]
            visible = self.rig.features_visible_many(features)
        if visible.all():
            return detected, features, None
        hidden = np.flatnonzero(~visible)
        detected[hidden] = self.measurement.clip(detected[hidden])
        features[hidden] = self.measurement.clip(features[hidden])
        return detected, features, visible

    def _draw(self, indices: np.ndarray) -> None:
        """Draw the next chunk of measurement randomness of the envs ``indices``."""
        for index in indices.tolist():
            draws = self._measurements[index].draw(self._detection_rngs[index], self._noise_rngs[index], self._chunk)
            if self._additive:
                self._pixel_errors[:, :, index] = draws.pixel_errors.reshape(self._chunk, 2, self._m)
                self._surely_visible[:, index] = draws.surely_visible
            else:
                self._added_noise[:, index] = draws.added_noise
                self._sensor_draws[index] = draws.sensor_draws
            self._draw_row[index] = 0

    def _feature_errors(self, desired: np.ndarray, features: np.ndarray) -> np.ndarray:
        """Mean distance between desired and measured centroids per env (px), as the single env computes it."""
        return feature_errors(desired, features, self.env._inverse_dot_count)

    def _info(
        self, vectors, step_clipped, at_joint_limit, feature_error, detected, desired_detected, visible, indices=None
    ):
        """The task's end and the info of the envs ``indices`` (None: every env, which stepped):
        ``vectors`` (3, k, 3) holds their poses, moves and reference joints; ``visible`` is None
        when every dot of every env is visible."""
        every = indices is None  # every env steps: whole arrays, no gathers
        difference = np.subtract(vectors[2], vectors[0])
        np.multiply(difference, difference, out=difference)
        joint_error = difference[:, 0] + difference[:, 1]
        joint_error += difference[:, 2]
        np.sqrt(joint_error, out=joint_error)
        if every and self._common_step is not None:
            terminated, entries = self.task.status_in_step(self._common_step, feature_error)
        else:
            terminated, entries = self.task.status_many(
                self._step_index.copy() if every else self._step_index[indices], feature_error
            )
        terminated = np.array(terminated, dtype=bool)  # a copy: the task may return one of its entries
        n = len(feature_error)
        mask = self._every_env if n == self.num_envs else np.ones(n, dtype=bool)
        values = (
            vectors[2],
            vectors[1],
            feature_error,
            joint_error,
            step_clipped,
            at_joint_limit,
            detected,
            desired_detected,
        )
        info = dict(zip(_STEP_INFO_KEYS, values, strict=True))
        info.update(entries)
        if visible is not None:
            terminated |= ~visible
            reason = np.full(n, None, dtype=object)
            reason[~visible] = _LEFT_THE_IMAGE
            info["termination_reason"] = reason
        # Every entry's "_key" mask (every env has it), but the termination reason's.
        info.update(dict.fromkeys(_STEP_MASK_KEYS, mask))
        for key in entries:
            info[f"_{key}"] = mask
        if visible is not None:
            info["_termination_reason"] = ~visible
        return terminated, info


def _noise_options_per_env(n: int, options: dict) -> list[dict]:
    """The single env's noise keywords per env: ``noise_model`` (a list or tuple) and ``noise_std``
    (a list, tuple or 1-d array) may give one value per env; a scalar is every env's. One dict
    when neither is per env.

    Raises
    ------
    ValueError
        If a per-env ``noise_model`` or ``noise_std`` does not have ``n`` values.
    """
    keys = [key for key in ("noise_std", "noise_model") if key in options]
    per_env = {}
    for key in keys:
        value = options[key]
        array = key == "noise_std" and isinstance(value, np.ndarray) and value.ndim == 1
        if isinstance(value, (list, tuple)) or array:
            if len(value) != n:
                what = "std (px)" if key == "noise_std" else "spec"
                raise ValueError(
                    f"{key} must be one {what} for every env or a sequence of num_envs={n} of them, got {len(value)}"
                )
            per_env[key] = list(value)
    if not per_env:
        return [{key: options[key] for key in keys}]
    return [{key: per_env[key][index] if key in per_env else options[key] for key in keys} for index in range(n)]


def _commands(actions, n: int) -> np.ndarray:
    """The actions as float64 ``(n, 3)`` (the array itself when it is one already; the step does not change it).

    Raises
    ------
    ValueError
        If ``actions`` is not a real numeric array of shape ``(n, 3)`` (its values' finiteness is the step's test).
    """
    # (A real array, the usual case, skips the complex test's Python call; numpy's conversion
    # would drop the imaginary parts of complex values.)
    is_real_array = type(actions) is np.ndarray and actions.dtype.kind in "fiub"
    if not is_real_array and np.iscomplexobj(actions):
        raise ValueError(f"actions must be, per env, {_ACTION_RULE}; got complex values")
    try:
        commands = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"actions must be, per env, {_ACTION_RULE}; got {actions!r}") from None
    if commands.shape != (n, 3):
        raise ValueError(f"actions must be, per env, {_ACTION_RULE}; got shape {commands.shape}")
    return commands


def check_actions(actions, n: int) -> np.ndarray:
    """The actions of ``n`` envs as float64 ``(n, 3)``, checked as a step checks them, for a caller
    that steps several vector envs with rows of one batch (all or none of them must step).

    Raises
    ------
    ValueError
        If ``actions`` is not a real numeric array of shape ``(n, 3)`` with finite values.
    """
    commands = _commands(actions, n)
    if not np.isfinite(commands).all():
        raise ValueError(f"actions must be, per env, {_ACTION_RULE}; got non-finite values")
    return commands


def _expand_info(info: dict, indices: np.ndarray, n: int) -> dict:
    """An info of the envs ``indices`` as a batch info of ``n`` envs (the others masked out)."""
    expanded = {}
    for key, value in info.items():
        if key.startswith("_"):
            full = np.zeros(n, dtype=bool)
        else:
            full = np.zeros((n, *value.shape[1:]), dtype=value.dtype) if value.dtype != object else np.full(n, None)
        full[indices] = value
        expanded[key] = full
    return expanded


def _merge_reset_info(info: dict, reset_info: dict, resetting: np.ndarray) -> dict:
    """The step's info with the resetting envs' entries replaced by their reset info's."""
    for key, value in reset_info.items():
        if key.startswith("_"):
            continue
        mask = reset_info[f"_{key}"]
        if key in info:
            info[key][mask] = value[mask]
        else:
            info[key], info[f"_{key}"] = value, np.zeros_like(mask)
        info[f"_{key}"] = (info[f"_{key}"] & ~resetting) | mask
    for key in [key for key in info if not key.startswith("_") and key not in reset_info]:
        info[f"_{key}"] = info[f"_{key}"] & ~resetting
    return info


class StereoTrackingVectorEnv(StereoServoVectorEnv):
    __doc__ = StereoServoVectorEnv.__doc__
    single_env_class = StereoTrackingEnv


class StereoPositioningVectorEnv(StereoServoVectorEnv):
    __doc__ = StereoServoVectorEnv.__doc__
    single_env_class = StereoPositioningEnv
