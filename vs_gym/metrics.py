"""The paper's evaluation indices, and plain error statistics, from an episode's log.

The paper defines (section 4.3) three indices over a run of linked trajectories; its wording
leaves the normalisation partly open. The project computes, over the **tracking steps only**
(warm-up steps excluded), one per reference reached:

- **Index 0** (px): the sum over steps, cameras and dots of the Euclidean distance between the
  desired and the measured dot centroid, divided by the number of dots, of cameras and of
  trajectories. That is the summed centroid error per dot, camera and trajectory; with 30
  references per trajectory, about 30 times the mean centroid error.
- **Index 1**: the sum of the Euclidean lengths, in joint space ``(mm, deg, deg)`` mixed as the
  paper mixes them, of every joint move performed while tracking, divided by 1000 and by the
  number of trajectories.
- **Index 2**: the sum of the Euclidean distances in joint space between the desired and the
  current joint positions, divided by the number of reference points tracked ("weighted by
  number of points": the project reads *points* as the trajectory's reference points, which
  makes Index 2 the mean joint-space error per reference, the magnitude of the paper's values;
  dividing by the number of dots instead would make it grow with the run's length).

Measured features are used for Index 0, as a real rig only has those; joint positions are the
encoders', exact in the simulation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

#: Names of the three indices, in the paper's order.
INDEX_NAMES = ("index_0", "index_1", "index_2")


@dataclass
class EpisodeLog:
    """What the indices need from the tracking steps of one episode.

    Attributes
    ----------
    features, desired : ndarray, shape (T, m)
        Measured and desired features at each tracking step (px).
    joints, desired_joints : ndarray, shape (T, 3)
        Current and reference joint positions ``(mm, deg, deg)``.
    moves : ndarray, shape (T, 3)
        The joint move performed into each step ``(mm, deg, deg)``.
    n_trajectories : int
        Number of trajectories tracked.
    n_cameras : int
        Number of cameras (2).
    """

    features: np.ndarray
    desired: np.ndarray
    joints: np.ndarray
    desired_joints: np.ndarray
    moves: np.ndarray
    n_trajectories: int
    n_cameras: int = 2

    @property
    def n_points(self) -> int:
        """Number of dots per camera in the feature vectors."""
        return self.features.shape[1] // (2 * self.n_cameras)

    def dot_errors(self) -> np.ndarray:
        """Distance between desired and measured centroid per step, camera and dot, shape (T, 2 * n_points) (px)."""
        difference = (self.desired - self.features).reshape(len(self.features), -1, 2)
        return np.hypot(difference[..., 0], difference[..., 1])

    def joint_errors(self) -> np.ndarray:
        """Reference minus current joint positions per step, shape (T, 3) ``(mm, deg, deg)``."""
        return self.desired_joints - self.joints


class EpisodeRecorder:
    """Collects an :class:`EpisodeLog` from an environment's observations and infos.

    Call :meth:`record` with every ``(observation, info)`` the environment returns, from
    ``reset`` on; only steps whose ``info["phase"]`` is ``"tracking"`` are kept.
    """

    def __init__(self, n_trajectories: int, n_cameras: int = 2):
        self.n_trajectories = n_trajectories
        self.n_cameras = n_cameras
        self._rows: dict[str, list] = {key: [] for key in ("features", "desired", "joints", "desired_joints", "moves")}

    def record(self, observation: dict, info: dict) -> None:
        """Keep one step's values if it is a tracking step."""
        if info.get("phase") != "tracking":
            return
        self._rows["features"].append(np.asarray(observation["features"], dtype=float))
        self._rows["desired"].append(np.asarray(observation["desired"], dtype=float))
        self._rows["joints"].append(np.asarray(observation["joints"], dtype=float))
        self._rows["desired_joints"].append(np.asarray(info["desired_joints"], dtype=float))
        self._rows["moves"].append(np.asarray(info["move"], dtype=float))

    def log(self) -> EpisodeLog:
        """The log of the tracking steps recorded so far."""
        if not self._rows["features"]:
            raise ValueError("no tracking step was recorded: the episode ended before tracking started")
        arrays = {key: np.vstack(rows) for key, rows in self._rows.items()}
        return EpisodeLog(**arrays, n_trajectories=self.n_trajectories, n_cameras=self.n_cameras)


def index_0(log: EpisodeLog) -> float:
    """Paper's Index 0: summed centroid error per dot, camera and trajectory (px)."""
    return float(log.dot_errors().sum() / (log.n_points * log.n_cameras * log.n_trajectories))


def index_1(log: EpisodeLog) -> float:
    """Paper's Index 1: summed joint-space length of the moves / 1000 / trajectories."""
    return float(np.linalg.norm(log.moves, axis=1).sum() / 1000.0 / log.n_trajectories)


def index_2(log: EpisodeLog) -> float:
    """Paper's Index 2: mean joint-space distance to the reference per reference point."""
    return float(np.linalg.norm(log.joint_errors(), axis=1).sum() / len(log.joints))


def noise_free_index_0(rig, log: EpisodeLog) -> float:
    """Index 0 as a perfect detector would see it (px): beyond the paper, from ground truth.

    The same sum as :func:`index_0`, but between the noise-free features at the reference joint
    positions and at the encoders' positions (``rig.features_many``), so that neither the
    taught references' nor the current measurements' noise counts. With noise, the paper's
    Index 0 mixes the tracking error with about 0.9 px per reference of pure measurement noise
    (two noisy centroids of 0.5 px); this one is the tracking error alone. It reads the
    simulator's ground truth, so only the experiment layer computes it.

    Parameters
    ----------
    rig : vs_gym.rig.StereoRig
        The rig of the episode (``env.unwrapped.rig``).
    log : EpisodeLog
        The episode's tracking steps.
    """
    truth = replace(log, features=rig.features_many(log.joints), desired=rig.features_many(log.desired_joints))
    return index_0(truth)


def summarize(log: EpisodeLog) -> dict[str, float]:
    """The three indices plus plain statistics of one episode.

    Returns
    -------
    dict
        ``index_0``, ``index_1``, ``index_2``; ``rms_feature_error_px`` and
        ``max_feature_error_px`` over every dot and step; ``rms_joint_error_mm``,
        ``rms_joint_error_tilt_deg``, ``rms_joint_error_roll_deg`` per joint;
        ``tracking_steps``.
    """
    dot_errors = log.dot_errors()
    joint_rms = np.sqrt(np.mean(log.joint_errors() ** 2, axis=0))
    return {
        "index_0": index_0(log),
        "index_1": index_1(log),
        "index_2": index_2(log),
        "rms_feature_error_px": float(np.sqrt(np.mean(dot_errors**2))),
        "max_feature_error_px": float(dot_errors.max()),
        "rms_joint_error_mm": float(joint_rms[0]),
        "rms_joint_error_tilt_deg": float(joint_rms[1]),
        "rms_joint_error_roll_deg": float(joint_rms[2]),
        "tracking_steps": int(len(log.joints)),
    }
