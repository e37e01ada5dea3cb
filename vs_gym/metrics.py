"""The paper's evaluation indices, and plain error statistics, from an episode's log.

The paper defines (section 4.3) three indices over a run of linked trajectories; its wording
leaves the normalisation partly open. The project computes, over the **tracking steps only**
(warm-up steps excluded), one per reference reached:

- **Index 0** (px): the sum over steps, cameras and dots of the Euclidean distance between the
  desired and the measured dot centroid, divided by the number of dots, of cameras and of
  trajectories. That is the summed centroid error per dot, camera and trajectory; with 30
  references per trajectory, about 30 times the mean centroid error.
- **Index 1**: the sum of the Euclidean lengths, in joint space ``(mm, deg, deg)`` mixed as the
  paper mixes them, of every joint move performed while tracking, divided by 1000. The paper's
  text can be read as also dividing by the number of trajectories; v0.1 did, and its values
  came out about 60 times below the paper's (0.055 against 3.35 for FUNDMAT). Not dividing
  gives 0.055 x 50 = 2.75 for the paper's 50 trajectories, within 20% of the paper's 3.35,
  which a difference of units (mm and deg against the MM3000's own) could not do so evenly
  across every algorithm and column. The project takes the reading the numbers support: the
  sum over the whole run of 50 trajectories, divided by 1000 only. It therefore grows with the
  number of trajectories, as the paper's does.
- **Index 2**: the sum of the Euclidean distances in joint space between the desired and the
  current joint positions, divided by the number of reference points tracked ("weighted by
  number of points": the project reads *points* as the trajectory's reference points, which
  makes Index 2 the mean joint-space error per reference, the magnitude of the paper's values;
  dividing by the number of dots instead would make it grow with the run's length).

Which features Index 0 uses (paper.md section 6, "Reading (where the noise goes)"). The paper's
Index 0 "covers visual features calculated with an estimated error of 0.2 pixels, therefore
considered without noise", and its FUNDMAT Index 0 moves only from 17.6 to 17.7 when 0.5 px of
Gaussian noise is added, which an index computed on the noisy features could not do (0.5 px
per coordinate adds at least about 0.6 px per reference). So the project computes Index 0 on
the features as the rig measured them **before the added noise**: the current measurement
``info["features_detected"]`` against the reference's taught features
``info["desired_detected"]``, both carrying the detection error only. That holds under both
teaching protocols of the env (``teach_noise``). The v0.1 definition, on the features the
controller sees (the observation's ``features`` and ``desired``, added noise included), is kept
as :func:`index_0_measured`; :func:`noise_free_index_0` (beyond the paper) removes the
detection error too. Joint positions are the encoders', exact in the simulation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Names of the three indices, in the paper's order.
INDEX_NAMES = ("index_0", "index_1", "index_2")


@dataclass
class EpisodeLog:
    """What the indices need from the tracking steps of one episode.

    Attributes
    ----------
    features, desired : ndarray, shape (T, m)
        Measured and desired features at each tracking step, as the observation shows them
        (added noise included) (px).
    joints, desired_joints : ndarray, shape (T, 3)
        Current and reference joint positions ``(mm, deg, deg)``.
    moves : ndarray, shape (T, 3)
        The joint move performed into each step ``(mm, deg, deg)``.
    n_trajectories : int
        Number of trajectories tracked.
    n_cameras : int
        Number of cameras (2).
    features_detected, desired_detected : ndarray, shape (T, m), optional
        The same before the added noise (``info["features_detected"]`` and
        ``info["desired_detected"]``, px): what Index 0 uses. None: the same as ``features``
        and ``desired`` (a log of an env without added noise, or of v0.1).
    """

    features: np.ndarray
    desired: np.ndarray
    joints: np.ndarray
    desired_joints: np.ndarray
    moves: np.ndarray
    n_trajectories: int
    n_cameras: int = 2
    features_detected: np.ndarray | None = None
    desired_detected: np.ndarray | None = None

    @property
    def n_points(self) -> int:
        """Number of dots per camera in the feature vectors."""
        return self.features.shape[1] // (2 * self.n_cameras)

    def dot_errors(self, measured: bool = False) -> np.ndarray:
        """Distance between desired and current centroid per step, camera and dot, shape (T, 2 * n_points) (px).

        Before the added noise (``features_detected`` vs ``desired_detected``, Index 0's
        reading) unless ``measured``, on the observation's ``features`` and ``desired``.
        """
        if measured or self.features_detected is None:
            features, desired = self.features, self.desired
        else:
            features, desired = self.features_detected, self.desired_detected
        return _dot_distances(desired - features)

    def joint_errors(self) -> np.ndarray:
        """Reference minus current joint positions per step, shape (T, 3) ``(mm, deg, deg)``."""
        return self.desired_joints - self.joints


def _dot_distances(difference: np.ndarray) -> np.ndarray:
    """Per-dot Euclidean lengths of feature differences (T, m) -> (T, m / 2)."""
    difference = difference.reshape(len(difference), -1, 2)
    return np.hypot(difference[..., 0], difference[..., 1])


#: Rows an :class:`EpisodeRecorder` keeps: (log field, where it comes from, key there).
_RECORDED = (
    ("features", "observation", "features"),
    ("desired", "observation", "desired"),
    ("joints", "observation", "joints"),
    ("desired_joints", "info", "desired_joints"),
    ("moves", "info", "move"),
)


class EpisodeRecorder:
    """Collects an :class:`EpisodeLog` from an environment's observations and infos.

    Call :meth:`record` with every ``(observation, info)`` the environment returns, from
    ``reset`` on; only steps whose ``info["phase"]`` is ``"tracking"`` are kept. The pre-noise
    features of Index 0 are read from ``info["features_detected"]`` and
    ``info["desired_detected"]``; where an info lacks them, the observation's features stand in.

    A vector env (``gym.make_vec``) returns batched observations and Gymnasium's dict-of-arrays
    infos (each key with its ``"_key"`` mask); give the env's position with ``env_index`` and
    use one recorder per env. After an episode ends, a vector env's next step is the reset of
    the next one: start a new recorder there (its tracking steps would be appended otherwise).
    """

    def __init__(self, n_trajectories: int, n_cameras: int = 2):
        self.n_trajectories = n_trajectories
        self.n_cameras = n_cameras
        self._rows: dict[str, list] = {field: [] for field, *_ in _RECORDED}
        self._rows["features_detected"], self._rows["desired_detected"] = [], []

    def record(self, observation: dict, info: dict, env_index: int | None = None) -> None:
        """Keep one step's values if it is a tracking step.

        Parameters
        ----------
        observation, info : dict
            What the env's ``reset`` or ``step`` returned.
        env_index : int, optional
            For a vector env's batched ``observation`` and ``info``: which env's values to keep.
        """
        if env_index is not None:
            observation, info = _select(observation, env_index), _select(info, env_index)
        if info.get("phase") != "tracking":
            return
        sources = {"observation": observation, "info": info}
        for field, source, key in _RECORDED:
            self._rows[field].append(np.asarray(sources[source][key], dtype=float))
        for field, fallback in (("features_detected", "features"), ("desired_detected", "desired")):
            value = info.get(field)
            self._rows[field].append(np.asarray(observation[fallback] if value is None else value, dtype=float))

    def log(self) -> EpisodeLog:
        """The log of the tracking steps recorded so far."""
        if not self._rows["features"]:
            raise ValueError("no tracking step was recorded: the episode ended before tracking started")
        arrays = {key: np.vstack(rows) for key, rows in self._rows.items()}
        return EpisodeLog(**arrays, n_trajectories=self.n_trajectories, n_cameras=self.n_cameras)


class StepRows:
    """Per-step arrays of a batch of envs, one row per step, preallocated and grown by doubling.

    A step's values go into row ``add_row()`` of each named array (:meth:`put`), allocated at
    its first value with that value's shape; a row never put holds zeros (False). Writing a
    step is one copy per array instead of a new array per step and a concatenation at the end.

    Parameters
    ----------
    capacity : int
        Rows allocated at first (an episode's length: no growth).
    """

    def __init__(self, capacity: int = 256):
        self.length = 0
        self._capacity = max(1, int(capacity))
        self._arrays: dict[str, np.ndarray] = {}

    def add_row(self) -> int:
        """The index of a new row (a step), the arrays grown if they are full."""
        if self.length == self._capacity:
            self._capacity *= 2
            for name, array in self._arrays.items():
                grown = np.zeros((self._capacity, *array.shape[1:]), array.dtype)
                grown[: self.length] = array[: self.length]
                self._arrays[name] = grown
        self.length += 1
        return self.length - 1

    def put(self, name: str, row: int, value, dtype=float) -> None:
        """Set row ``row`` of array ``name`` to ``value`` (the array is allocated as ``dtype`` at its first value)."""
        try:
            self._arrays[name][row] = value
        except KeyError:
            array = self._arrays[name] = np.zeros((self._capacity, *np.shape(value)), dtype)
            array[row] = value

    def get(self, name: str) -> np.ndarray | None:
        """The rows of array ``name`` so far, ``(length, ...)`` (a view), or None if nothing was put in it."""
        array = self._arrays.get(name)
        return None if array is None else array[: self.length]


class BatchEpisodeRecorder:
    """The :class:`EpisodeRecorder` of every env of a vector env at once: one call per step.

    ``record(observation, info, envs)`` keeps the tracking steps of the envs of the boolean
    mask ``envs`` (None: all) from a batched observation and Gymnasium's dict-of-arrays info;
    ``log(index)`` is exactly the log an :class:`EpisodeRecorder` fed ``record(observation,
    info, env_index=index)`` at the same steps would give (the same rows, values and order; a
    test checks it). A step is one copy of each batched array into preallocated rows
    (:class:`StepRows`), every env's row at once with a mask of the envs kept; the rows are
    split env by env only when a log is asked for.

    Parameters
    ----------
    n_envs : int
        Envs of the vector env.
    n_trajectories : int
        Trajectories of an episode (the logs' ``n_trajectories``).
    n_cameras : int
        Cameras of the rig.
    capacity : int
        Steps allocated at first (an episode's length avoids any growth).
    """

    def __init__(self, n_envs: int, n_trajectories: int, n_cameras: int = 2, capacity: int = 256):
        self.n_envs = n_envs
        self.n_trajectories = n_trajectories
        self.n_cameras = n_cameras
        self._rows = StepRows(capacity)  # per recorded step: "kept" (the envs kept) and every log field

    def record(self, observation: dict, info: dict, envs=None) -> None:
        """Keep one step's values of the envs ``envs`` (boolean mask, None: all) that are tracking."""
        phase = info.get("phase")
        if phase is None:
            return
        keep = np.asarray(phase) == "tracking"
        has_phase = info.get("_phase")
        if has_phase is not None:
            keep &= np.asarray(has_phase, dtype=bool)
        if envs is not None:
            keep &= np.asarray(envs, dtype=bool)
        # A step without an env kept (warm-up) is a row of its own all the same: one check less per step.
        rows = self._rows
        row = rows.add_row()
        rows.put("kept", row, keep, bool)
        sources = {"observation": observation, "info": info}
        for field, source, key in _RECORDED:
            rows.put(field, row, sources[source][key])
        for field, fallback in (("features_detected", "features"), ("desired_detected", "desired")):
            value = info.get(field)
            if value is None:
                rows.put(field, row, observation[fallback])
                continue
            rows.put(field, row, value)
            present = info.get(f"_{field}")
            if present is not None and not np.asarray(present).all():
                # An env without the entry uses the observation's, as EpisodeRecorder does.
                absent = ~np.asarray(present, dtype=bool)
                rows.get(field)[row, absent] = np.asarray(observation[fallback], dtype=float)[absent]

    def log(self, index: int) -> EpisodeLog:
        """The log of env ``index``'s tracking steps recorded so far (ValueError if it has none)."""
        kept = self._rows.get("kept")
        mine = None if kept is None else kept[:, index]
        if mine is None or not mine.any():
            raise ValueError("no tracking step was recorded: the episode ended before tracking started")
        fields = [field for field, *_ in _RECORDED] + ["features_detected", "desired_detected"]
        return EpisodeLog(
            **{field: self._rows.get(field)[mine, index] for field in fields},
            n_trajectories=self.n_trajectories,
            n_cameras=self.n_cameras,
        )


def _select(batch: dict, index: int) -> dict:
    """One env's entries of a vector env's observation or info (Gymnasium's dict of arrays).

    Keys whose ``"_key"`` mask is False for that env are left out; the masks themselves too.
    """
    selected = {}
    for key, value in batch.items():
        if key.startswith("_"):
            continue
        mask = batch.get(f"_{key}")
        if mask is not None and not mask[index]:
            continue
        selected[key] = _select(value, index) if isinstance(value, dict) else value[index]
    return selected


def _normalised_index_0(dot_errors: np.ndarray, log: EpisodeLog) -> float:
    return float(dot_errors.sum() / (log.n_points * log.n_cameras * log.n_trajectories))


def index_0(log: EpisodeLog) -> float:
    """Paper's Index 0: summed centroid error per dot, camera and trajectory (px), before the added noise.

    On ``features_detected`` against ``desired_detected`` (the module docstring says why).
    """
    return _normalised_index_0(log.dot_errors(), log)


def index_0_measured(log: EpisodeLog) -> float:
    """Index 0 on the features the controller sees (added noise included): the v0.1 definition (px)."""
    return _normalised_index_0(log.dot_errors(measured=True), log)


def index_1(log: EpisodeLog) -> float:
    """Paper's Index 1: summed joint-space length of the moves / 1000 (the reading of the module docstring)."""
    return float(np.linalg.norm(log.moves, axis=1).sum() / 1000.0)


def index_2(log: EpisodeLog) -> float:
    """Paper's Index 2: mean joint-space distance to the reference per reference point."""
    return float(np.linalg.norm(log.joint_errors(), axis=1).sum() / len(log.joints))


def noise_free_index_0(rig, log: EpisodeLog) -> float:
    """Index 0 as a perfect detector would see it (px): beyond the paper, from ground truth.

    The same sum as :func:`index_0`, but between the noise-free features at the reference joint
    positions and at the encoders' positions (``rig.features_many``), so that neither the
    detection error nor the added noise counts: the tracking error alone. It reads the
    simulator's ground truth, so only the experiment layer computes it.

    Parameters
    ----------
    rig : vs_gym.rig.StereoRig
        The rig of the episode (``env.unwrapped.rig``).
    log : EpisodeLog
        The episode's tracking steps.
    """
    truth = _dot_distances(rig.features_many(log.desired_joints) - rig.features_many(log.joints))
    return _normalised_index_0(truth, log)


def summarize(log: EpisodeLog, rig=None) -> dict[str, float]:
    """The three indices, Index 0's variants and plain statistics of one episode.

    Parameters
    ----------
    log : EpisodeLog
        The episode's tracking steps.
    rig : vs_gym.rig.StereoRig, optional
        The episode's rig (``env.unwrapped.rig``): adds ``index_0_noise_free``
        (:func:`noise_free_index_0`, ground truth, so the experiment layer's only).

    Returns
    -------
    dict
        ``index_0`` (before the added noise), ``index_0_measured`` (v0.1's, on the observed
        features), ``index_1``, ``index_2``; ``rms_feature_error_px`` and
        ``max_feature_error_px`` over every dot and step (before the added noise, as Index 0);
        ``rms_joint_error_mm``, ``rms_joint_error_tilt_deg``, ``rms_joint_error_roll_deg`` per
        joint; ``tracking_steps``; and ``index_0_noise_free`` if ``rig`` is given.
    """
    dot_errors = log.dot_errors()
    joint_rms = np.sqrt(np.mean(log.joint_errors() ** 2, axis=0))
    summary = {
        "index_0": _normalised_index_0(dot_errors, log),  # index_0(log), its dot errors computed once
        "index_0_measured": index_0_measured(log),
        "index_1": index_1(log),
        "index_2": index_2(log),
        "rms_feature_error_px": float(np.sqrt(np.mean(dot_errors**2))),
        "max_feature_error_px": float(dot_errors.max()),
        "rms_joint_error_mm": float(joint_rms[0]),
        "rms_joint_error_tilt_deg": float(joint_rms[1]),
        "rms_joint_error_roll_deg": float(joint_rms[2]),
        "tracking_steps": int(len(log.joints)),
    }
    if rig is not None:
        summary["index_0_noise_free"] = noise_free_index_0(rig, log)
    return summary
