"""KALMAN: the image Jacobian as the state of a random-walk Kalman filter (paper eqs. 6-10)."""

from __future__ import annotations

import numpy as np

from agents.estimators.base import MIN_JOINT_STEP, JacobianEstimator, Move
from vs_gym.validation import check_number

#: Default feature noise sigma (px): the paper's bound on the centroid detection error.
DEFAULT_FEATURE_NOISE_STD = 0.2
#: Default process noise: variance added to each Jacobian entry per move ((px/mm)^2, (px/deg)^2).
#: Chosen on tuning seeds (1000 and up) by ``benchmarks/tune_defaults.py``; its table is in
#: ``docs/tuning.md``.
DEFAULT_PROCESS_NOISE = 4e-5
#: Default initial variance of each Jacobian entry ((px/mm)^2, (px/deg)^2).
DEFAULT_INITIAL_COVARIANCE = 1.0


def _covariance(name: str, value, size: int) -> np.ndarray:
    """A covariance matrix from a variance (times I) or a symmetric positive semi-definite matrix."""
    if np.ndim(value) == 0:
        return check_number(name, value, 0.0) * np.eye(size)
    matrix = np.asarray(value, dtype=float)
    symmetric = matrix.shape == (size, size) and np.allclose(matrix, matrix.T)
    if not (symmetric and np.isfinite(matrix).all() and np.linalg.eigvalsh(matrix).min() >= -1e-12):
        raise ValueError(f"{name} must be a variance >= 0 or a symmetric PSD matrix of shape ({size}, {size})")
    return matrix


