"""Per-environment state of a batch: the one mechanism every estimator and stateful law shares.

An estimator or a law steps a batch of ``N`` environments as arrays; a single environment is a
batch of one. Its per-environment state is a few visible attributes (filterpy style) whose
leading axis is the environment, named in the class attribute ``state`` (``("J", "P")`` for
RLS). :class:`BatchState` sizes them, forgets the rows of environments that start an episode,
and reads or writes the rows of a subset of environments without ever writing into an array
in place (so that a snapshot of the attributes, which the estimators' rollback takes, stays
exact).
"""

from __future__ import annotations

import numpy as np


def as_rows(envs, n_envs: int) -> np.ndarray | None:
    """Environment indices ``(k,)`` from an index array or a boolean mask (None: all ``n_envs``)."""
    if envs is None:
        return None
    envs = np.asarray(envs)
    return np.flatnonzero(envs) if envs.dtype == bool else envs.astype(np.intp, copy=False)


def _blank(array: np.ndarray):
    """The value a forgotten row gets: NaN for floats, 0 for integers, False for flags."""
    if array.dtype.kind == "f":
        return np.nan
    return False if array.dtype == bool else 0


class BatchState:
    """Mixin: per-environment state arrays (leading axis ``n_envs``) named in :attr:`state`.

    Attributes
    ----------
    n_envs : int
        Number of environments of the batch (1 for a single environment).
    state : tuple of str
        Names of the per-environment attributes (arrays of leading axis ``n_envs``, or None
        before they are first set).
    nested : tuple of str
        Names of attributes that are themselves :class:`BatchState` objects (a law's
        reference predictor, an estimator's move history).
    """

    n_envs: int = 1
    state: tuple[str, ...] = ()
    nested: tuple[str, ...] = ()

    def resize(self, n_envs: int) -> None:
        """Forget everything and make room for ``n_envs`` environments."""
        self.n_envs = int(n_envs)
        for name in self.state:
            setattr(self, name, None)
        for name in self.nested:
            getattr(self, name).resize(n_envs)

    def forget(self, envs, names: tuple[str, ...] | None = None) -> None:
        """Forget what the environments ``envs`` (indices or boolean mask) learnt, as at an episode start.

        ``names`` limits it to those state attributes (the nested objects are then left alone).
        """
        rows = as_rows(envs, self.n_envs)
        if rows is not None and rows.size == 0:
            return
        for name in self.state if names is None else names:
            value = getattr(self, name)
            if isinstance(value, np.ndarray):
                value = value.copy()
                value[slice(None) if rows is None else rows] = _blank(value)
                setattr(self, name, value)
        for name in self.nested if names is None else ():
            getattr(self, name).forget(envs)

    def rows(self, name: str, envs: np.ndarray | None) -> np.ndarray:
        """The rows ``envs`` (None: all) of state attribute ``name``."""
        value = getattr(self, name)
        return value if envs is None else value[envs]

    def put(self, name: str, envs: np.ndarray | None, values, fill=np.nan) -> None:
        """Set the rows ``envs`` (None: all) of ``name`` to ``values`` (a new array; never in place).

        An attribute that is None (or of another row shape) is first allocated for ``n_envs``
        environments, filled with ``fill``.
        """
        values = np.asarray(values)
        if envs is None and len(values) == self.n_envs:
            setattr(self, name, values)
            return
        current = getattr(self, name)
        if current is None or current.shape[1:] != values.shape[1:]:
            updated = np.full((self.n_envs,) + values.shape[1:], fill, dtype=values.dtype)
        else:
            updated = current.copy()
        updated[slice(None) if envs is None else envs] = values
        setattr(self, name, updated)


def per_env_value(name: str, value, check, item_ndim: int = 0):
    """A setting given once for every env, or once per env (a leading env axis), each checked.

    Estimators take what differs from env to env of a batch (the noise measured at rest, the
    weakly calibrated ``F`` of each run's seed) this way: one value of rank ``item_ndim`` is
    shared by every env, an array of rank ``item_ndim + 1`` holds one per env (a single env is
    the batch of one).

    Parameters
    ----------
    name : str
        The setting's name, for messages.
    value : float or array_like
        One value, or one per env.
    check : callable
        ``check(name, item) -> item``: validates one env's value (ValueError otherwise).
    item_ndim : int
        Rank of one env's value (0 for a number, 2 for a matrix).

    Returns
    -------
    The checked shared value, or a read-only float array ``(N, ...)`` of the checked values.
    """
    if np.ndim(value) == item_ndim:
        return check(name, value)
    array = np.asarray(value, dtype=float)
    if array.ndim != item_ndim + 1 or len(array) == 0:
        raise ValueError(
            f"{name} must be one value of rank {item_ndim} or one per env (rank {item_ndim + 1}, a leading env "
            f"axis), got shape {array.shape}"
        )
    checked = np.array([check(f"{name}[{index}]", item) for index, item in enumerate(array)], dtype=float)
    checked.setflags(write=False)
    return checked


def check_env_count(name: str, value, n_envs: int, item_ndim: int = 0) -> None:
    """ValueError unless a per-env ``value`` (:func:`per_env_value`) has ``n_envs`` rows (a shared one fits all)."""
    if np.ndim(value) > item_ndim and len(value) != n_envs:
        raise ValueError(
            f"{name} holds values for {len(value)} env(s) but the estimator drives a batch of {n_envs}: build the "
            f"context of the batch from one seed per env (AgentContext.from_env(vector_env, seed=[...]))"
        )


def env_rows(value, envs, item_ndim: int = 0):
    """The rows ``envs`` (indices; None: all) of a per-env value, or a shared value as it is."""
    if np.ndim(value) <= item_ndim or envs is None:
        return value
    return value[envs]
