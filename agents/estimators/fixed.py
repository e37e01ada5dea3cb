"""FIXED: the exploration's initial Jacobian, never updated (constant-interaction-matrix IBVS)."""

from __future__ import annotations

import numpy as np

from agents.estimators.base import JacobianEstimator, Move


class FixedJacobian(JacobianEstimator):
    """The initial estimate ``J_0 = dS dQ^-1`` of the exploratory moves, kept for the whole episode.

    The classical image-based visual servoing with a constant interaction matrix (Chaumette
    and Hutchinson, "Visual servo control, part I", 2006: the matrix estimated once at the
    goal), here estimated once at the start pose from the paper's initial exploration
    (paper.md section 1). It is the baseline that shows how much the task rewards estimating
    the Jacobian online at all: where the rig's Jacobian hardly varies over the workspace, FIXED
    tracks nearly as well as ORACLE.
    """

    def update(self, move: Move, envs=None) -> np.ndarray:
        """Learn nothing: the estimate stays the initial one."""
        return self.J

    update.rolls_back = True  # it changes nothing, so it needs no rollback (the base class then leaves it as is)
