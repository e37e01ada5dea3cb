"""ORACLE: the true image Jacobian from the simulator, the upper bound of every estimator."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from agents.estimators.base import JacobianEstimator, Move


class OracleJacobian(JacobianEstimator):
    """PRIVILEGED: reads the simulator's true Jacobian instead of estimating it.

    No real controller can do this; ORACLE exists to show how well any estimator could do
    with a perfect Jacobian under the same control law, trajectories and noise. It is the only
    agent that sees ground truth, through the documented channel
    ``env.unwrapped.true_jacobian`` (the Jacobian of the noise-free features at the current
    pose), passed in as ``jacobian_source``.

    Parameters
    ----------
    jacobian_source : callable
        Returns the true Jacobian (m x n) at the current pose.
    """

    def __init__(self, jacobian_source: Callable[[], np.ndarray]):
        if not callable(jacobian_source):
            raise ValueError(
                "jacobian_source must be a callable returning the true Jacobian, such as env.unwrapped.true_jacobian"
            )
        self.jacobian_source = jacobian_source
        self.J = None

    def initialize(self, jacobian, moves):
        """Ignore the exploratory estimate: the true Jacobian is at hand."""
        self.J = np.asarray(self.jacobian_source(), dtype=float)

    def update(self, move: Move):
        """The true Jacobian at the pose the move ended at."""
        self.J = np.asarray(self.jacobian_source(), dtype=float)
        return self.J
