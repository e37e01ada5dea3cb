"""The image-Jacobian estimators, one class each (plain numerics on numpy arrays)."""

from agents.estimators.base import JacobianEstimator, Move
from agents.estimators.oracle import OracleJacobian

__all__ = ["JacobianEstimator", "Move", "OracleJacobian"]
