"""KALMAN: the image Jacobian as the state of a random-walk Kalman filter (paper eqs. 6-10)."""

from __future__ import annotations

import numpy as np

from agents.batch import check_env_count, env_rows, per_env_value
from agents.estimators.base import MIN_JOINT_STEP, JacobianEstimator, Move
from agents.linalg import all_finite, all_true, any_true, einsum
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


def block_diagonal(blocks: np.ndarray) -> np.ndarray:
    """Per env, the block-diagonal matrix of the rows' blocks: (N, m, a, b) -> (N, m a, m b).

    The row layout of ``P`` (blocks (n, n)) gives the full (mn, mn) covariance; the row layout of
    ``K`` read as (N, m, n, 1) gives the full (mn, m) gain.
    """
    count, m, rows, columns = blocks.shape
    full = np.zeros((count, m, rows, m, columns))
    for row in range(m):
        full[:, row, :, row, :] = blocks[:, row]
    return full.reshape(count, m * rows, m * columns)


def _noise_std(name: str, value) -> float:
    """A feature noise level (px, >= 0)."""
    return check_number(name, value, 0.0, unit="px")


class KalmanEstimator(JacobianEstimator):
    """Kalman filter on the Jacobian's entries, eqs. 6-10.

    State ``x`` = the rows of J concatenated (``mn``); random walk ``x_{k+1} = x_k + eta_k``;
    measurement ``y_k = ds_k = C_k x + upsilon_k`` with ``C_k = blockdiag(dq_k^T, ..., dq_k^T)``
    (m x mn), so that ``C_k x = J dq_k``::

        P- = P + R_eta
        K  = P- C^T (C P- C^T + R_upsilon)^-1
        P  = (I - K C) P-
        x  = x + K (y - C x)

    Two layouts of the same filter, chosen by the covariances given:

    - **rows** (every covariance a number, the default): with ``R_eta = q I``, ``P_0 = p I`` and
      ``R_upsilon = r I``, ``P`` stays ``blockdiag(P_1, ..., P_m)`` exactly, and the filter is
      ``m`` independent filters of the ``n`` entries of one row ``J_i`` each, with the scalar
      innovation variance ``dq^T P_i- dq + r``::

          P_i- = P_i + q I,  K_i = P_i- dq / (dq^T P_i- dq + r)
          J_i  = J_i + K_i (ds_i - J_i dq),  P_i = P_i- - K_i dq^T P_i-

      about ``m^2`` times less work than the full layout. Subclasses weight the rows
      (:meth:`_row_weights`, ``r / w_i`` in row ``i``): KALMAN-RG gates them on their innovations.
    - **full** (a matrix ``process_noise``, ``initial_covariance`` or ``measurement_noise``):
      ``P`` is (mn x mn) and the gain solves the (m x m) innovation system.

    Attributes (filterpy style; leading axis the env of the batch)
    ----------------------------------------------------------------
    J : ndarray (N, m, n)
        The estimate; ``x`` (N, mn) is its rows concatenated.
    P : ndarray (N, m, n, n) rows layout, (N, mn, mn) full layout
        Rows: ``P[e, i]`` is the covariance of row ``i`` of J (the off-diagonal blocks of the
        full covariance are exactly zero). :meth:`covariance_matrix` gives (N, mn, mn) in both.
    K : ndarray (N, m, n) rows layout, (N, mn, m) full layout
        The last update's gain (NaN before the first): rows, ``K[e, i]`` is row ``i``'s gain
        (column ``i`` of the full gain, whose other entries are zero); :meth:`gain_matrix`
        gives (N, mn, m) in both.
    R_eta, R_upsilon : ndarray (mn, mn) and (m, m)
        The noise covariances, set at the first initialisation.
    row_decoupled : bool
        Whether the rows layout is used.

    Parameters
    ----------
    feature_noise_std : float or array_like (N,)
        sigma (px, >= 0), the std of the noise on each measured feature coordinate (detection
        error and added noise together); one for every env, or one per env of the batch (its
        size is then N). :func:`agents.make` passes the level measured at rest,
        ``AgentContext.feature_noise_std`` (``env.unwrapped.measure_noise``; per env for the
        context of a batch of seeds), never the env's noise setting. Default 0.2 (the paper's
        detection error bound), when none was measured.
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
    ``C_k`` is never formed: ``C P`` is ``P`` contracted with ``dq`` row by row. ``P`` is kept
    symmetric after each update. Moves shorter than :data:`agents.estimators.base.MIN_JOINT_STEP`
    are skipped entirely (the random walk is read as a change of J with motion, not with
    time), and an env whose update is not finite (a corrupted measurement, a singular
    innovation covariance) keeps its whole state (``J``, ``x``, ``P``, ``K``). The full layout's
    gain uses ``solve`` on the innovation covariance, which is positive definite as long as
    ``R_upsilon`` or ``P-`` is.
    """

    def __init__(
        self,
        feature_noise_std: float = DEFAULT_FEATURE_NOISE_STD,
        measurement_noise=None,
        process_noise=DEFAULT_PROCESS_NOISE,
        initial_covariance=DEFAULT_INITIAL_COVARIANCE,
    ):
        self.feature_noise_std = per_env_value("feature_noise_std", feature_noise_std, _noise_std)
        # Per env, 2 sigma^2 with a single env's float operations (a batch gives the runs of its envs).
        self._per_env_variance = (
            None
            if np.ndim(self.feature_noise_std) == 0
            else np.array([2.0 * float(value) ** 2 for value in self.feature_noise_std])
        )
        self.measurement_noise = measurement_noise
        self.process_noise = process_noise
        self.initial_covariance = initial_covariance
        if np.ndim(measurement_noise) == 0 and measurement_noise is not None:
            check_number("measurement_noise", measurement_noise, 0.0, unit="px^2")
        for name in ("process_noise", "initial_covariance"):
            if np.ndim(getattr(self, name)) == 0:
                check_number(name, getattr(self, name), 0.0)
        self.row_decoupled = all(
            np.ndim(value) == 0 for value in (measurement_noise, process_noise, initial_covariance)
        )
        self.reset()

    state = ("J", "x", "P", "K")
    #: Constructor parameters that take one value per env (a leading env axis).
    per_env_parameters = ("feature_noise_std",)

    def resize(self, n_envs: int) -> None:
        """Forget every env's state; the noise covariances are built at the first initialisation."""
        super().resize(n_envs)
        self.R_eta = self.R_upsilon = None

    def _initialize(self, jacobian, moves: list[Move], envs) -> None:
        """Start from ``x = J_0`` (rows concatenated) and ``P = P_0``."""
        count, m, n = jacobian.shape
        if self.R_eta is None:
            self.R_eta = _covariance("process_noise", self.process_noise, m * n)
            variance = self._measurement_variance()
            if np.ndim(variance) == 1:  # one per env: (N, m, m)
                check_env_count("feature_noise_std", variance, self.n_envs)
                self.R_upsilon = np.stack([_covariance("measurement_noise", value, m) for value in variance])
            else:
                self.R_upsilon = _covariance("measurement_noise", variance, m)
        self.put("J", envs, jacobian)
        self.put("x", envs, jacobian.reshape(count, m * n))
        if self.row_decoupled:
            initial = float(self.initial_covariance) * np.eye(n)
            self.put("P", envs, np.broadcast_to(initial, (count, m, n, n)))
        else:
            initial = _covariance("initial_covariance", self.initial_covariance, m * n)
            self.put("P", envs, np.broadcast_to(initial, (count, m * n, m * n)))

    def _measurement_variance(self, envs=None):
        """``R_upsilon`` as given: a variance (px^2), by default ``2 sigma^2``, or a matrix.

        With one ``feature_noise_std`` per env, the variances (k,) of the envs ``envs`` (None: all).
        """
        if self.measurement_noise is not None:
            return self.measurement_noise
        if self._per_env_variance is not None:
            return env_rows(self._per_env_variance, envs)
        return 2.0 * self.feature_noise_std**2

    def _row_variance(self, envs):
        """The rows layout's ``r`` (px^2): a number, or a column (k, 1) of the envs ``envs``' own."""
        variance = self._measurement_variance(envs)
        return float(variance) if np.ndim(variance) == 0 else variance[:, None]

    def covariance_matrix(self) -> np.ndarray:
        """``P`` as the full (N, mn, mn) covariance of ``x``, in either layout."""
        return block_diagonal(self.P) if self.P.ndim == 4 else self.P

    def gain_matrix(self) -> np.ndarray:
        """``K`` as the full (N, mn, m) gain, in either layout."""
        return block_diagonal(self.K[..., None]) if self.P.ndim == 4 else self.K

    def update(self, move: Move, envs=None) -> np.ndarray:
        """One predict-update cycle for ``move`` in each env of ``envs`` (skipped where the move is tiny)."""
        if self.row_decoupled:
            self._update_rows(move, envs)
        else:
            self._update_full(move, envs)
        return self.J

    def _row_weights(self, innovation: np.ndarray, prior_variance: np.ndarray, envs):
        """Per env and row, the weight ``w`` of the measurement (``R_upsilon / w``) and the state it sets.

        ``innovation`` (k, m) are ``ds - J dq``, ``prior_variance`` (k, m) ``dq^T P_i- dq``.
        Returns ``(weights (k, m) or None, {attribute: value})``: KALMAN weighs every row 1
        (None) and keeps no more state; the values are put (per env, rolled back with the
        rest) after the update.
        """
        return None, {}

    def _update_rows(self, move: Move, envs) -> None:
        """The rows layout's update: ``m`` scalar-innovation filters per env (class docstring)."""
        jacobian, covariance = self.rows("J", envs), self.rows("P", envs)
        joint_step = move.joint_step
        moved = einsum("ec,ec->e", joint_step, joint_step) >= MIN_JOINT_STEP**2
        if not any_true(moved):
            return
        count, m, n = jacobian.shape
        measurement = self._row_variance(envs)
        predicted = covariance + float(self.process_noise) * np.eye(n)  # (k, m, n, n)
        spread = einsum("erij,ej->eri", predicted, joint_step)  # P_i- dq, (k, m, n)
        prior_variance = einsum("eri,ei->er", spread, joint_step)  # dq^T P_i- dq, (k, m)
        innovation = move.feature_step - einsum("erc,ec->er", jacobian, joint_step)
        weights, weighted_state = self._row_weights(innovation, prior_variance, envs)
        noise = measurement if weights is None else measurement / weights
        gain = spread / (prior_variance + noise)[..., None]  # (k, m, n)
        new_jacobian = jacobian + gain * innovation[..., None]
        new_covariance = predicted - gain[..., :, None] * spread[..., None, :]
        self._commit(envs, moved, new_jacobian.reshape(count, m * n), new_covariance, gain, weighted_state)

    def _update_full(self, move: Move, envs) -> None:
        """The full layout's update: (mn x mn) covariance, (m x m) innovation system."""
        jacobian, state, covariance = self.rows("J", envs), self.rows("x", envs), self.rows("P", envs)
        joint_step = move.joint_step
        moved = einsum("ec,ec->e", joint_step, joint_step) >= MIN_JOINT_STEP**2
        if not any_true(moved):
            return
        count, m, n = jacobian.shape
        predicted = covariance + self.R_eta
        c_p = einsum("ec,eacb->eab", joint_step, predicted.reshape(count, m, n, m * n))  # C P-, (k, m, mn)
        innovation_covariance = einsum("eabc,ec->eab", c_p.reshape(count, m, m, n), joint_step) + env_rows(
            self.R_upsilon, envs, 2
        )
        gain = np.swapaxes(np.linalg.solve(innovation_covariance, c_p), 1, 2)  # P- C^T S^-1, using P- = P-^T
        innovation = move.feature_step - einsum("erc,ec->er", jacobian, joint_step)
        new_state = state + einsum("eij,ej->ei", gain, innovation)
        self._commit(envs, moved, new_state, predicted - gain @ c_p, gain)

    def _commit(self, envs, updated, state, covariance, gain, extra=None) -> None:
        """Put the new ``x`` (k, mn), ``P`` (symmetrised), ``K`` and ``extra`` state of the rows ``envs``.

        Where ``updated`` (k,) is False (a tiny move) or the new state or covariance is not
        finite (a corrupted measurement, a singular system), the env keeps all it had.
        """
        keep = None  # the common case: every env updated, every value finite
        if not (all_true(updated) and all_finite(state) and all_finite(covariance)):
            keep = ~updated | ~(
                np.isfinite(state).all(axis=1) & np.isfinite(covariance).all(axis=tuple(range(1, covariance.ndim)))
            )
        count, m, n = len(state), *self.J.shape[1:]
        covariance = 0.5 * (covariance + covariance.swapaxes(-1, -2))
        values = {"x": state, "P": covariance, "K": gain, **(extra or {})}
        if keep is not None and any_true(keep):  # else every env takes its update as it is
            for name, value in values.items():
                old = getattr(self, name)
                if old is None:
                    old = np.full_like(value, np.nan) if value.dtype.kind == "f" else np.zeros_like(value)
                else:
                    old = self.rows(name, envs)
                values[name] = np.where(_along(keep, value), old, value)
        for name, value in values.items():
            self.put(name, envs, value)
        self.put("J", envs, values["x"].reshape(count, m, n))


def _along(mask: np.ndarray, value: np.ndarray) -> np.ndarray:
    """A per-env mask (k,) shaped to broadcast against ``value`` (k, ...)."""
    return mask.reshape((-1,) + (1,) * (value.ndim - 1))
