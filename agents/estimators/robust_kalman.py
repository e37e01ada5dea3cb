"""KALMAN-RG: KALMAN with each feature row gated on its own innovation, at a self-measured scale.

A Kalman filter on the Jacobian's entries (paper eqs. 6-10, :mod:`agents.estimators.kalman`),
made robust the way M-estimation robustifies least squares (Huber, "Robust statistics", 1981;
the robust Kalman filters of Masreliez and Martin, IEEE TAC 22, 1977): every measurement row
keeps its own weight, and a row whose innovation is far outside the recent spread of the
innovations hardly moves the estimate. Two things make it work where MCKF (one kernel on
innovations whitened by the noise measured at rest) does not:

- **rows decoupled.** KALMAN's measurement matrix ``C = blockdiag(dq^T, ..., dq^T)`` with a
  diagonal ``R_upsilon`` and a diagonal start makes the filter exactly ``m`` independent
  filters of the ``n`` entries of one row of ``J``, each with its own ``n x n`` covariance.
  Kept apart, an outlier in one coordinate (one dot of one camera in one frame) changes only
  that coordinate's row; the other rows update as KALMAN's would.
- **the scale measured from the innovations themselves.** Each row's innovation is
  standardised by its predicted spread, ``z_i = (ds_i - J_i dq) / sqrt(dq^T P_i dq + r)``;
  the scale of each row's ``z`` is the median of its magnitudes over the last
  ``scale_window`` moves, times 1.4826 (a standard deviation for Gaussian noise). Gross errors do not
  inflate a median, and the innovations also carry what the random-walk model leaves out (the
  change of J along the path), so the gate is set against what the filter actually sees, not
  against the noise measured at rest (which 5% of 10 px outliers triple).

The weight of a row is Huber-like but redescending: 1 for ``|u| <= threshold`` (``u = z /
scale``), else ``(threshold / u)^2``, applied as ``R_i / w_i``; the influence of a gross error
on the estimate then falls as ``1 / u`` instead of growing with it. With every weight 1 the
filter is KALMAN to rounding (tested).
"""

from __future__ import annotations

import numpy as np

from agents.estimators.base import Move
from agents.estimators.kalman import (
    DEFAULT_FEATURE_NOISE_STD,
    DEFAULT_INITIAL_COVARIANCE,
    DEFAULT_PROCESS_NOISE,
    KalmanEstimator,
)
from vs_gym.validation import check_integer, check_number

#: Default gate, in robust standard deviations of the standardised innovations.
DEFAULT_THRESHOLD = 2.5
#: Default number of past moves whose innovations set the scale.
DEFAULT_SCALE_WINDOW = 30
#: Default number of prior pseudo-moves in the scale's window (see ``scale_prior``).
DEFAULT_SCALE_PRIOR = 5
#: Consistency factor of the median absolute deviation for Gaussian data.
MAD_TO_STD = 1.4826
#: Median of ``|z|`` for a standard normal ``z``: a prior pseudo-move's magnitude, so that
#: the prior alone gives a scale of 1 (the filter's own predicted spread).
NORMAL_MEDIAN_MAGNITUDE = 0.6744897501960817


