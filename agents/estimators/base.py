"""What every image-Jacobian estimator shares: the move it learns from and its interface."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Moves shorter than this (joint-space norm, mm and deg mixed) carry no information about J
#: (the stage's precision is 0.001 mm / deg): the move history and the recursive estimators
#: skip them rather than divide by about zero.
MIN_JOINT_STEP = 1e-3


def check_range(name: str, value, low: float, high: float, low_open: bool = False, high_open: bool = False) -> float:
    """``value`` as a float if it is a finite number in the interval, else ValueError.

    The interval is ``[low, high]``, open at an end when ``low_open`` / ``high_open``; the
    message names the argument and the allowed range.
    """
    interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if number and math.isfinite(value):
        above = value > low if low_open else value >= low
        below = value < high if high_open else value <= high
        if above and below:
            return float(value)
    raise ValueError(f"{name} must be a finite number in {interval}, got {value!r}")


def check_choice(name: str, value, choices) -> str:
    """``value`` if it is one of ``choices``, else ValueError listing them."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
    return value


@dataclass(frozen=True)
class Move:
    """One performed joint move and what the cameras saw of it.

    Attributes
    ----------
    joint_step : ndarray, shape (n,)
        ``dq_k = q_k - q_{k-1}`` from the encoders ``(mm, deg, deg)``.
    feature_step : ndarray, shape (m,)
        ``ds_k = s_k - s_{k-1}`` of the measured features (px).
    joints_before, joints_after : ndarray, shape (n,)
        ``q_{k-1}`` and ``q_k``.
    features_before, features_after : ndarray, shape (m,)
        ``s_{k-1}`` and ``s_k`` (px).
    """

    joint_step: np.ndarray
    feature_step: np.ndarray
    joints_before: np.ndarray
    joints_after: np.ndarray
    features_before: np.ndarray
    features_after: np.ndarray

    @classmethod
    def between(cls, joints_before, features_before, joints_after, features_after) -> Move:
        """The move from one observation ``(q, s)`` to the next."""
        joints_before, joints_after = np.asarray(joints_before, float), np.asarray(joints_after, float)
        features_before, features_after = np.asarray(features_before, float), np.asarray(features_after, float)
        return cls(
            joints_after - joints_before,
            features_after - features_before,
            joints_before,
            joints_after,
            features_before,
            features_after,
        )


class JacobianEstimator:
    """Interface of an online image-Jacobian estimator (filterpy style: state is visible).

    An estimator sees only what a real controller sees: encoder readings, measured features
    and, for FUNDMAT, the weakly calibrated fundamental matrix. Its current estimate is the
    attribute ``J`` (m x n; px/mm, px/deg).

    Lifecycle: :meth:`initialize` with the initial Jacobian of the exploratory moves (and those
    moves), then :meth:`update` after every further move. ``update`` assigns a new array to
    ``J`` rather than writing into the old one, so that :class:`agents.base.ServoAgent` can
    restore the last good estimate if an update ever produces a non-finite one.

    A new estimator is one subclass plus a line ``agents.register("NAME", MyEstimator)``.
    """

    #: Current estimate of the image Jacobian, shape (m, n), or None before initialisation.
    J: np.ndarray | None = None

    def initialize(self, jacobian: np.ndarray, moves: list[Move]) -> None:
        """Start from ``jacobian`` (m x n), estimated from the exploratory ``moves``."""
        self.J = np.array(jacobian, dtype=float)

    def update(self, move: Move) -> np.ndarray:
        """Learn from one more move and return the new estimate ``J``."""
        raise NotImplementedError

    def reset(self) -> None:
        """Forget everything, as at the start of an episode."""
        self.J = None
