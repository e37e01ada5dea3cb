"""FUNDMAT: the ten most reliable moves plus the epipolar constraint (paper section 3.2, eq. 20)."""

from __future__ import annotations

import copy

import numpy as np

from agents.batch import check_env_count, per_env_value
from agents.estimators.last_moves import LastMovesEstimator
from agents.estimators.robust import DEFAULT_THRESHOLD, irls_solve, loss_cost, loss_weights
from agents.history import DEFAULT_FEATURE_ERROR, DEFAULT_MIN_DISTANCE, DEFAULT_RELIABLE_INCREMENT
from agents.linalg import DEFAULT_RCOND, all_finite, all_true, any_true, einsum, stacked_solve
from vs_gym.validation import check_choice, check_integer, check_number

#: Valid values of ``epipolar_residual``.
EPIPOLAR_RESIDUALS = ("distance", "algebraic")
#: Valid values of ``epipolar_moves``.
EPIPOLAR_MOVES = ("selected", "last")
#: Valid values of ``loss``: plain least squares, or a robust loss of :mod:`agents.estimators.robust`.
FUNDMAT_LOSSES = ("linear", "huber", "cauchy")
#: Valid values of ``start``.
STARTS = ("linear", "previous")
#: Marquardt's initial damping (relative to the diagonal of the Gauss-Newton matrix) from the
#: linear solution: small, since the problem is nearly linear there.
INITIAL_DAMPING = 1e-3
#: IRLS iterations of the robust start (the LM iterations reweight as well).
ROBUST_START_ITERATIONS = 3


def _fundamental(name: str, value) -> np.ndarray:
    """A weakly calibrated F: a finite non-zero 3 x 3 matrix."""
    fundamental = np.asarray(value, dtype=float)
    if fundamental.shape != (3, 3) or not np.isfinite(fundamental).all() or not fundamental.any():
        raise ValueError(f"{name} must be a finite non-zero 3 x 3 matrix, got {value!r}")
    return fundamental


