"""The history of performed moves and their reliability (paper section 3.1, eqs. 12-14).

Every move is stored with what the reliability needs: its joint step ``dq_i``, its feature
change ``ds_i``, the features before it ``s_{i-1}`` (for the epipolar equations of FUNDMAT),
the mid point of its two joint positions and its Factor1, which depends on the move alone and
is therefore computed once, when the move is stored.

The reliability of move ``i`` at instant ``k`` (current joint position ``q_k``) is::

    reliability_ki = Factor1_i / Factor2_ki                              (12)
    Factor1_i      = 1 / (1 + | ||ds_i|| - F | / R)                      (13)
    Factor2_ki     = max(|| q_k - (q_i + q_{i-1}) / 2 ||, min_distance)  (14)

The extracted eq. 13 is garbled; the form above is the project's reading (paper.md 5.1).
``||.||`` is the Euclidean norm; in eq. 14 it mixes mm and deg as the paper does.
"""

from __future__ import annotations

import math

import numpy as np

from agents.batch import BatchState
from agents.estimators.base import MIN_JOINT_STEP, Move
from agents.linalg import all_true, any_true, einsum
from vs_gym.validation import check_number

#: Default R (px): the estimated feature error, about 1 px for five dots (paper section 3.1).
#: The paper's value, kept by ``benchmarks/tune_defaults.py`` on tuning seeds (``docs/tuning.md``).
DEFAULT_FEATURE_ERROR = 1.0
#: Default F (px): the most reliable feature increment ||ds|| (paper section 3.1). The paper's
#: value, kept by ``benchmarks/tune_defaults.py`` on tuning seeds (``docs/tuning.md``).
DEFAULT_RELIABLE_INCREMENT = 20.0
#: Default floor of Factor2 (joint-space distance, mm and deg mixed). Ten times the stage's
#: precision (0.001 mm / deg, paper section 1): closer than that, two positions cannot be told
#: apart, and without a floor a move whose mid point is the current position would get an
#: infinite reliability.
DEFAULT_MIN_DISTANCE = 0.01


