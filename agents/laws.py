"""Control laws: from a Jacobian, the features and the references to a joint step.

Both laws use the pseudo-inverse ``J^+ = (J^T J)^-1 J^T`` (paper section 2.3), computed by a
truncated SVD (:func:`agents.linalg.safe_solve`) so that an ill-conditioned estimate gives a
bounded step rather than a wild one.
"""

from __future__ import annotations

import numpy as np

from agents.linalg import safe_solve

#: The valid values of ``law``.
LAWS = ("predictive", "proportional")


class ControlLaw:
    """Interface: ``joint_step(J, features, desired, previous_desired) -> dq``."""

    name: str = ""

    def joint_step(self, jacobian, features, desired, previous_desired) -> np.ndarray | None:
        """Joint step ``(mm, deg, deg)`` towards the reference, or None if J is unusable."""
        raise NotImplementedError


class PredictiveLaw(ControlLaw):
    """The paper's eq. 11 as the project reads it:

    ``q_{k+1} = q_k + J_k^+ [(s*_k - s_k) + (s*_k - s*_{k-1})]``

    i.e. aim at the linear extrapolation ``2 s*_k - s*_{k-1}`` of the reference, since the
    reference will have moved on by the time the step is made. With a constant reference it
    is the proportional law with gain 1.
    """

    name = "predictive"

    def joint_step(self, jacobian, features, desired, previous_desired):
        return safe_solve(jacobian, (desired - features) + (desired - previous_desired))


class ProportionalLaw(ControlLaw):
    """``q_{k+1} = q_k + gain J_k^+ (s*_k - s_k)``: the classic law, no prediction.

    Parameters
    ----------
    gain : float
        In (0, 2); 1 moves onto the current reference in one step if J is exact. Default 1.
    """

    name = "proportional"

    def __init__(self, gain: float = 1.0):
        if not 0.0 < gain < 2.0:
            raise ValueError(f"gain must be in (0, 2), got {gain!r}")
        self.gain = float(gain)

    def joint_step(self, jacobian, features, desired, previous_desired):
        step = safe_solve(jacobian, desired - features)
        return None if step is None else self.gain * step


def make_law(law: str = "predictive", gain: float = 1.0) -> ControlLaw:
    """The control law named ``law`` (one of :data:`LAWS`); ``gain`` is the proportional gain."""
    if law == "predictive":
        return PredictiveLaw()
    if law == "proportional":
        return ProportionalLaw(gain)
    raise ValueError(f"law must be one of {LAWS}, got {law!r}")