class KalmanEstimator(JacobianEstimator):
    """Kalman filter on the Jacobian's entries, eqs. 6-10.

    State ``x`` = the rows of J concatenated (``mn``); random walk ``x_{k+1} = x_k + eta_k``;
    measurement ``y_k = ds_k = C_k x + upsilon_k`` with ``C_k = blockdiag(dq_k^T, ..., dq_k^T)``
    (m x mn), so that ``C_k x = J dq_k``::

        P- = P + R_eta
        K  = P- C^T (C P- C^T + R_upsilon)^-1
        P  = (I - K C) P-
        x  = x + K (y - C x)

    Attributes ``x`` (mn,), ``P`` (mn x mn), ``K`` (mn x m) are visible after each update, as in
    filterpy; ``J`` is ``x`` reshaped to m x n.

    Parameters
    ----------
    feature_noise_std : float
        sigma (px, >= 0), the std of the noise on each measured feature coordinate (detection
        error and added noise together). :func:`agents.make` passes the level measured at rest,
        ``AgentContext.feature_noise_std`` (``env.unwrapped.measure_noise``), never the env's
        noise setting. Default 0.2 (the paper's detection error bound), when none was measured.
    measurement_noise : float, ndarray (m, m) or None
        R_upsilon (px^2). None (default) for ``2 sigma^2 I``: ``y`` is the difference of two
        noisy measurements (paper.md section 2).
    process_noise : float or ndarray (mn, mn)
        R_eta, variance added to each entry per move. Default :data:`DEFAULT_PROCESS_NOISE`
        (4e-5, chosen by ``benchmarks/tune_defaults.py`` on tuning seeds).
    initial_covariance : float or ndarray (mn, mn)
        ``P_0``. Default 1 (times I).

    Notes
    -----
    ``C_k`` is never formed: ``C P`` is ``P`` reshaped to (m, n, mn) contracted with ``dq``.
    ``P`` is kept symmetric after each update. Moves shorter than
    :data:`agents.estimators.base.MIN_JOINT_STEP` are skipped entirely (the random walk is
    read as a change of J with motion, not with time). The gain uses ``solve`` on the
    innovation covariance, which is positive definite as long as ``R_upsilon`` or ``P-`` is.
    """

    def __init__(
        self,
        feature_noise_std: float = DEFAULT_FEATURE_NOISE_STD,
        measurement_noise=None,
        process_noise=DEFAULT_PROCESS_NOISE,
        initial_covariance=DEFAULT_INITIAL_COVARIANCE,
    ):
        self.feature_noise_std = check_number("feature_noise_std", feature_noise_std, 0.0, unit="px")
        self.measurement_noise = measurement_noise
        self.process_noise = process_noise
        self.initial_covariance = initial_covariance
        if np.ndim(measurement_noise) == 0 and measurement_noise is not None:
            check_number("measurement_noise", measurement_noise, 0.0, unit="px^2")
        for name in ("process_noise", "initial_covariance"):
            if np.ndim(getattr(self, name)) == 0:
                check_number(name, getattr(self, name), 0.0)
        self.reset()

    state = ("J", "x", "P", "K")

    def resize(self, n_envs: int) -> None:
        """Forget every env's state; the noise covariances are built at the first initialisation."""
        super().resize(n_envs)
        self.R_eta = self.R_upsilon = None

    def _initialize(self, jacobian, moves: list[Move], envs) -> None:
        """Start from ``x = J_0`` (rows concatenated) and ``P = P_0``."""
        count, m, n = jacobian.shape
        if self.R_eta is None:
            self.R_eta = _covariance("process_noise", self.process_noise, m * n)
            noise = 2.0 * self.feature_noise_std**2 if self.measurement_noise is None else self.measurement_noise
            self.R_upsilon = _covariance("measurement_noise", noise, m)
        initial = _covariance("initial_covariance", self.initial_covariance, m * n)
        self.put("J", envs, jacobian)
        self.put("x", envs, jacobian.reshape(count, m * n))
        self.put("P", envs, np.broadcast_to(initial, (count, m * n, m * n)))

    def update(self, move: Move, envs=None) -> np.ndarray:
        """One predict-update cycle for ``move`` in each env of ``envs`` (skipped where the move is tiny)."""
        jacobian, state, covariance = self.rows("J", envs), self.rows("x", envs), self.rows("P", envs)
        joint_step = move.joint_step
        moved = np.einsum("ec,ec->e", joint_step, joint_step) >= MIN_JOINT_STEP**2
        if not moved.any():
            return self.J
        count, m, n = jacobian.shape
        predicted = covariance + self.R_eta
        c_p = np.einsum("ec,eacb->eab", joint_step, predicted.reshape(count, m, n, m * n))  # C P-, (k, m, mn)
        innovation_covariance = np.einsum("eabc,ec->eab", c_p.reshape(count, m, m, n), joint_step) + self.R_upsilon
        gain = np.swapaxes(np.linalg.solve(innovation_covariance, c_p), 1, 2)  # P- C^T S^-1, using P- = P-^T
        innovation = move.feature_step - np.einsum("erc,ec->er", jacobian, joint_step)
        new_state = state + np.einsum("eij,ej->ei", gain, innovation)
        new_covariance = predicted - gain @ c_p
        # A tiny move, or an update that is not finite (a singular S), leaves the env as it was.
        keep = ~moved | ~(np.isfinite(new_state).all(axis=1) & np.isfinite(new_covariance).all(axis=(1, 2)))
        if not keep.any():  # the common case: every env takes its update
            self.put("x", envs, new_state)
            self.put("P", envs, 0.5 * (new_covariance + np.swapaxes(new_covariance, 1, 2)))
            self.put("K", envs, gain)
            self.put("J", envs, new_state.reshape(count, m, n))
            return self.J
        self.put("x", envs, np.where(keep[:, None], state, new_state))
        self.put(
            "P",
            envs,
            np.where(keep[:, None, None], covariance, 0.5 * (new_covariance + np.swapaxes(new_covariance, 1, 2))),
        )
        self.put("K", envs, np.where(keep[:, None, None], self.rows("K", envs) if self.K is not None else np.nan, gain))
        self.put("J", envs, self.rows("x", envs).reshape(count, m, n))
        return self.J