class MoveHistory(BatchState):
    """All moves performed in an episode, with their reliability (eqs. 12-14), for a batch of envs.

    Each env of the batch has its own moves; a single env is a batch of one.

    Parameters
    ----------
    feature_error : float
        R of eq. 13 (px, > 0): the estimated feature error. Default 1.0.
    reliable_increment : float
        F of eq. 13 (px, > 0): the most reliable feature increment ``||ds||``. Default 20.
    min_distance : float
        Floor of Factor2 (mm/deg, > 0). Default :data:`DEFAULT_MIN_DISTANCE`.

    Attributes
    ----------
    sizes : ndarray, shape (N,) of int
        Moves stored per env.
    joint_steps : ndarray, shape (N, len, n)
        ``dq_i`` of every stored move, oldest first (mm, deg, deg); ``len`` is the largest
        size, and the rows past an env's size mean nothing.
    feature_steps : ndarray, shape (N, len, m)
        ``ds_i`` (px).
    features_before : ndarray, shape (N, len, m)
        ``s_{i-1}`` (px).
    midpoints : ndarray, shape (N, len, n)
        ``(q_i + q_{i-1}) / 2``.
    factor1 : ndarray, shape (N, len)
        Factor1 of each move (eq. 13).

    Notes
    -----
    Moves with ``||dq|| < MIN_JOINT_STEP`` are not stored: their eq. 2 rows are zero on the
    left and pure noise on the right. The arrays are views of buffers that grow by doubling,
    so storing a move costs no reallocation in the steady state. Indices of moves (of
    :meth:`last`, :meth:`most_reliable`) are per env, shape (k, K), -1 where an env has
    fewer than K moves.

    Examples
    --------
    >>> history = MoveHistory()
    >>> history.add(Move.between([0, 0, 0], [0.0, 0.0], [1, 0, 0], [20.0, 0.0]))
    array([ True])
    >>> history.reliability([1.0, 0.0, 0.0])  # Factor1 = 1, Factor2 = 0.5
    array([[2.]])
    """

    state = ("sizes",)
    #: The fields of a stored move, in the order of the columns of the one buffer that holds them.
    FIELDS = ("joint_steps", "feature_steps", "features_before", "midpoints", "factor1")

    def __init__(
        self,
        feature_error: float = DEFAULT_FEATURE_ERROR,
        reliable_increment: float = DEFAULT_RELIABLE_INCREMENT,
        min_distance: float = DEFAULT_MIN_DISTANCE,
    ):
        self.feature_error = check_number("feature_error", feature_error, 0.0, low_open=True, unit="px")
        self.reliable_increment = check_number("reliable_increment", reliable_increment, 0.0, low_open=True, unit="px")
        self.min_distance = check_number("min_distance", min_distance, 0.0, low_open=True, unit="mm/deg")
        self.resize(1)

    def resize(self, n_envs: int) -> None:
        """Forget every move and make room for ``n_envs`` envs."""
        super().resize(n_envs)
        self.sizes = np.zeros(self.n_envs, int)
        # One buffer (N, capacity, 2 n + 2 m + 1) holds every field of every move, so that
        # storing a move is one write; `_columns` maps a field to its columns.
        self._buffer = None
        self._columns: dict[str, slice] = {}
        # Per env, the moves the last selection over every move chose (N, count): a hint that
        # bounds the next one (`first_of_stable_sort`'s probe), never part of the state.
        self._last_choice = None

    def clear(self) -> None:
        """Forget every move of every env."""
        self.resize(self.n_envs)

    def snapshot(self) -> tuple:
        """The stored moves, for :meth:`restore` (an estimator's rollback): O(1), no copy.

        Exact because :meth:`add` only writes rows at or past an env's current size, and a
        growth copies into a new buffer, leaving the old one (held by the snapshot) untouched.
        """
        return self.sizes, self._buffer

    def restore(self, snapshot: tuple, envs=None) -> None:
        """Forget every move stored after :meth:`snapshot` was taken (by the envs ``envs`` only, if given)."""
        if envs is None:
            self.sizes, self._buffer = snapshot
        else:
            self.put("sizes", envs, snapshot[0][envs])

    def __len__(self) -> int:
        return int(self.sizes.max()) if self.sizes.size else 0

    def _view(self, name: str) -> np.ndarray:
        if self._buffer is None:
            return np.zeros((self.n_envs, 0) if name == "factor1" else (self.n_envs, 0, 0))
        view = self._buffer[:, : len(self), self._columns[name]]
        return view[..., 0] if name == "factor1" else view

    @property
    def joint_steps(self) -> np.ndarray:
        return self._view("joint_steps")

    @property
    def feature_steps(self) -> np.ndarray:
        return self._view("feature_steps")

    @property
    def features_before(self) -> np.ndarray:
        return self._view("features_before")

    @property
    def midpoints(self) -> np.ndarray:
        return self._view("midpoints")

    @property
    def factor1(self) -> np.ndarray:
        return self._view("factor1")

    def factor1_of(self, feature_steps) -> np.ndarray:
        """Factor1 (eq. 13) of moves with feature changes ``feature_steps`` (..., m) (px)."""
        size = np.sqrt(einsum("...i,...i->...", feature_steps, feature_steps))
        return 1.0 / (1.0 + np.abs(size - self.reliable_increment) / self.feature_error)

    def add(self, move: Move, envs=None) -> np.ndarray:
        """Store a move of each env ``envs`` (None: all); per env, whether it was stored.

        A move shorter than ``MIN_JOINT_STEP`` or not finite is not stored.
        """
        move = move.as_batch()
        joint_step, feature_step = move.joint_step, move.feature_step
        squared = einsum("ec,ec->e", joint_step, joint_step)
        # One reduction per move: NaN or inf anywhere makes the sum non-finite.
        stored = np.isfinite(squared + feature_step.sum(axis=1)) & (squared >= MIN_JOINT_STEP**2)
        if not any_true(stored):
            return stored
        fields = (
            joint_step,
            feature_step,
            move.features_before,
            0.5 * (move.joints_before + move.joints_after),
            self.factor1_of(feature_step)[:, None],
        )
        every = envs is None and all_true(stored)  # the common case: each env of the batch stores its move
        if every:
            targets, slots = None, self.sizes
        else:
            targets = np.arange(self.n_envs) if envs is None else envs
            if not all_true(stored):
                targets, fields = targets[stored], tuple(field[stored] for field in fields)
            slots = self.sizes[targets]
        if self._buffer is None:
            self._allocate(joint_step.shape[1], feature_step.shape[1], 64)
        elif slots.max() >= self._buffer.shape[1]:
            self._allocate(joint_step.shape[1], feature_step.shape[1], 2 * self._buffer.shape[1])
        if every and self.n_envs == 1:  # one env: its new row of the buffer, written field by field in place
            row = self._buffer[0, slots[0]]
            for columns, field in zip(self._column_slices, fields, strict=True):
                row[columns] = field[0]
            self.sizes = slots + 1  # a new array: a snapshot of the sizes stays exact
            return stored
        row = np.concatenate(fields, axis=1)
        if not every:
            self._buffer[targets, slots] = row
            sizes = self.sizes.copy()  # a new array: a snapshot of the sizes stays exact
            sizes[targets] += 1
            self.sizes = sizes
        else:
            self._buffer[np.arange(self.n_envs), slots] = row
            self.sizes = slots + 1
        return stored

    def _allocate(self, n: int, m: int, capacity: int) -> None:
        widths = dict(zip(self.FIELDS, (n, m, m, n, 1), strict=True))
        ends = np.cumsum(list(widths.values()))
        self._columns = {name: slice(end - width, end) for (name, width), end in zip(widths.items(), ends, strict=True)}
        self._column_slices = tuple(self._columns.values())  # in the order of FIELDS
        buffer = np.zeros((self.n_envs, capacity, int(ends[-1])))
        if self._buffer is not None:
            used = len(self)
            buffer[:, :used] = self._buffer[:, :used]
        self._buffer = buffer

    def gather(self, name: str | None, indices: np.ndarray, envs=None) -> np.ndarray:
        """The stored ``name`` ("joint_steps", ...) of the moves ``indices`` (k, K) of the envs ``envs``.

        ``name`` None gives every field (k, K, width), for :meth:`field`. Rows of missing moves
        (index -1) are zero.
        """
        rows = np.arange(self.n_envs)[:, None] if envs is None else envs[:, None]
        values = self._buffer[rows, np.maximum(indices, 0)]
        missing = indices < 0
        if any_true(missing):
            values = np.where(missing[..., None], 0.0, values)
        return values if name is None else self.field(values, name)

    def field(self, moves: np.ndarray, name: str) -> np.ndarray:
        """Field ``name`` of moves gathered with every field (:meth:`gather` with ``name=None``)."""
        values = moves[..., self._columns[name]]
        return values[..., 0] if name == "factor1" else values

    def factor2(self, joints, indices=None, envs=None, moves=None) -> np.ndarray:
        """Factor2 (eq. 14) of the moves ``indices`` (k, K; default all) at joint positions ``joints`` (k, n).

        ``moves``: those moves already gathered (every field), to save gathering them again.
        """
        joints = np.asarray(joints, dtype=float)
        if joints.ndim == 1:
            joints = joints[None]
        if moves is None:
            moves = self.gather(None, self._all(envs) if indices is None else indices, envs)
        difference = joints[:, None, :] - self.field(moves, "midpoints")
        distance = np.sqrt(einsum("eki,eki->ek", difference, difference))
        return np.maximum(distance, self.min_distance)

    def reliability(self, joints, indices=None, envs=None, moves=None) -> np.ndarray:
        """Reliability (eq. 12) of the moves ``indices`` (k, K; default all) at joint positions ``joints`` (k, n)."""
        if moves is None:
            moves = self.gather(None, self._all(envs) if indices is None else indices, envs)
        return self.field(moves, "factor1") / self.factor2(joints, envs=envs, moves=moves)

    def _all(self, envs) -> np.ndarray:
        """Indices (k, len) of every stored move of the envs ``envs``, -1 past an env's size."""
        sizes = self.rows("sizes", envs)
        columns = np.arange(len(self))
        return np.where(columns < sizes[:, None], columns, -1)

    def last(self, count: int, envs=None) -> np.ndarray:
        """Indices (k, count) of the ``count`` most recent moves of each env, oldest first (-1: none)."""
        sizes = self.rows("sizes", envs)
        indices = sizes[:, None] - count + np.arange(count)
        return np.where(indices >= 0, indices, -1)

    def most_reliable(self, count: int, joints, among_last: int | None = None, envs=None) -> np.ndarray:
        """Indices (k, K) of the ``count`` most reliable moves at ``joints`` (k, n), most reliable first.

        Parameters
        ----------
        count : int
            How many moves to select (``K``); -1 marks the missing ones of envs with fewer
            moves, so that every env's system has the same shape whatever the batch.
        joints : array_like, shape (k, n) or (n,)
            The current joint positions ``q_k``.
        among_last : int, optional
            Choose only among this many most recent moves (None: among all).
        envs : array_like of int, optional
            The envs (None: all).
        """
        sizes = self.rows("sizes", envs)
        # Every env with as many moves: the candidates are one block of columns for all of them.
        if among_last is None or (len(sizes) > 0 and np.count_nonzero(sizes != sizes[0]) == 0):
            return self._most_reliable_in_buffer(count, joints, among_last, sizes, envs)
        candidates = self.last(among_last, envs)
        if candidates.shape[1] < count:  # always `count` columns: the same system shape in any batch
            missing = np.full((len(candidates), count - candidates.shape[1]), -1)
            candidates = np.concatenate([candidates, missing], axis=1)
        reliability = np.where(candidates >= 0, self.reliability(joints, candidates, envs), -np.inf)
        chosen = np.argsort(-reliability, axis=1, kind="stable")[:, :count]
        return np.take_along_axis(candidates, chosen, axis=1)

    def _most_reliable_in_buffer(self, count: int, joints, among_last, sizes, envs) -> np.ndarray:
        """:meth:`most_reliable` with the reliabilities read from the buffer in place.

        The candidates are a block of consecutive columns of the buffer: every stored move
        (``among_last`` None, any batch), or the ``among_last`` most recent moves of envs that
        all have as many moves. So
        nothing is gathered: Factor1 and the mid points are views of the buffer (the same
        values, and the same arithmetic, as :meth:`reliability` of gathered moves), and a
        move's index is its column.
        """
        joints = np.asarray(joints, dtype=float)
        if joints.ndim == 1:
            joints = joints[None]
        if among_last is None:
            start, stop = 0, len(self)
        else:  # envs with as many moves each
            stop = int(sizes[0])
            start = max(stop - among_last, 0)
        if stop == start:
            return np.full((len(sizes), count), -1)
        stored = self._buffer[:, start:stop] if envs is None else self._buffer[envs, start:stop]
        difference = joints[:, None, :] - stored[..., self._columns["midpoints"]]
        distance = np.sqrt(einsum("eki,eki->ek", difference, difference))
        reliability = stored[..., self._columns["factor1"]][..., 0] / np.maximum(distance, self.min_distance)
        length = stop - start
        if length < count or not all_true(sizes == stop):
            # -inf past an env's size and in the padding up to `count`: never chosen before a move.
            padded = np.full((len(sizes), max(length, count)), -np.inf)
            padded[:, :length] = np.where(np.arange(length) < sizes[:, None], reliability, -np.inf)
            reliability = padded
        # The last choice over every move is the probe: the joints have moved little since.
        probe = None
        if among_last is None and self._last_choice is not None and self._last_choice.shape == (self.n_envs, count):
            probe = self._last_choice if envs is None else self._last_choice[envs]
        chosen = first_of_stable_sort(-reliability, count, probe)
        chosen = np.where(chosen < (sizes - start)[:, None], chosen + start, -1)
        if among_last is None and chosen.shape[1] == count:
            if self._last_choice is None or self._last_choice.shape != (self.n_envs, count):
                self._last_choice = np.zeros((self.n_envs, count), int)
            self._last_choice[slice(None) if envs is None else envs] = chosen
        return chosen


