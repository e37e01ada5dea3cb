"""Unit tests of the Jacobian estimators, the move history and the registry, on synthetic moves."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

import agents
import vs_gym  # noqa: F401  (registers the environments)
from agents import history as history_module
from agents.estimators import (
    BroydenEstimator,
    FundamentalMatrixEstimator,
    KalmanEstimator,
    LastMovesEstimator,
    Move,
    RLSEstimator,
)
from agents.estimators.base import MIN_JOINT_STEP
from agents.estimators.fundmat import EpipolarProblem
from agents.history import MoveHistory, first_of_stable_sort
from agents.linalg import (
    all_finite,
    all_true,
    any_true,
    batched_safe_solve,
    einsum,
    safe_solve,
    stacked_singular_values,
    stacked_solve,
    stacked_svd,
)

M, N = 20, 3  # five points, three joints


def constant_jacobian(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 2.0, size=(M, N))


def moves_of(jacobian, joint_steps, start=None, noise=0.0, seed=0):
    """Moves along a path of joint steps for features s = s0 + J q (+ noise)."""
    rng = np.random.default_rng(seed)
    joints = np.zeros(N) if start is None else np.asarray(start, float)
    features = 300.0 + jacobian @ joints + noise * rng.normal(size=len(jacobian))
    moves = []
    for step in np.asarray(joint_steps, float):
        new_joints = joints + step
        new_features = 300.0 + jacobian @ new_joints + noise * rng.normal(size=len(jacobian))
        moves.append(Move.between(joints, features, new_joints, new_features))
        joints, features = new_joints, new_features
    return moves


def random_steps(count, seed=1):
    return np.random.default_rng(seed).normal(0.0, 1.0, size=(count, N))


# --- linear algebra ------------------------------------------------------------------------
def test_stacked_lapack_calls_are_numpys_to_the_bit_and_raise_as_numpy_does():
    """The shortcuts (LAPACK gufuncs, einsum's C function) against numpy's public functions: same bits, same errors."""
    rng = np.random.default_rng(11)
    for shape in [(1, 20, 3), (4, 10, 3), (2, 5, 12, 12), (3, 3, 7)]:
        stack = rng.normal(size=shape)[..., ::-1]  # a non-contiguous view too
        for ours, theirs in zip(stacked_svd(stack), np.linalg.svd(stack, full_matrices=False), strict=True):
            np.testing.assert_array_equal(ours, theirs)
        np.testing.assert_array_equal(stacked_singular_values(stack), np.linalg.svd(stack, compute_uv=False))
    grouped, steps = rng.normal(size=(3, 5, 4, 3)), rng.normal(size=(3, 10, 3))[:, ::2]
    np.testing.assert_array_equal(einsum("bprc,bkc->bpkr", grouped, steps), np.einsum("bprc,bkc->bpkr", grouped, steps))
    square, rhs = rng.normal(size=(2, 5, 12, 12)), rng.normal(size=(2, 5, 12, 1))
    np.testing.assert_array_equal(stacked_solve(square, rhs), np.linalg.solve(square, rhs))
    singular = square.copy()
    singular[1, 2] = 0.0
    with pytest.raises(np.linalg.LinAlgError, match="Singular matrix"):
        np.linalg.solve(singular, rhs)
    with pytest.raises(np.linalg.LinAlgError, match="Singular matrix"):
        stacked_solve(singular, rhs)


def test_all_finite_is_isfinite_all_and_never_warns():
    rng = np.random.default_rng(12)
    with np.errstate(invalid="raise"):  # inf - inf would raise here: the check never computes it
        for _ in range(300):
            values = rng.normal(size=(int(rng.integers(1, 4)), 6, 3)) * 10.0 ** rng.integers(-300, 150)
            flat = values.reshape(-1)
            for _ in range(int(rng.integers(0, 3))):
                flat[rng.integers(flat.size)] = rng.choice([np.nan, np.inf, -np.inf])
            assert all_finite(values) == bool(np.isfinite(values).all())
    # Beyond about 1e154 the sum of squares overflows: "maybe not finite", never a false "finite".
    assert not all_finite(np.array([1e200]))


def test_any_true_and_all_true_are_any_and_all():
    rng = np.random.default_rng(13)
    for shape in [(0,), (1,), (2,), (5, 3), (2, 4, 3)]:
        for _ in range(20):
            mask = rng.random(shape) < rng.choice([0.0, 0.5, 1.0])
            assert any_true(mask) == bool(mask.any()) and all_true(mask) == bool(mask.all())
            values = np.where(mask, rng.choice([np.nan, 1.0, -2.0]), 0.0)  # nonzero counts, as for any and all
            assert any_true(values) == bool(values.any()) and all_true(values) == bool(values.all())


def test_batched_safe_solve_is_the_pseudo_inverse_and_each_system_alone():
    """Each system of a batch against numpy.linalg.pinv, and to the bit against itself solved alone,
    whichever path the batch takes: all finite, a non-finite system, entries whose squares overflow."""
    rng = np.random.default_rng(14)
    matrices, rhs, prior = rng.normal(size=(4, 10, 3)), rng.normal(size=(4, 10, 2)), rng.normal(size=(4, 3, 2))
    matrices[1] *= 2.0**530  # finite, but its sum of squares overflows: the per-system path
    matrices[2, 3, 1] = np.nan  # not finite: NaN, the others unaffected
    matrices[3] = 0.0  # zero: the prior, or NaN without one
    for with_prior in (False, True):
        given = prior if with_prior else None
        solution = batched_safe_solve(matrices, rhs, prior=given)
        for env in range(4):
            alone = batched_safe_solve(
                matrices[env : env + 1], rhs[env : env + 1], prior=None if given is None else given[env : env + 1]
            )
            np.testing.assert_array_equal(solution[env], alone[0])
        for env in (0, 1):
            np.testing.assert_allclose(
                solution[env], np.linalg.pinv(matrices[env]) @ rhs[env], rtol=1e-9, atol=1e-12 if with_prior else 0.0
            )
        assert np.isnan(solution[2]).all()
        np.testing.assert_array_equal(solution[3], prior[3] if with_prior else np.full((3, 2), np.nan))


def test_safe_solve_keeps_prior_in_undetermined_directions():
    rng = np.random.default_rng(3)
    truth = rng.normal(size=(N, 4))
    direction = np.array([1.0, 2.0, -1.0])
    matrix = np.outer(rng.normal(size=6), direction)  # every row along one direction: rank 1
    prior = rng.normal(size=(N, 4))
    solution = safe_solve(matrix, matrix @ truth, prior=prior)
    unit = direction / np.linalg.norm(direction)
    # Along the excited direction the data decides; orthogonally the prior is kept.
    np.testing.assert_allclose(unit @ solution, unit @ truth, atol=1e-10)
    projector = np.eye(N) - np.outer(unit, unit)
    np.testing.assert_allclose(projector @ solution, projector @ prior, atol=1e-10)
    # Well determined: the prior has no effect.
    full = rng.normal(size=(8, N))
    np.testing.assert_allclose(safe_solve(full, full @ truth, prior=prior), truth, atol=1e-10)
    assert safe_solve(np.full((3, 3), np.nan), np.ones(3)) is None


# --- reliability (eqs. 12-14) --------------------------------------------------------------
def test_reliability_factors_match_hand_computed_values():
    history = MoveHistory(feature_error=2.0, reliable_increment=10.0, min_distance=0.05)
    # Move 1: q (0,0,0) -> (1,0,0), ds = (3, 4): ||ds|| = 5, Factor1 = 1 / (1 + |5 - 10| / 2) = 1/3.5.
    assert history.add(Move.between([0, 0, 0], [0.0, 0.0], [1, 0, 0], [3.0, 4.0]))
    # Move 2: (1,0,0) -> (1,2,0), ds = (6, 8): ||ds|| = 10, Factor1 = 1.
    assert history.add(Move.between([1, 0, 0], [3.0, 4.0], [1, 2, 0], [9.0, 12.0]))
    # Move 3: too short to store.
    assert not history.add(Move.between([1, 2, 0], [9.0, 12.0], [1, 2, 0.0001], [9.1, 12.0]))
    # Move 4: (1,2,0) -> (1,2,2), ds = (0, 16): Factor1 = 1 / (1 + 6 / 2) = 0.25.
    assert history.add(Move.between([1, 2, 0], [9.0, 12.0], [1, 2, 2], [9.0, 28.0]))
    assert len(history) == 3
    np.testing.assert_allclose(history.factor1[0], [1 / 3.5, 1.0, 0.25])
    current = np.array([1.0, 2.0, 1.0])  # the mid point of move 4
    # Mid points (0.5,0,0), (1,1,0), (1,2,1): distances sqrt(0.25+4+1), sqrt(2), 0 -> floor 0.05.
    expected_factor2 = [math.sqrt(5.25), math.sqrt(2.0), 0.05]
    np.testing.assert_allclose(history.factor2(current)[0], expected_factor2)
    expected = np.array([1 / 3.5, 1.0, 0.25]) / expected_factor2
    np.testing.assert_allclose(history.reliability(current)[0], expected)
    np.testing.assert_array_equal(history.most_reliable(2, current)[0], np.argsort(-expected)[:2])
    np.testing.assert_array_equal(history.most_reliable(5, current, among_last=2)[0], [2, 1, -1, -1, -1])
    np.testing.assert_array_equal(history.last(2)[0], [1, 2])
    np.testing.assert_array_equal(history.last(4)[0], [-1, 0, 1, 2])  # -1: fewer moves than asked for


@pytest.mark.parametrize("rows", [1, 4])
def test_first_of_stable_sort_is_the_head_of_a_stable_argsort(rows):
    """The partition-based selection against numpy's stable sort, with ties, infinities and short rows."""
    rng = np.random.default_rng(rows)
    for trial in range(400):
        width, count = int(rng.integers(1, 60)), int(rng.integers(1, 14))
        if trial % 3:
            keys = rng.integers(0, 4, size=(rows, width)).astype(float)  # many ties
            keys[rng.random((rows, width)) < 0.2] = np.inf  # the padding of envs with fewer moves
        else:
            keys = -rng.random((rows, width))
        expected = np.argsort(keys, axis=1, kind="stable")[:, :count]
        np.testing.assert_array_equal(first_of_stable_sort(keys, count), expected)


@pytest.mark.parametrize("rows", [1, 3])
def test_first_of_stable_sort_with_a_probe_is_the_head_of_a_stable_argsort(rows):
    """Whatever the probe (the answer, near it, random, repeated or out-of-range columns), the same selection."""
    rng = np.random.default_rng(20 + rows)
    used = 0
    for trial in range(600):
        width, count = int(rng.integers(20, 300)), int(rng.integers(1, 12))
        if trial % 2:
            keys = rng.integers(0, 40, size=(rows, width)).astype(float)  # ties
            keys[rng.random((rows, width)) < 0.1] = rng.choice([np.inf, -np.inf])
        else:
            keys = -rng.random((rows, width))
        expected = np.argsort(keys, axis=1, kind="stable")[:, :count]
        kind = trial % 4
        if kind == 0:  # the answer itself
            probe = expected.copy()
        elif kind == 1:  # the answer with a few columns replaced
            probe = np.where(rng.random(expected.shape) < 0.3, rng.integers(0, width, expected.shape), expected)
        elif kind == 2:  # anything, repeated columns included
            probe = rng.integers(0, width, size=(rows, count))
        else:  # out of range, as -1 for missing moves
            probe = np.where(rng.random(expected.shape) < 0.5, -1, expected + width)
        used += history_module._first_below_probe(keys, count, probe) is not None
        np.testing.assert_array_equal(first_of_stable_sort(keys, count, probe), expected)
    assert used > 100  # the probe path was taken, not only the partition


def test_most_reliable_read_from_the_buffer_is_the_selection_over_gathered_moves():
    """Reliabilities read from the buffer select what the general path (gather the candidates, sort) selects."""
    rng = np.random.default_rng(5)
    history, single = MoveHistory(), MoveHistory()  # three envs; a single env (env 0's moves)
    history.resize(3)
    for step in range(40):
        joints = rng.normal(0.0, 2.0, size=(3, N))
        move = Move.between(joints, rng.normal(size=(3, M)), joints + rng.normal(size=(3, N)), rng.normal(size=(3, M)))
        envs = np.array([0, 1, 2]) if step % 4 else np.array([0, 2])  # env 1 stores fewer moves
        history.add(move.rows(envs), envs)
        single.add(move.rows(np.array([0])))
        current = rng.normal(0.0, 2.0, size=(3, N))
        for count, among_last in ((3, None), (10, None), (50, None), (3, 10), (10, 12)):
            for envs in (None, np.array([1]), np.array([2, 0]), np.array([0])):
                rows = slice(None) if envs is None else envs
                candidates = history._all(envs) if among_last is None else history.last(among_last, envs)
                padding = max(count - candidates.shape[1], 0)
                candidates = np.concatenate([candidates, np.full((len(candidates), padding), -1)], axis=1)
                reliability = np.where(candidates >= 0, history.reliability(current[rows], candidates, envs), -np.inf)
                order = np.argsort(-reliability, axis=1, kind="stable")[:, :count]
                expected = np.take_along_axis(candidates, order, axis=1)
                selected = history.most_reliable(count, current[rows], among_last, envs=envs)
                np.testing.assert_array_equal(selected, expected)
                if envs is not None and list(envs) == [0]:
                    np.testing.assert_array_equal(single.most_reliable(count, current[:1], among_last), expected)


def test_most_reliable_along_a_slow_path_is_the_stable_sort_of_every_move():
    """Joints that move little from step to step (the last choice a good probe): the selection of a stable sort."""
    rng = np.random.default_rng(6)
    history = MoveHistory()
    history.resize(2)
    joints = np.zeros((2, N))
    for step in range(400):
        after = joints + rng.normal(0.0, 0.3, size=(2, N))
        history.add(Move.between(joints, rng.normal(size=(2, M)), after, rng.normal(size=(2, M))))
        joints = after
        if step < 10:  # fewer moves than the selection: padded, as tested above
            continue
        envs = None if step % 5 else np.array([1])
        rows = slice(None) if envs is None else envs
        candidates = history._all(envs)
        reliability = np.where(candidates >= 0, history.reliability(joints[rows], candidates, envs), -np.inf)
        expected = np.take_along_axis(candidates, np.argsort(-reliability, axis=1, kind="stable")[:, :10], axis=1)
        np.testing.assert_array_equal(history.most_reliable(10, joints[rows], envs=envs), expected)


def test_history_grows_beyond_its_initial_capacity():
    history = MoveHistory()
    jacobian = constant_jacobian()
    moves = moves_of(jacobian, random_steps(150))
    for move in moves:
        history.add(move)
    assert len(history) == 150
    np.testing.assert_allclose(history.joint_steps[0], [move.joint_step for move in moves])
    np.testing.assert_allclose(history.features_before[0], [move.features_before for move in moves])


@pytest.mark.parametrize("option", ["feature_error", "reliable_increment", "min_distance"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, "1"])
def test_history_rejects_bad_parameters(option, value):
    with pytest.raises(ValueError, match=option):
        MoveHistory(**{option: value})


# --- the last-moves family -----------------------------------------------------------------
def test_3last_recovers_a_constant_jacobian_from_three_independent_moves():
    jacobian = constant_jacobian()
    estimator = LastMovesEstimator(n_moves=3)
    estimator.initialize(np.zeros((M, N)), [])
    for move in moves_of(jacobian, [[1.0, 0.2, 0.0], [0.0, 1.0, 0.3], [0.4, 0.0, -1.0]]):
        estimator.update(move)
    np.testing.assert_allclose(estimator.J[0], jacobian, atol=1e-10)


def test_3last_uses_only_the_last_three_moves():
    old, new = constant_jacobian(0), constant_jacobian(1)
    estimator = agents.make("3LAST", joint_step_limit=[6, 3, 4]).make_estimator()
    estimator.initialize(old, moves_of(old, np.eye(3)))
    for move in moves_of(old, random_steps(5)) + moves_of(new, random_steps(3, seed=2)):
        estimator.update(move)
    np.testing.assert_allclose(estimator.J[0], new, atol=1e-10)


def test_10lastw_weights_rows_by_reliability():
    rng = np.random.default_rng(4)
    jacobian = constant_jacobian()
    moves = moves_of(jacobian, random_steps(12), noise=0.5)
    estimator = agents.make("10LASTW", joint_step_limit=[6, 3, 4]).make_estimator()
    estimator.initialize(rng.normal(size=(M, N)), moves[:2])
    for move in moves[2:]:
        estimator.update(move)
    # Independent weighted least squares over the last ten moves.
    last = moves[-10:]
    current = last[-1].joints_after
    factor1 = np.array([1 / (1 + abs(np.linalg.norm(m.feature_step) - 20.0) / 1.0) for m in last])
    factor2 = np.array([max(np.linalg.norm(current - (m.joints_before + m.joints_after) / 2), 0.01) for m in last])
    weights = factor1 / factor2
    dq = np.array([m.joint_step for m in last]) * weights[:, None]
    ds = np.array([m.feature_step for m in last]) * weights[:, None]
    np.testing.assert_allclose(estimator.J[0], np.linalg.lstsq(dq, ds, rcond=None)[0].T, atol=1e-8)


def test_10rel_solves_over_the_ten_most_reliable_moves():
    jacobian = constant_jacobian()
    moves = moves_of(jacobian, random_steps(25), noise=0.5)
    estimator = agents.make("10+REL", joint_step_limit=[6, 3, 4]).make_estimator()
    estimator.initialize(np.zeros((M, N)), moves[:3])
    for move in moves[3:]:
        estimator.update(move)
    current = moves[-1].joints_after
    reliability = [
        (1 / (1 + abs(np.linalg.norm(m.feature_step) - 20.0)))
        / np.linalg.norm(current - (m.joints_before + m.joints_after) / 2)
        for m in moves
    ]
    chosen = [moves[i] for i in np.argsort(reliability)[-10:]]
    dq = np.array([m.joint_step for m in chosen])
    ds = np.array([m.feature_step for m in chosen])
    np.testing.assert_allclose(estimator.J[0], np.linalg.lstsq(dq, ds, rcond=None)[0].T, atol=1e-8)


# --- Broyden -------------------------------------------------------------------------------
def test_broyden_satisfies_the_secant_condition_after_each_update():
    jacobian = constant_jacobian()
    estimator = BroydenEstimator(alpha=1.0)
    estimator.initialize(np.zeros((M, N)), [])
    for move in moves_of(jacobian, random_steps(6), noise=0.3):
        estimator.update(move)
        np.testing.assert_allclose(estimator.J[0] @ move.joint_step, move.feature_step, atol=1e-10)


def test_broyden_alpha_scales_the_correction():
    jacobian, start = constant_jacobian(0), constant_jacobian(1)
    (move,) = moves_of(jacobian, random_steps(1))
    estimator = BroydenEstimator(alpha=0.25)
    estimator.initialize(start, [])
    estimator.update(move)
    before = start @ move.joint_step - move.feature_step
    after = estimator.J[0] @ move.joint_step - move.feature_step
    np.testing.assert_allclose(after, 0.75 * before, atol=1e-10)
    # Orthogonal to the move, J does not change (rank-one update).
    orthogonal = np.linalg.svd(move.joint_step[None])[2][1]
    np.testing.assert_allclose(estimator.J[0] @ orthogonal, start @ orthogonal, atol=1e-10)


# --- RLS -----------------------------------------------------------------------------------
def test_rls_without_forgetting_equals_batch_least_squares():
    jacobian = constant_jacobian()
    # Exploratory moves as the agent makes them: each joint alone (P_0 = (dQ^T dQ)^-1 well below the bound).
    moves = moves_of(jacobian, np.vstack([np.diag([1.5, 0.75, 1.0]), random_steps(12)]), noise=0.5)
    exploration, rest = moves[:3], moves[3:]
    estimator = RLSEstimator(forgetting_factor=1.0)
    estimator.initialize(agents.base.Exploration.initial_jacobian(exploration), exploration)
    for count, move in enumerate(rest, start=4):
        estimator.update(move)
        dq = np.array([m.joint_step for m in moves[:count]])
        ds = np.array([m.feature_step for m in moves[:count]])
        np.testing.assert_allclose(estimator.J[0], np.linalg.lstsq(dq, ds, rcond=None)[0].T, atol=1e-8)


@pytest.mark.parametrize("forgetting_factor", [1.0, 0.9])
def test_rls_equals_the_discounted_regularised_batch_solution(forgetting_factor):
    # Minimising lam^k tr((J - J0) P0^-1 (J - J0)^T) + sum_i lam^(k-i) ||ds_i - J dq_i||^2 gives
    # J_k = (lam^k J0 P0^-1 + sum lam^(k-i) ds_i dq_i^T) (lam^k P0^-1 + sum lam^(k-i) dq_i dq_i^T)^-1.
    jacobian, start = constant_jacobian(0), constant_jacobian(1)
    p0 = 2.0
    moves = moves_of(jacobian, random_steps(12), noise=0.5)
    estimator = RLSEstimator(forgetting_factor, initial_covariance=p0, max_covariance=1e12)
    estimator.initialize(start, [])
    for k in range(1, len(moves) + 1):
        estimator.update(moves[k - 1])
        discount = forgetting_factor ** np.arange(k - 1, -1, -1)
        dq = np.array([m.joint_step for m in moves[:k]])
        ds = np.array([m.feature_step for m in moves[:k]])
        information = forgetting_factor**k * np.eye(N) / p0 + (dq * discount[:, None]).T @ dq
        cross = forgetting_factor**k * start / p0 + (ds * discount[:, None]).T @ dq
        np.testing.assert_allclose(estimator.J[0], np.linalg.solve(information, cross.T).T, atol=1e-8)
        np.testing.assert_allclose(estimator.P[0], np.linalg.inv(information), rtol=1e-8)


def test_rls_covariance_does_not_wind_up_on_moves_in_one_direction():
    jacobian = constant_jacobian()
    direction = np.array([1.0, 0.5, 0.0])
    moves = moves_of(jacobian, np.tile(direction, (300, 1)), noise=0.5)
    estimator = RLSEstimator(forgetting_factor=0.9, max_covariance=50.0)
    estimator.initialize(jacobian, moves_of(jacobian, np.eye(3)))
    for move in moves:
        estimator.update(move)
    assert np.linalg.eigvalsh(estimator.P[0]).max() <= 50.0 + 1e-9
    assert np.isfinite(estimator.J[0]).all()


# --- Kalman --------------------------------------------------------------------------------
def test_kalman_matches_a_plain_matrix_kalman_filter_step_by_step():
    rng = np.random.default_rng(7)
    jacobian = constant_jacobian()
    sigma, process, initial = 0.5, 1e-3, 0.7
    estimator = KalmanEstimator(feature_noise_std=sigma, process_noise=process, initial_covariance=initial)
    start = jacobian + rng.normal(0.0, 0.5, size=(M, N))
    estimator.initialize(start, [])
    x = start.reshape(-1).copy()  # rows of J concatenated
    P = initial * np.eye(M * N)
    R_eta, R_upsilon = process * np.eye(M * N), 2 * sigma**2 * np.eye(M)
    for move in moves_of(jacobian, random_steps(8), noise=sigma):
        C = scipy.linalg.block_diag(*([move.joint_step[None, :]] * M))  # (m, mn)
        P_minus = P + R_eta
        K = P_minus @ C.T @ np.linalg.inv(C @ P_minus @ C.T + R_upsilon)
        P = (np.eye(M * N) - K @ C) @ P_minus
        x = x + K @ (move.feature_step - C @ x)
        estimator.update(move)
        np.testing.assert_allclose(estimator.gain_matrix()[0], K, atol=1e-10)
        np.testing.assert_allclose(estimator.covariance_matrix()[0], P, atol=1e-10)
        np.testing.assert_allclose(estimator.x[0], x, atol=1e-9)
        np.testing.assert_allclose(estimator.J[0], x.reshape(M, N), atol=1e-9)


def test_kalman_accepts_full_covariance_matrices():
    rng = np.random.default_rng(8)
    root = rng.normal(size=(M, M))
    measurement = root @ root.T / M + 0.1 * np.eye(M)
    estimator = KalmanEstimator(measurement_noise=measurement, process_noise=np.eye(M * N) * 1e-4)
    estimator.initialize(constant_jacobian(), [])
    np.testing.assert_allclose(estimator.R_upsilon, measurement)
    estimator.update(moves_of(constant_jacobian(1), random_steps(1))[0])
    assert np.isfinite(estimator.J[0]).all()
    with pytest.raises(ValueError, match="measurement_noise"):
        bad = KalmanEstimator(measurement_noise=-np.eye(M))
        bad.initialize(constant_jacobian(), [])


# --- FUNDMAT -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rig_and_moves():
    """Noisy moves of the simulated rig around one pose, with the calibrated F."""
    env = gym.make("vs_gym/StereoTracking-v0", n_trajectories=1, noise_std=0.5)
    unwrapped = env.unwrapped
    unwrapped.reset(seed=0)
    fundamental = unwrapped.calibrate(seed=3).fundamental_matrix
    rig = unwrapped.rig
    rng = np.random.default_rng(11)
    start = np.array([5.0, 2.0, -4.0])
    joints = [start]
    for _ in range(24):
        joints.append(joints[-1] + rng.normal(0.0, 1.0, size=3))
    features = [rig.features(q) + rng.normal(0.0, 0.5, size=rig.n_features) for q in joints]
    moves = [Move.between(joints[i], features[i], joints[i + 1], features[i + 1]) for i in range(len(joints) - 1)]
    return rig, fundamental, moves, joints[-1]


def run_estimator(estimator, moves):
    estimator.initialize(agents.base.Exploration.initial_jacobian(moves[:3]), moves[:3])
    for move in moves[3:]:
        estimator.update(move)
    return estimator.J[0]


def epipolar_distance_of_prediction(rig, fundamental, jacobian, joints, rng):
    """Mean point-to-epipolar-line distance (px) of features predicted with J for random moves."""
    features = rig.features(joints)
    distances = []
    for _ in range(20):
        predicted = (features + jacobian @ rng.normal(0.0, 1.5, size=3)).reshape(2, -1, 2)
        distances.append(vs_gym.cameras.epipolar_distances(fundamental, predicted[0], predicted[1]))
    return float(np.mean(distances))


def test_fundmat_without_epipolar_equations_is_10rel(rig_and_moves):
    _, fundamental, moves, _ = rig_and_moves
    plain = run_estimator(agents.make("10+REL", joint_step_limit=[6, 3, 4]).make_estimator(), moves)
    fundmat = agents.make("FUNDMAT", joint_step_limit=[6, 3, 4], fundamental_matrix=fundamental, epipolar_weight=0)
    np.testing.assert_allclose(run_estimator(fundmat.make_estimator(), moves), plain, atol=1e-12)


@pytest.mark.parametrize("residual", ["distance", "algebraic"])
def test_fundmat_satisfies_the_epipolar_constraint_better_than_10rel(rig_and_moves, residual):
    rig, fundamental, moves, joints = rig_and_moves
    weight = 3.0 if residual == "distance" else 50.0
    plain = run_estimator(agents.make("10+REL", joint_step_limit=[6, 3, 4]).make_estimator(), moves)
    fundmat = run_estimator(
        FundamentalMatrixEstimator(fundamental, epipolar_weight=weight, epipolar_residual=residual), moves
    )
    true_fundamental = rig.fundamental_matrix
    plain_distance = epipolar_distance_of_prediction(rig, true_fundamental, plain, joints, np.random.default_rng(0))
    fundmat_distance = epipolar_distance_of_prediction(rig, true_fundamental, fundmat, joints, np.random.default_rng(0))
    assert fundmat_distance < 0.5 * plain_distance
    # And the estimate is no worse than 10+REL's against the true Jacobian.
    true = rig.jacobian(joints)
    assert np.linalg.norm(fundmat - true) < np.linalg.norm(plain - true)


@pytest.mark.parametrize("epipolar_moves", ["selected", "last"])
def test_fundmat_levenberg_marquardt_reaches_scipys_minimum(rig_and_moves, epipolar_moves):
    """Our batched LM with the analytic Jacobian against MINPACK's LM with finite differences."""
    _, fundamental, moves, _ = rig_and_moves
    estimator = FundamentalMatrixEstimator(
        fundamental, epipolar_weight=3.0, epipolar_moves=epipolar_moves, max_iterations=50
    )
    run_estimator(estimator, moves[:-1])
    linear_estimator = agents.make("10+REL", joint_step_limit=[6, 3, 4]).make_estimator()
    run_estimator(linear_estimator, moves[:-1])
    estimator.update(moves[-1])
    linear_estimator.update(moves[-1])
    history = estimator.history
    indices = estimator.selected(moves[-1].joints_after[None])
    epipolar = indices if epipolar_moves == "selected" else np.array([[len(history) - 1]])
    problem = EpipolarProblem(
        fundamental,
        history.gather("joint_steps", indices)[0],
        history.gather("feature_steps", indices)[0],
        history.gather("joint_steps", epipolar)[0],
        history.gather("features_before", epipolar)[0],
        3.0,
        True,
    )
    reference = scipy.optimize.least_squares(
        lambda x: problem.residual_vector(x.reshape(M, N)),
        linear_estimator.J[0].ravel(),
        method="lm",
        xtol=1e-14,
        ftol=1e-14,
    )
    np.testing.assert_allclose(estimator.J[0], reference.x.reshape(M, N), atol=1e-6)


def test_epipolar_problem_cost_gradient_matches_finite_differences(rig_and_moves):
    _, fundamental, moves, _ = rig_and_moves
    dq = np.array([m.joint_step for m in moves[:10]])
    ds = np.array([m.feature_step for m in moves[:10]])
    before = np.array([m.features_before for m in moves[:10]])
    problem = EpipolarProblem(fundamental, dq, ds, dq, before, 2.0, True)
    jacobian = np.linalg.lstsq(dq, ds, rcond=None)[0].T + 0.1
    # The analytic gradient of e (P, E, 4) times dq is the residual Jacobian; compare with central differences.
    _, _, gradient = problem.residuals(problem.jacobian_by_point(jacobian))
    analytic = np.einsum("per,ec->perc", gradient[0], dq)  # d(scaled e_pe) / d G_p[r, c]
    grouped = problem.jacobian_by_point(jacobian)[0]
    step = 1e-6
    for point, row, column in [(0, 0, 0), (2, 1, 2), (4, 3, 1), (1, 2, 0)]:
        plus, minus = grouped.copy(), grouped.copy()
        plus[point, row, column] += step
        minus[point, row, column] -= step
        numeric = (problem.residuals(plus[None])[1][0, point] - problem.residuals(minus[None])[1][0, point]) / (
            2 * step
        )
        np.testing.assert_allclose(analytic[point, :, row, column], numeric, rtol=1e-6, atol=1e-9)


def test_epipolar_problem_with_the_moves_of_eq_2_as_those_of_eq_20_matches_separate_arrays(rig_and_moves):
    """The one-product path (eq. 20 on the moves of eq. 2, FUNDMAT's default) against separate copies."""
    _, fundamental, moves, _ = rig_and_moves
    dq = np.array([m.joint_step for m in moves[:10]])[None]
    ds = np.array([m.feature_step for m in moves[:10]])[None]
    before = np.array([m.features_before for m in moves[:10]])[None]
    start = np.swapaxes(np.linalg.lstsq(dq[0], ds[0], rcond=None)[0], 0, 1)[None] + 0.05
    shared = EpipolarProblem(fundamental, dq, ds, dq, before, 3.0, True)
    separate = EpipolarProblem(fundamental, dq, ds, np.asfortranarray(dq), before, 3.0, True)
    assert shared._shared_moves and not separate._shared_moves
    for one, other in zip(
        shared.residuals(shared.jacobian_by_point(start)),
        separate.residuals(separate.jacobian_by_point(start)),
        strict=True,
    ):
        np.testing.assert_allclose(one, other, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        shared.levenberg_marquardt(start, 4), separate.levenberg_marquardt(start, 4), rtol=1e-12, atol=1e-12
    )


@pytest.mark.parametrize("fundamental_per_env", [False, True])
def test_epipolar_problem_batch_iterates_each_env_as_alone(rig_and_moves, fundamental_per_env):
    """A batch whose envs stop after different iterations gives each env its single-env LM (and count)."""
    _, fundamental, moves, _ = rig_and_moves
    rng = np.random.default_rng(2)
    singles, starts, problems, fundamentals = [], [], [], []
    for offset, away in zip(range(0, 12, 2), (0.0, 1e-3, 0.05, 0.3, 1.0, 3.0), strict=True):
        chosen = moves[offset : offset + 10]
        dq = np.array([m.joint_step for m in chosen])
        ds = np.array([m.feature_step for m in chosen])
        before = np.array([m.features_before for m in chosen])
        start = np.linalg.lstsq(dq, ds, rcond=None)[0].T + away  # from the linear solution or far from it
        own = fundamental * (1.0 + 0.01 * rng.normal(size=(3, 3))) if fundamental_per_env else fundamental
        problem = EpipolarProblem(own, dq, ds, dq, before, 3.0, True)
        singles.append((problem.levenberg_marquardt(start, 8, tolerance=1e-9)[0], int(problem.iterations[0])))
        problems.append((dq, ds, before))
        starts.append(start)
        fundamentals.append(own)
    dq, ds, before = (np.stack(parts) for parts in zip(*problems, strict=True))
    batch_fundamental = np.stack(fundamentals) if fundamental_per_env else fundamental
    batch = EpipolarProblem(batch_fundamental, dq, ds, dq, before, 3.0, True)
    estimates = batch.levenberg_marquardt(np.stack(starts), 8, tolerance=1e-9)
    assert len({iterations for _, iterations in singles}) > 1  # the envs stop at different iterations
    for env, (estimate, iterations) in enumerate(singles):
        np.testing.assert_allclose(estimates[env], estimate, rtol=1e-12, atol=1e-12)
        assert batch.iterations[env] == iterations


def test_fundmat_requires_a_fundamental_matrix():
    with pytest.raises(ValueError, match="fundamental_matrix"):
        agents.make("FUNDMAT", joint_step_limit=[6, 3, 4])
    with pytest.raises(ValueError, match="fundamental_matrix"):
        FundamentalMatrixEstimator(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="epipolar_residual"):
        FundamentalMatrixEstimator(np.eye(3), epipolar_residual="sampson")


# --- numerical safety ----------------------------------------------------------------------
#: F of a rectified pair (x2^T F x1 = v1 - v2): corresponding points share their image row.
RECTIFIED = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def rectified_jacobian(seed: int = 0) -> np.ndarray:
    """A constant J consistent with :data:`RECTIFIED`: each point's v rows equal in both cameras."""
    jacobian = constant_jacobian(seed)
    jacobian[M // 2 + 1 :: 2] = jacobian[1 : M // 2 : 2]
    return jacobian


def estimator_of(name):
    options = {"fundamental_matrix": RECTIFIED, "jacobian_source": rectified_jacobian}
    valid = agents.estimator_options(name)
    agent = agents.make(name, joint_step_limit=[6, 3, 4], **{k: v for k, v in options.items() if k in valid})
    return agent.make_estimator()


@pytest.mark.parametrize("name", agents.available())
def test_repeated_moves_in_one_direction_give_a_finite_bounded_estimate(name):
    jacobian = rectified_jacobian()
    estimator = estimator_of(name)
    estimator.initialize(jacobian, moves_of(jacobian, np.eye(3)))
    for move in moves_of(jacobian, np.tile([0.7, 0.7, 0.0], (40, 1)), start=[3, 3, 3], noise=0.5):
        estimator.update(move)
        assert np.isfinite(estimator.J[0]).all()
    # Along the unexcited direction the estimate stays near the truth (no wild value).
    assert np.linalg.norm(estimator.J[0] @ np.array([0.0, 0.0, 1.0]) - jacobian[:, 2]) < 2.0


@pytest.mark.parametrize("name", [n for n in agents.available() if n != "ORACLE"])
def test_tiny_moves_leave_the_estimate_unchanged(name):
    jacobian = constant_jacobian()
    estimator = estimator_of(name)
    estimator.initialize(jacobian, moves_of(jacobian, np.eye(3)))
    before = estimator.J[0].copy()
    (move,) = moves_of(jacobian, [[0.1 * MIN_JOINT_STEP, 0.0, 0.0]], noise=0.5)
    estimator.update(move)
    np.testing.assert_array_equal(estimator.J[0], before)


# --- the registry and bad input ------------------------------------------------------------
def test_available_lists_the_paper_order_then_fixed_and_oracle():
    assert agents.available() == [
        "3LAST",
        "3+REL",
        "10LASTW",
        "10+REL",
        "FUNDMAT",
        "BROYDEN",
        "RLS",
        "KALMAN",
        "FIXED",
        "10+REL-R",
        "10+REL-HUBER",
        "FUNDMAT-HUBER",
        "RANSAC",
        "MCKF",
        "KALMAN-RG",
        "KALMAN-RGF",
        "ORACLE",
    ]


def test_unknown_agent_or_option_is_a_value_error_listing_the_valid_ones():
    with pytest.raises(ValueError, match="10\\+REL"):
        agents.make("11LAST", joint_step_limit=[6, 3, 4])
    with pytest.raises(ValueError, match="forgetting_factor"):
        agents.make("RLS", joint_step_limit=[6, 3, 4], lambda_=0.9)


@pytest.mark.parametrize(
    ("name", "option", "value"),
    [
        ("RLS", "forgetting_factor", 0.0),
        ("RLS", "forgetting_factor", 1.5),
        ("BROYDEN", "alpha", 0.0),
        ("BROYDEN", "alpha", 2.0),
        ("KALMAN", "feature_noise_std", -0.1),
        ("KALMAN", "process_noise", -1.0),
        ("10+REL", "feature_error", 0.0),
    ],
)
def test_estimators_validate_their_parameters(name, option, value):
    with pytest.raises(ValueError, match=option):
        agents.make(name, joint_step_limit=[6, 3, 4], **{option: value})


def test_user_options_reach_the_estimator():
    agent = agents.make("RLS", joint_step_limit=[6, 3, 4], forgetting_factor=0.95)
    assert agent.make_estimator().forgetting_factor == 0.95
    estimator = agents.make("KALMAN", joint_step_limit=[6, 3, 4], feature_noise_std=0.5).make_estimator()
    estimator.initialize(constant_jacobian(), [])
    np.testing.assert_allclose(estimator.R_upsilon, 0.5 * np.eye(M))
