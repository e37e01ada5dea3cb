"""Tasks: where the references are, and when an episode ends.

A task plans an episode's references in joint space (:meth:`Task.plan`; the env teaches them by
showing) and says, at every step, whether the episode ends and which task entries go in
``info`` (:meth:`Task.status` for one env, :meth:`Task.status_many` for a batch; a test checks
that the two agree). Two tasks, one per environment id:

- ``"tracking"`` (:class:`TrackingTask`, ``vs_gym/StereoTracking-v0``): the paper's linked twisted
  quadratic trajectories;
- ``"positioning"`` (:class:`PositioningTask`, ``vs_gym/StereoPositioning-v0``): one taught goal.

Tasks are registered by name (:func:`register_task`, :func:`make_task`, :func:`available_tasks`);
each class validates its own options, so a new task is one class.
"""

from __future__ import annotations

import inspect

import numpy as np

from vs_gym.rig import StereoRig
from vs_gym.trajectory import LinkedTrajectories, link_trajectories
from vs_gym.validation import check_choice, check_integer, check_number, parse_spec, register_class

__all__ = ["PositioningTask", "Task", "TrackingTask", "available_tasks", "make_task", "register_task"]


class Task:
    """Interface of a task.

    A subclass sets :attr:`name`, validates its constructor options, and implements
    :meth:`plan`, :meth:`status` and :meth:`status_many`; :attr:`n_references` and
    :attr:`measurements_per_chunk` say how large its episodes are.
    """

    #: The registry name.
    name: str = ""
    #: The ``info`` entries the task adds at every step (the vector env's info keys).
    info_keys: tuple = ()

    @property
    def n_references(self) -> int:
        """References per episode (rows of :meth:`plan`'s reference joints)."""
        raise NotImplementedError

    @property
    def measurements_per_chunk(self) -> int:
        """How many measurements' noise to draw at once (at most the sensor's ``chunk_size``)."""
        return 128

    def plan(self, rig: StereoRig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The start pose (3,) and the reference joint positions, one row per reference ``(mm, deg, deg)``."""
        raise NotImplementedError

    def status(self, step_index: int, feature_error: float, info: dict) -> bool:
        """Whether the episode ends at step ``step_index`` (0: the reset); adds the task's entries to ``info``."""
        raise NotImplementedError

    def status_many(self, step_index: np.ndarray, feature_error: np.ndarray) -> tuple[np.ndarray, dict]:
        """:meth:`status` of a batch: ``terminated`` (N,) bool and the task's entries as arrays (N,)."""
        raise NotImplementedError

    def status_in_step(self, step_index: int, feature_error: np.ndarray) -> tuple[np.ndarray, dict]:
        """:meth:`status_many` of a batch whose envs are all at step ``step_index`` (the vector env's usual case).

        A task whose status does not depend on the feature error may compute it once and
        broadcast it (:class:`TrackingTask` does); this default calls :meth:`status_many`.
        """
        return self.status_many(np.full(len(feature_error), step_index), feature_error)


def _filled(n: int, value, dtype) -> np.ndarray:
    """``np.full(n, value, dtype)``: an empty array's ``fill`` (np.full's Python layer costs several times more)."""
    array = np.empty(n, dtype=dtype)
    array.fill(value)
    return array


#: The tracking task's phases as an object array, indexed by "tracking?" (a gather is cheaper than np.where).
_TRACKING_PHASES = np.array(["warmup", "tracking"], dtype=object)


class TrackingTask(Task):
    """The paper's task: linked twisted quadratic trajectories taught by showing.

    The stage starts at the first reference; the reference holds there for ``warmup_steps``
    steps, then moves through ``n_trajectories`` trajectories of ``points_per_trajectory``
    references each, one per step (:func:`vs_gym.trajectory.link_trajectories`). The episode
    ends after the last reference.

    Parameters
    ----------
    n_trajectories : int
        Linked trajectories, >= 1. Default 50 (the paper's).
    points_per_trajectory : int
        References per trajectory, >= 2. Default 30.
    warmup_steps : int
        Steps the first reference holds, >= 0. Default 3.
    bow : float
        Bow amplitude, fraction of each joint's range in [0, 0.5]. Default 0.15.

    Attributes
    ----------
    trajectories : LinkedTrajectories or None
        The trajectories of the last planned episode.
    """

    name = "tracking"
    info_keys = ("phase", "trajectory", "reference")

    def __init__(self, n_trajectories: int = 50, points_per_trajectory: int = 30, warmup_steps: int = 3, bow=0.15):
        self.n_trajectories = check_integer("n_trajectories", n_trajectories, low=1)
        self.points_per_trajectory = check_integer("points_per_trajectory", points_per_trajectory, low=2)
        self.warmup_steps = check_integer("warmup_steps", warmup_steps, low=0)
        self.bow = check_number("bow", bow, 0, 0.5, unit="fraction of the joint range")
        self.trajectories: LinkedTrajectories | None = None
        self._episode_length = self.warmup_steps + self.n_trajectories * self.points_per_trajectory

    @property
    def episode_length(self) -> int:
        """Steps of an episode: warm-up plus every reference."""
        return self._episode_length

    @property
    def n_references(self) -> int:
        return self.episode_length + 1

    @property
    def measurements_per_chunk(self) -> int:
        # The whole episode's noise at reset (the start, then one measurement per step).
        return self.episode_length + 1

    def plan(self, rig, rng):
        self.trajectories = link_trajectories(rig, rng, self.n_trajectories, self.points_per_trajectory, bow=self.bow)
        positions = self.trajectories.joint_positions
        holds = np.repeat(positions[:1], self.warmup_steps, axis=0)
        return positions[0], np.vstack([holds, positions])

    def status(self, step_index, feature_error, info):
        tracking_step = step_index - self.warmup_steps
        if tracking_step <= 0:
            info["phase"], info["trajectory"], info["reference"] = "warmup", -1, -1
            return False
        trajectory, reference = divmod(tracking_step - 1, self.points_per_trajectory)
        info["phase"], info["trajectory"], info["reference"] = "tracking", trajectory, reference + 1
        return step_index >= self._episode_length

    def status_many(self, step_index, feature_error):
        tracking_step = step_index - self.warmup_steps
        tracking = tracking_step > 0
        trajectory, reference = np.divmod(tracking_step - 1, self.points_per_trajectory)
        reference += 1
        if not tracking.all():
            warmup = ~tracking
            trajectory[warmup] = reference[warmup] = -1
        # The phase by a gather on "tracking?" (cheaper than np.where on object arrays).
        entries = {
            "phase": _TRACKING_PHASES.take(tracking.view(np.uint8)),
            "trajectory": trajectory,
            "reference": reference,
        }
        return step_index >= self._episode_length, entries

    def status_in_step(self, step_index, feature_error):
        # The status depends on the step only: one env's, broadcast (a test checks it against status_many).
        info: dict = {}
        terminated = self.status(step_index, 0.0, info)
        n = len(feature_error)
        entries = {
            "phase": _filled(n, info["phase"], object),
            "trajectory": _filled(n, info["trajectory"], int),
            "reference": _filled(n, info["reference"], int),
        }
        return _filled(n, terminated, bool), entries


class PositioningTask(Task):
    """Static positioning: bring the dots to the features taught at one goal pose.

    Start and goal are drawn independently and uniformly inside the joint ranges (10% from
    their ends), each with every dot visible. The episode ends with success when the mean
    centroid error is below ``tolerance``.

    Parameters
    ----------
    tolerance : float
        Success threshold on the mean centroid error (px), > 0. Default 1.
    """

    name = "positioning"
    info_keys = ("phase", "is_success")

    def __init__(self, tolerance: float = 1.0):
        self.tolerance = check_number("tolerance", tolerance, low=0, low_open=True, unit="px")

    @property
    def n_references(self) -> int:
        return 1

    def plan(self, rig, rng):
        start, goal = (self._visible_pose(rig, rng) for _ in range(2))
        return start, goal[None, :]

    @staticmethod
    def _visible_pose(rig, rng) -> np.ndarray:
        for _ in range(100):
            q = rig.stage.sample_positions(rng, 1)[0]
            if rig.poses_visible(q)[0]:
                return q
        raise RuntimeError("could not draw a joint position with every dot visible in both cameras")

    def status(self, step_index, feature_error, info):
        success = feature_error < self.tolerance
        info["phase"], info["is_success"] = "positioning", success
        return success

    def status_many(self, step_index, feature_error):
        success = feature_error < self.tolerance
        return success, {"phase": np.full(len(success), "positioning", dtype=object), "is_success": success}


_TASKS: dict[str, type] = {}


def register_task(name: str, cls: type, replace: bool = False) -> None:
    """Register a :class:`Task` subclass under ``name`` for :func:`make_task`.

    Raises
    ------
    ValueError
        If ``name`` is not an identifier, ``cls`` is not a Task subclass, or the name is taken
        (and ``replace`` is False).
    """
    register_class(_TASKS, name, cls, Task, "task", replace)


def available_tasks() -> list[str]:
    """The registered task names, sorted."""
    return sorted(_TASKS)


def make_task(spec, name: str = "task", **options) -> Task:
    """The task of a spec: a :class:`Task` (returned as is), or ``"NAME"`` / ``"NAME(key=value, ...)"``.

    ``options`` are added to the spec's options. Raises ``ValueError`` for an unknown name
    (listing the valid ones) or option (listing the task's), and the class's own errors.

    Examples
    --------
    >>> make_task("tracking(n_trajectories=2)").episode_length
    63
    """
    if isinstance(spec, Task):
        if options:
            raise ValueError(f"{name}: options {sorted(options)} cannot be added to a built task")
        return spec
    task_name, spec_options = parse_spec(spec, name)
    check_choice(name, task_name, available_tasks())
    cls = _TASKS[task_name]
    options = {**spec_options, **options}
    accepted = list(inspect.signature(cls).parameters)
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ValueError(
            f"{name}: {task_name} has no option {', '.join(unknown)}; its options are {', '.join(accepted)}"
        )
    return cls(**options)


register_task(TrackingTask.name, TrackingTask)
register_task(PositioningTask.name, PositioningTask)