#: A probe of :func:`first_of_stable_sort` is used when it leaves at most this fraction of the keys.
PROBE_FRACTION = 0.25


def first_of_stable_sort(keys: np.ndarray, count: int, probe: np.ndarray | None = None) -> np.ndarray:
    """``np.argsort(keys, axis=1, kind="stable")[:, :count]`` without sorting every key.

    The ``count`` smallest keys of each row (ties in the order of their columns, as a stable
    sort takes them), in sorted order, found by a partition around the ``count``-th smallest
    key: linear in the number of keys, where the sort is not. Keys are finite or infinite,
    never NaN (a NaN row falls back to the sort).

    With a ``probe``, ``count`` columns per row expected among the smallest (the last
    selection of a slowly changing ranking), the largest of their keys bounds the selection:
    when at least ``count`` keys of a row lie at or below it, the selection is among those,
    and they alone are sorted. The result is the same whatever the probe (out-of-range
    columns are clipped; a probe whose bound leaves too few or too many keys is not used): it
    only makes the search faster when the probe is good.

    Parameters
    ----------
    keys : ndarray, shape (k, L)
    count : int
        How many columns to return, 1 <= count.
    probe : ndarray, shape (k, count) of int, optional
        Columns of each row whose keys are likely among the smallest.

    Returns
    -------
    ndarray, shape (k, min(count, L)) of int
    """
    rows, width = keys.shape
    # A NaN anywhere makes the sum NaN (so does +inf with -inf: the sort then, which is exact too).
    if width <= count or math.isnan(keys.sum()):
        return np.argsort(keys, axis=1, kind="stable")[:, :count]
    if probe is not None and width * PROBE_FRACTION > count:
        selected = _first_below_probe(keys, count, probe)
        if selected is not None:
            return selected
    if rows == 1:  # one env: flat indices, no row bookkeeping
        row = keys[0]
        threshold = np.partition(row, count - 1)[count - 1]
        candidates = np.flatnonzero(row <= threshold)
        if len(candidates) > count:  # ties at the threshold: the first columns, as a stable sort takes them
            values = row[candidates]
            below = values < threshold
            candidates = candidates[below | (np.cumsum(values == threshold) <= count - np.count_nonzero(below))]
        return candidates[np.argsort(row[candidates], kind="stable")][None]
    threshold = np.partition(keys, count - 1, axis=1)[:, count - 1 : count]
    wanted = keys <= threshold  # at least `count` per row: the threshold is a row's count-th smallest key
    if np.count_nonzero(wanted) != rows * count:  # ties at a threshold: the first columns, as a stable sort
        below = keys < threshold
        ties = keys == threshold
        wanted = below | (ties & (np.cumsum(ties, axis=1) <= count - np.count_nonzero(below, axis=1)[:, None]))
    columns = np.nonzero(wanted)[1].reshape(rows, count)  # row-major: each row's columns in order
    order = np.argsort(np.take_along_axis(keys, columns, axis=1), axis=1, kind="stable")
    return np.take_along_axis(columns, order, axis=1)