class FundamentalMatrixEstimator(LastMovesEstimator):
    """Eq. 2 over the most reliable moves, solved jointly with the epipolar equations (eq. 20).

    For each point, with ``J'`` and ``J''`` its 2 x n rows of the Jacobian in camera 1 and
    camera 2, a move ``dq`` made from features ``s'``, ``s''`` must keep the predicted
    features on each other's epipolar lines::

        e = [J'' dq; 0]^T F [J' dq; 0] + [J'' dq; 0]^T F [s'; 1] + [s''; 1]^T F [J' dq; 0] = 0   (20)

    (``[x2; 1]^T F [x1; 1] = 0``, OpenCV's convention). FUNDMAT minimises::

        sum_i ||ds_i - J dq_i||^2 + epipolar_weight^2 sum_(i, p) (e_ip / d_ip)^2

    by Levenberg-Marquardt, started from the linear solution of the first sum (10+REL's
    estimate). ``d_ip`` is 1 for the paper's algebraic residual, or the norm of the epipolar
    line's normal ``(F [s'; 1])_{1:2}`` for ``epipolar_residual="distance"``, which makes
    ``e / d`` the distance in px of the predicted camera-2 point from the epipolar line of
    the predicted camera-1 point (to first order, the normal taken at the move's start) and
    so commensurate with the linear residuals (px).

    Parameters
    ----------
    fundamental_matrix : array_like, shape (3, 3) or (N, 3, 3)
        The weakly calibrated ``F`` (``env.unwrapped.calibrate().fundamental_matrix``, never
        the true one), or one per env of the batch (each run's own calibration; the batch's
        size is then N). Required.
    epipolar_weight : float
        Weight (>= 0) of the epipolar residuals against the linear ones (px). 0 leaves the
        epipolar equations out: the estimate is then exactly 10+REL's. Default 3 (chosen
        on tuning seeds, see Notes).
    epipolar_residual : {"distance", "algebraic"}
        How an epipolar equation is scaled; see above. Default ``"distance"`` (chosen on
        tuning seeds, see Notes). With a unit-norm F the algebraic value is about 0.06 times
        the distance on the default rig, so the algebraic form needs a weight about 16 times
        larger to count as much.
    epipolar_moves : {"selected", "last"}
        Write eq. 20 for each selected move (with the features before it), or for the last
        move only (the paper's literal ``dq_k``, ``s_{k-1}``). Default ``"selected"``: the
        equation holds for every move, and ten moves give ten times the constraints on the
        same unknowns.
    max_iterations : int
        Most Levenberg-Marquardt iterations (>= 1). Default 4: the residuals are almost linear
        in J (the quadratic term of eq. 20 only involves F's upper-left 2 x 2 block, which is
        tiny in pixel coordinates), so from the linear solution LM meets its tolerance
        (relative cost change 1e-6) in two or three iterations.
    loss : {"linear", "huber", "cauchy"}
        ``"linear"`` (default): the squared residuals above. A robust loss replaces each
        squared residual by the loss of :mod:`agents.estimators.robust` with ``threshold``
        (px): on each linear residual entry, and on each epipolar residual divided by
        ``epipolar_weight`` (the distance in px with the distance form), weighted by
        ``epipolar_weight^2``; the start is then the robust 10+REL (IRLS) solution, and LM
        recomputes the IRLS weights at each iteration and accepts a step on the robust cost.
        With a threshold far above every residual it is FUNDMAT (tested).
    threshold : float
        The robust loss's threshold (px, > 0). Default 1 (as for the robust 10+REL).
    start : {"linear", "previous"}
        Where LM starts: from the linear (or robust) solution of eq. 2, iterated up to
        ``max_iterations`` (default, the paper's reading); or from the previous estimate,
        ``warm_iterations`` iterations with Marquardt damping ``warm_damping`` (relative to
        the diagonal of the Gauss-Newton matrix), which both saves the linear solve and
        smooths the estimate over time.
    warm_iterations : int
        LM iterations from the previous estimate (>= 1). Default 1.
    warm_damping : float
        Initial damping from the previous estimate (>= 0). Default 1.
    n_moves, among_last, feature_error, reliable_increment, min_distance, rcond
        As for :class:`agents.estimators.last_moves.LastMovesEstimator` (FUNDMAT: 10 moves,
        the most reliable of all).

    Notes
    -----
    The defaults of ``epipolar_weight``, ``epipolar_residual`` and ``epipolar_moves`` were
    chosen in closed loop on tuning seeds (1000 and up) by ``benchmarks/tune_defaults.py``;
    its table is in ``docs/tuning.md``.

    The problem separates by point: each point's 4 n Jacobian entries appear only in its own
    four feature rows and its own epipolar equations. The solver runs one small LM per point,
    all points at once in numpy, with the analytic Jacobian of the residuals, Marquardt's
    diagonal scaling and a per-point damping that is accepted/rejected on the cost. Should a
    step give non-finite values the linear solution is kept.
    """

    def __init__(
        self,
        fundamental_matrix=None,
        epipolar_weight: float = 3.0,
        epipolar_residual: str = "distance",
        epipolar_moves: str = "selected",
        max_iterations: int = 4,
        loss: str = "linear",
        threshold: float = DEFAULT_THRESHOLD,
        start: str = "linear",
        warm_iterations: int = 1,
        warm_damping: float = 1.0,
        n_moves: int = 10,
        among_last: int | None = None,
        feature_error: float = DEFAULT_FEATURE_ERROR,
        reliable_increment: float = DEFAULT_RELIABLE_INCREMENT,
        min_distance: float = DEFAULT_MIN_DISTANCE,
        rcond: float = DEFAULT_RCOND,
    ):
        if fundamental_matrix is None:
            raise ValueError(
                "fundamental_matrix is required: pass the weakly calibrated F, "
                "env.unwrapped.calibrate(seed=...).fundamental_matrix"
            )
        fundamental = per_env_value("fundamental_matrix", fundamental_matrix, _fundamental, item_ndim=2)
        super().__init__(
            n_moves, "reliable", among_last, "none", feature_error, reliable_increment, min_distance, rcond
        )
        self.fundamental_matrix = fundamental
        self.epipolar_weight = check_number("epipolar_weight", epipolar_weight, 0.0)
        self.epipolar_residual = check_choice("epipolar_residual", epipolar_residual, EPIPOLAR_RESIDUALS)
        self.epipolar_moves = check_choice("epipolar_moves", epipolar_moves, EPIPOLAR_MOVES)
        self.max_iterations = check_integer("max_iterations", max_iterations, 1)
        self.loss = check_choice("loss", loss, FUNDMAT_LOSSES)
        self.threshold = check_number("threshold", threshold, 0.0, low_open=True, unit="px")
        self.start = check_choice("start", start, STARTS)
        self.warm_iterations = check_integer("warm_iterations", warm_iterations, 1)
        self.warm_damping = check_number("warm_damping", warm_damping, 0.0)

    #: Constructor parameters that take one value per env (a leading env axis).
    per_env_parameters = ("fundamental_matrix",)

    def solve(self, joint_steps, feature_steps, indices, envs):
        """10+REL's (or the robust) solutions refined by LM on the linear and epipolar residuals."""
        prior = self.rows("J", envs)
        warm = self.start == "previous" and self.epipolar_weight > 0.0
        if warm:
            linear = prior
        elif self.loss == "linear":
            linear = super().solve(joint_steps, feature_steps, indices, envs)
        else:
            # A few IRLS iterations suffice: LM below goes on reweighting from there.
            linear = irls_solve(
                joint_steps, feature_steps, self.loss, self.threshold, self.rcond, prior, ROBUST_START_ITERATIONS
            )
        if self.epipolar_weight == 0.0:
            return linear
        rows = np.arange(self.n_envs) if envs is None else envs
        selected = getattr(self, "_selected", None)
        if self.epipolar_moves == "selected":
            epipolar_indices = indices
            # The moves of eq. 2 are the moves of eq. 20: the ones `update` has just gathered.
            if selected is not None and selected[0] is indices:
                epipolar_features = self.history.field(selected[1], "features_before")
            else:
                epipolar_features = self.history.gather("features_before", indices, rows)
        else:
            epipolar_indices = self.history.rows("sizes", rows)[:, None] - 1
            epipolar_features = self.history.gather("features_before", epipolar_indices, rows)
        # An unusable start stays NaN (rolled back).
        usable = True if all_finite(linear) else np.isfinite(linear).all(axis=(1, 2))
        if usable is not True and not usable.all():
            if not usable.any():
                return linear
            joint_steps, feature_steps, epipolar_indices, epipolar_features = (
                joint_steps[usable],
                feature_steps[usable],
                epipolar_indices[usable],
                epipolar_features[usable],
            )
            rows, start = rows[usable], linear[usable]
        else:
            start = linear
        fundamental = self.fundamental_matrix
        if fundamental.ndim == 3:  # one F per env: those of the envs solved for (all of them: as it is)
            check_env_count("fundamental_matrix", fundamental, self.n_envs, item_ndim=2)
            if envs is not None or usable is not True:
                fundamental = fundamental[rows]
        if self.epipolar_moves == "selected":
            epipolar_joint_steps = joint_steps
        else:
            epipolar_joint_steps = self.history.gather("joint_steps", epipolar_indices, rows)
        problem = EpipolarProblem(
            fundamental,
            joint_steps,
            feature_steps,
            epipolar_joint_steps,
            epipolar_features,
            self.epipolar_weight,
            self.epipolar_residual == "distance",
            epipolar_valid=epipolar_indices >= 0,
        )
        robust = None if self.loss == "linear" else (self.loss, self.threshold)
        if warm:
            refined = problem.levenberg_marquardt(start, self.warm_iterations, damping=self.warm_damping, robust=robust)
        else:
            refined = problem.levenberg_marquardt(start, self.max_iterations, robust=robust)
        if not all_finite(refined):
            refined = np.where(np.isfinite(refined).all(axis=(1, 2))[:, None, None], refined, start)
        if usable is True or usable.all():
            return refined
        linear = linear.copy()
        linear[usable] = refined
        return linear