class RobustKalmanEstimator(KalmanEstimator):
    """Row-decoupled Kalman filter on J's entries with innovation gating at a self-measured scale.

    KALMAN's rows layout (:class:`agents.estimators.kalman.KalmanEstimator`, whose update it
    runs): this class only sets each row's weight ``w_i`` (its measurement variance ``r / w_i``)
    and keeps the scale's window.

    Parameters
    ----------
    threshold : float
        The gate ``c`` (> 0): rows whose standardised innovation is within ``c`` robust
        standard deviations count fully, beyond it with weight ``(c / u)^2``. Default 2.5
        (``benchmarks/winner_search.py``, tuning seeds 1000 and up); a huge one gives KALMAN.
    scale_window : int
        Moves (>= 1) whose innovations set the robust scale. Default 30.
    scale_prior : int
        Pseudo-moves (in 0 .. ``scale_window - 1``) that start each row's window at the scale
        the filter predicts (standardised innovations of unit spread), so that an impulse in
        the very first moves is gated too; they leave the window as real moves come in.
        Default 5. With 0 the first moves set the scale alone (and are never gated: an
        alpha-stable impulse in the second move spoilt J on a seed of the leaderboard).
    feature_noise_std, process_noise, initial_covariance
        As for KALMAN (``measurement_noise`` must be None or a variance: the rows are
        decoupled, so ``R_upsilon`` is diagonal).

    Attributes
    ----------
    J, x
        Per env of the batch, the estimate (N, m, n) and its rows concatenated (N, mn).
    P, K : ndarray (N, m, n, n) and (N, m, n)
        One covariance and one gain per row of J (KALMAN's rows layout).
    weights : ndarray (N, m)
        The rows' weights in the last update.
    scale : ndarray (N, m)
        The rows' robust scales of the standardised innovations in the last update.
    recent : ndarray (N, scale_window, m)
        The magnitudes of the last standardised innovations, newest last (NaN: none yet).
    """

    def __init__(
        self,
        threshold: float = DEFAULT_THRESHOLD,
        scale_window: int = DEFAULT_SCALE_WINDOW,
        scale_prior: int = DEFAULT_SCALE_PRIOR,
        feature_noise_std: float = DEFAULT_FEATURE_NOISE_STD,
        measurement_noise=None,
        process_noise=DEFAULT_PROCESS_NOISE,
        initial_covariance=DEFAULT_INITIAL_COVARIANCE,
    ):
        self.threshold = check_number("threshold", threshold, 0.0, None, low_open=True)
        self.scale_window = check_integer("scale_window", scale_window, 1)
        self.scale_prior = check_integer("scale_prior", scale_prior, 0, self.scale_window - 1)
        for name, value in (("process_noise", process_noise), ("initial_covariance", initial_covariance)):
            if np.ndim(value) != 0:
                raise ValueError(f"{name} must be a variance (a number >= 0): the rows are filtered apart")
        if measurement_noise is not None and np.ndim(measurement_noise) != 0:
            raise ValueError("measurement_noise must be None or a variance (px^2): the rows are filtered apart")
        super().__init__(feature_noise_std, measurement_noise, process_noise, initial_covariance)

    state = ("J", "x", "P", "K", "weights", "scale", "recent")

    def _initialize(self, jacobian, moves: list[Move], envs) -> None:
        """Start as KALMAN's rows layout (``J_0``, ``P_i = P_0 I``), with the scale's window at its prior."""
        super()._initialize(jacobian, moves, envs)
        count, m = jacobian.shape[:2]
        # The window starts with `scale_prior` pseudo-moves at the filter's own spread (newest last).
        recent = np.full((count, self.scale_window, m), np.nan)
        recent[:, self.scale_window - self.scale_prior :] = NORMAL_MEDIAN_MAGNITUDE
        self.put("recent", envs, recent)

    def _row_weights(self, innovation: np.ndarray, prior_variance: np.ndarray, envs):
        """The gate: weight 1 within ``threshold`` robust scales of a standardised innovation, else ``(c / u)^2``."""
        standardised = innovation / np.sqrt(prior_variance + self._row_variance(envs))
        recent, scale = self._robust_scale(np.abs(standardised), self.rows("recent", envs))
        excess = np.abs(standardised) / (self.threshold * scale)
        weights = np.where(excess <= 1.0, 1.0, 1.0 / np.maximum(excess, 1.0) ** 2)
        return weights, {"weights": weights, "scale": scale, "recent": recent}

    def _robust_scale(self, magnitudes: np.ndarray, recent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per env and row, 1.4826 x the median of its standardised innovations' magnitudes over the recent moves.

        Per row, not pooled: a row whose estimate is wrong (an outlier in the exploration's few
        moves puts one in ``J_0`` more often than not at 5% outliers) has large innovations at
        every move, so its own scale grows and it is corrected; a gross error in a row whose
        estimate is right stands out against that row's own history and is gated. The current
        move's innovations join the window (``recent`` (k, scale_window, m), newest last, NaN
        where an env has fewer moves) first, so the very first update has a scale too.
        Floored at 1e-3. Returns the new window and the scales (k, m).
        """
        # A corrupted (non-finite) innovation is rolled back anyway; 0 keeps the median quiet meanwhile.
        magnitudes = np.where(np.isfinite(magnitudes), magnitudes, 0.0)
        recent = np.concatenate([recent[:, 1:], magnitudes[:, None]], axis=1)
        # The median of each env's filled slots (the NaN ones sort last), as np.median takes it:
        # the middle value, or the mean of the two middle values.
        ordered = np.sort(recent, axis=1)
        filled = np.count_nonzero(~np.isnan(recent[:, :, 0]), axis=1)  # the same for every row of an env
        envs = np.arange(len(recent))
        low, high = ordered[envs, (filled - 1) // 2], ordered[envs, filled // 2]  # (k, m)
        return recent, np.maximum(MAD_TO_STD * (0.5 * (low + high)), 1e-3)