def _first_below_probe(keys: np.ndarray, count: int, probe: np.ndarray) -> np.ndarray | None:
    """:func:`first_of_stable_sort` among the keys at or below each row's largest probed key; None if
    that leaves a row fewer than ``count`` keys, or more than :data:`PROBE_FRACTION` of all keys remain.

    Exact: a row with ``count`` keys at or below the bound has its ``count``-th smallest key
    there too, so every key of the selection is among them; sorted by row, then key, with ties
    in the order of their columns (a stable sort of them in that order), each row's first
    ``count`` are those of the stable sort of the whole row.
    """
    rows, width = keys.shape
    flat = keys.ravel()
    offsets = np.arange(0, rows * width, width)[:, None]
    bound = np.maximum.reduce(flat[np.minimum(np.maximum(probe, 0), width - 1) + offsets], axis=1)
    positions = np.flatnonzero(keys <= bound[:, None])  # row-major: by row, then by column
    row_of = positions // width
    sizes = np.bincount(row_of, minlength=rows)
    if np.minimum.reduce(sizes) < count or len(positions) > keys.size * PROBE_FRACTION:
        return None
    order = np.lexsort((flat[positions], row_of))  # by row, then key; ties keep their order (stable)
    firsts = (np.cumsum(sizes) - sizes)[:, None] + np.arange(count)
    return positions[order[firsts]] - offsets