class EpipolarProblem:
    """The least-squares problems FUNDMAT solves for a batch of envs, separated by point.

    Unknowns per env ``b`` and point ``p``: ``G_bp`` (4 x n), the rows ``(u', v', u'', v'')``
    of J for that point. Residuals per env and point: the linear ``ds_i[rows] - G_bp dq_i``
    (K x 4) and the scaled epipolar ``c_ip e_ip`` (E). Every array carries a leading env
    axis ``B``; single-env arrays (without it) are a batch of one.

    Parameters
    ----------
    fundamental : ndarray (3, 3) or (B, 3, 3)
        ``F``, the same for every env or one per env.
    joint_steps, feature_steps : ndarray (B, K, n), (B, K, m)
        The moves of eq. 2 (zero rows: padding).
    epipolar_joint_steps, epipolar_features : ndarray (B, E, n), (B, E, m)
        The moves of eq. 20 and the features before each.
    weight : float
        ``epipolar_weight``.
    distance : bool
        Scale each equation by the inverse norm of its epipolar line's normal.
    epipolar_valid : ndarray (B, E) of bool, optional
        Which epipolar rows are moves (False: padding, left out). Default all.
    """

    def __init__(
        self,
        fundamental,
        joint_steps,
        feature_steps,
        epipolar_joint_steps,
        epipolar_features,
        weight,
        distance,
        epipolar_valid=None,
    ):
        if np.ndim(joint_steps) == 2:  # a single env: a batch of one
            joint_steps, feature_steps = joint_steps[None], feature_steps[None]
            epipolar_joint_steps, epipolar_features = epipolar_joint_steps[None], epipolar_features[None]
        m = feature_steps.shape[-1]
        self.n_points = m // 4
        self.n_joints = joint_steps.shape[-1]
        self.joint_steps = joint_steps  # (B, K, n)
        # Feature rows grouped by point: (B, K, P, 4) with (u', v', u'', v'').
        self.feature_steps = self.by_point(feature_steps)
        self._feature_steps_by_point = self.feature_steps.swapaxes(1, 2)  # (B, P, K, 4)
        self.epipolar_joint_steps = epipolar_joint_steps  # (B, E, n)
        # FUNDMAT writes eq. 20 for the moves of eq. 2 (``epipolar_moves="selected"``): the same
        # arrays, so the predicted feature changes of both are one product.
        self._shared_moves = epipolar_joint_steps is joint_steps or (
            epipolar_joint_steps.shape == joint_steps.shape
            and epipolar_joint_steps.strides == joint_steps.strides
            and np.array_equal(epipolar_joint_steps, joint_steps)
        )
        # The features before each move, per camera and point: (B, E, 2, P, 2), views.
        before = epipolar_features.reshape(epipolar_features.shape[:-1] + (2, self.n_points, 2))
        ones = np.ones(before.shape[:-3] + (self.n_points, 1))
        homogeneous = np.concatenate([before[..., 0, :, :], ones, before[..., 1, :, :], ones], axis=-1)
        camera1, camera2 = homogeneous[..., :3], homogeneous[..., 3:]  # [s'; 1], [s''; 1]
        self.weight = float(weight)
        # Products with F are one matrix product per env, all its moves and points stacked as
        # rows (`_by_f`): with one F per env (B, 3, 3) as with a shared one, so that every product
        # is, matrix for matrix, a single env's (and far fewer than one per move or point).
        per_env = np.ndim(fundamental) == 3
        self.block = fundamental[:, :2, :2] if per_env else fundamental[:2, :2]  # F22: (B, 2, 2) or (2, 2)
        self._block_t = self.block.swapaxes(-1, -2)
        to_image2 = fundamental[:, :2, :].swapaxes(-1, -2) if per_env else fundamental[:2, :].T
        to_image1 = fundamental[:, :, :2] if per_env else fundamental[:, :2]
        # e = b^T F22 a + b . line2 + line1 . a, with a = J' dq, b = J'' dq.
        self.line2 = self._by_f(camera1, to_image2)  # (B, E, P, 2): F [s'; 1], normal of the line in image 2
        self.line1 = self._by_f(camera2, to_image1)  # (B, E, P, 2): ([s''; 1]^T F)_{1:2}
        self._line1_by_point, self._line2_by_point = self.line1.swapaxes(1, 2), self.line2.swapaxes(1, 2)
        if distance:
            scale = float(weight) / np.maximum(np.hypot(self.line2[..., 0], self.line2[..., 1]), 1e-300)
        else:
            scale = np.full(ones.shape[:-1], float(weight))
        if epipolar_valid is not None and not all_true(epipolar_valid):
            scale = np.where(epipolar_valid[:, :, None], scale, 0.0)
        self.scale = scale.swapaxes(1, 2)  # (B, P, E)
        self._gradient_scale = self.scale[..., None]
        self.linear_normal = joint_steps.swapaxes(1, 2) @ joint_steps  # (B, n, n): each of the 4 rows' block of H

    @staticmethod
    def _by_f(rows: np.ndarray, matrix: np.ndarray) -> np.ndarray:
        """``rows @ matrix`` for rows (B, X, Y, i) and a shared (i, j) or per-env (B, i, j) matrix: (B, X, Y, j).

        One matrix product per env (its X Y rows stacked; a view when they can be, as the
        slices of the features and of the predicted changes are), not one per X.
        """
        envs, first, second, width = rows.shape
        product = rows.reshape(envs, first * second, width) @ matrix
        return product.reshape(envs, first, second, product.shape[-1])

    def by_point(self, rows: np.ndarray) -> np.ndarray:
        """Feature vectors (..., m) regrouped as (..., P, 4): ``(u', v', u'', v'')`` per point."""
        shaped = rows.reshape(rows.shape[:-1] + (2, self.n_points, 2))
        return shaped.swapaxes(-3, -2).reshape(rows.shape[:-1] + (self.n_points, 4))

    def jacobian_by_point(self, jacobian: np.ndarray) -> np.ndarray:
        """J (B, m, n) (or one (m, n)) as (B, P, 4, n)."""
        jacobian = jacobian[None] if jacobian.ndim == 2 else jacobian
        return self.by_point(jacobian.swapaxes(1, 2)).transpose(0, 2, 3, 1)  # np.moveaxis(., 1, 3)

    def jacobian_from_points(self, grouped: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`jacobian_by_point`: (B, P, 4, n) to J (B, m, n)."""
        envs, points, n = len(grouped), self.n_points, self.n_joints
        return grouped.reshape(envs, points, 2, 2, n).transpose(0, 2, 1, 3, 4).reshape(envs, 4 * points, n)

    def residuals(self, grouped: np.ndarray):
        """Linear (B, P, K, 4) and scaled epipolar (B, P, E) residuals, and the epipolar gradients (B, P, E, 4)."""
        linear, epipolar, parts = self._residuals(grouped)
        return linear, epipolar, self._gradient(parts)

    def _residuals(self, grouped: np.ndarray):
        """:meth:`residuals` without the gradients: what they are made from instead (:meth:`_gradient`).

        The LM needs the gradients of an iterate only to step from it, so not those of its last.
        """
        products = einsum("bprc,bkc->bpkr", grouped, self.joint_steps)  # (B, P, K, 4): G dq of each move
        linear = self._feature_steps_by_point - products
        if self._shared_moves:
            predicted = products
        else:
            predicted = einsum("bprc,bec->bper", grouped, self.epipolar_joint_steps)  # (B, P, E, 4)
        a, b = predicted[..., :2], predicted[..., 2:]
        de_db = self._by_f(a, self._block_t) + self._line2_by_point  # F22 a + line2
        epipolar = einsum("bper,bper->bpe", b, de_db) + einsum("bper,bper->bpe", self._line1_by_point, a)
        return linear, self.scale * epipolar, (predicted, de_db)

    def _gradient(self, parts) -> np.ndarray:
        """The scaled epipolar gradients (B, P, E, 4) from the parts :meth:`_residuals` returns."""
        predicted, de_db = parts
        b = predicted[..., 2:]
        gradient = np.concatenate([self._by_f(b, self.block) + self._line1_by_point, de_db], axis=-1)  # de/da, de/db
        return self._gradient_scale * gradient

    def cost(self, grouped: np.ndarray) -> np.ndarray:
        """Half the sum of squared residuals, per env and point (B, P)."""
        linear, epipolar, _ = self.residuals(grouped)
        return self._cost(linear, epipolar)

    def residual_vector(self, jacobian: np.ndarray) -> np.ndarray:
        """Every residual of a one-env problem as one vector (for checks against a generic solver)."""
        linear, epipolar, _ = self.residuals(self.jacobian_by_point(jacobian))
        return np.concatenate([linear.ravel(), epipolar.ravel()])

    def levenberg_marquardt(
        self,
        initial: np.ndarray,
        max_iterations: int,
        tolerance: float = 1e-6,
        damping: float = INITIAL_DAMPING,
        robust: tuple[str, float] | None = None,
    ) -> np.ndarray:
        """Minimise the cost from ``initial`` (B, m, n); returns the refined J (B, m, n).

        An env stops after ``max_iterations`` or when each of its points' cost changed by
        less than ``tolerance`` relatively in the last accepted step (the solution then moves
        by far less than the noise; the residuals are nearly linear, so this usually takes
        two); an env that has stopped keeps its estimate while the others go on, so a batch
        gives each env what it would get alone. ``damping`` is Marquardt's initial damping,
        relative to the diagonal of the Gauss-Newton matrix. ``robust`` = ``(loss,
        threshold)`` minimises the robust cost instead (see
        :class:`FundamentalMatrixEstimator`), with the IRLS weights of the current iterate in
        the Gauss-Newton matrix.
        """
        n = self.n_joints
        size = 4 * n
        grouped = self.jacobian_by_point(initial)
        envs, points = grouped.shape[:2]
        # The linear residuals' Gauss-Newton matrix is I_4 (x) dQ^T dQ for every point.
        linear_normal = einsum("rs,bij->brisj", np.eye(4), self.linear_normal).reshape(envs, 1, size, size)
        linear, epipolar, parts = self._residuals(grouped)
        cost = self._cost(linear, epipolar, robust)
        damping = np.full((envs, points), float(damping))
        done = np.zeros((envs, points), bool)  # points whose cost has stopped changing
        iterations = np.zeros(envs, int)
        counted = 0  # iterations made by the envs iterated on, not yet in `iterations`
        problem = self  # the problems of the envs still running (all of them until one stops)
        final = positions = None  # once an env has stopped: the batch's estimates, and the running envs' rows
        epipolar_steps = self.epipolar_joint_steps[:, None, :, None, :]
        for iteration in range(max_iterations):
            counted += 1
            # Rows of the residual Jacobian of the epipolar equations: c * outer(de/dG_row, dq).
            rows = (problem._gradient(parts)[..., :, None] * epipolar_steps).reshape(envs, points, -1, size)
            if robust is None:
                normal = rows.swapaxes(2, 3) @ rows
                normal += linear_normal
                descent = einsum("bpkr,bkc->bprc", linear, problem.joint_steps).reshape(envs, points, size)
                descent -= einsum("bpei,bpe->bpi", rows, epipolar)
            else:
                normal, descent = problem._weighted_normal(linear, epipolar, rows, robust)
            diagonal = einsum("...ii->...i", normal)  # a view: Marquardt's damping is added in place
            diagonal += damping[..., None] * np.maximum(diagonal, 1e-12)
            step = stacked_solve(normal, descent[..., None])[..., 0]
            trial = grouped + step.reshape(envs, points, 4, n)
            trial_linear, trial_epipolar, trial_parts = problem._residuals(trial)
            trial_cost = problem._cost(trial_linear, trial_epipolar, robust)
            better = trial_cost < cost
            if all_true(better):  # the common case: every point accepts its step
                grouped, linear, epipolar, parts = trial, trial_linear, trial_epipolar, trial_parts
                done |= cost - trial_cost <= tolerance * cost
                cost = trial_cost
                damping = damping * 0.1
            else:
                grouped = np.where(better[..., None, None], trial, grouped)
                linear = np.where(better[..., None, None], trial_linear, linear)
                epipolar = np.where(better[..., None], trial_epipolar, epipolar)
                accepted = better[..., None, None]
                parts = tuple(np.where(accepted, ours, theirs) for ours, theirs in zip(trial_parts, parts, strict=True))
                done |= better & (cost - trial_cost <= tolerance * cost)
                cost = np.where(better, trial_cost, cost)
                # Bounded so that a point rejecting step after step cannot overflow it.
                damping = np.where(better, damping * 0.1, np.minimum(damping * 10.0, 1e16))
            stopped = np.logical_and.reduce(done, axis=1)  # envs each of whose points' cost has stopped changing
            if iteration + 1 == max_iterations or not any_true(stopped):
                continue
            if positions is None:
                iterations += counted
            else:
                iterations[positions] += counted
            counted = 0
            if all_true(stopped):
                break
            # Iterate on the envs still running only (each env's problem is its own).
            if final is None:
                final, positions = grouped.copy(), np.arange(envs)
            else:
                final[positions] = grouped
            active = np.flatnonzero(~stopped)
            positions, problem = positions[active], problem._restricted(active)
            grouped, linear, epipolar = grouped[active], linear[active], epipolar[active]
            parts = tuple(part[active] for part in parts)
            linear_normal, cost, damping, done = linear_normal[active], cost[active], damping[active], done[active]
            epipolar_steps = problem.epipolar_joint_steps[:, None, :, None, :]
            envs = len(active)
        if positions is None:
            iterations += counted
        else:
            iterations[positions] += counted
        self.iterations = iterations
        if final is not None:
            final[positions] = grouped
            grouped = final
        return self.jacobian_from_points(grouped)

    def _restricted(self, envs: np.ndarray) -> EpipolarProblem:
        """The problems of the envs ``envs`` (indices) alone, every per-env array indexed: the LM's running envs."""
        part = copy.copy(self)
        for name in self._PER_ENV + (("block", "_block_t") if self.block.ndim == 3 else ()):  # F per env or not
            setattr(part, name, getattr(self, name)[envs])
        return part

    #: The attributes with a leading env axis (:meth:`_restricted`).
    _PER_ENV = (
        "joint_steps",
        "feature_steps",
        "_feature_steps_by_point",
        "epipolar_joint_steps",
        "line1",
        "line2",
        "_line1_by_point",
        "_line2_by_point",
        "scale",
        "_gradient_scale",
        "linear_normal",
    )

    def _weighted_normal(self, linear, epipolar, rows, robust):
        """Gauss-Newton matrices (B, P, 4n, 4n) and descents (B, P, 4n) with the IRLS weights of the residuals."""
        loss, threshold = robust
        n = self.n_joints
        envs, points = linear.shape[:2]
        linear_weights = loss_weights(linear, loss, threshold)  # (B, P, K, 4)
        epipolar_weights = loss_weights(epipolar / self.weight, loss, threshold)  # (B, P, E)
        blocks = einsum("bpkr,bki,bkj->bprij", linear_weights, self.joint_steps, self.joint_steps)
        normal = np.swapaxes(rows, 2, 3) @ (epipolar_weights[..., None] * rows)
        for row in range(4):
            normal[..., row * n : (row + 1) * n, row * n : (row + 1) * n] += blocks[:, :, row]
        descent = einsum("bpkr,bkc->bprc", linear_weights * linear, self.joint_steps).reshape(envs, points, 4 * n)
        descent = descent - einsum("bpei,bpe->bpi", rows, epipolar_weights * epipolar)
        return normal, descent

    def _cost(self, linear: np.ndarray, epipolar: np.ndarray, robust=None) -> np.ndarray:
        """Half the sum of squared residuals per env and point, from (B, P, K, 4) and (B, P, E); or the robust cost."""
        if robust is None:
            return 0.5 * (einsum("bpkr,bpkr->bp", linear, linear) + einsum("bpe,bpe->bp", epipolar, epipolar))
        loss, threshold = robust
        return loss_cost(linear, loss, threshold, axes=(2, 3)) + self.weight**2 * loss_cost(
            epipolar / self.weight, loss, threshold, axes=2
        )
