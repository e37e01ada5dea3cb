"""The agent's context, the registry of factories and the per-controller state of ServoAgent.

What an agent knows comes from :class:`agents.AgentContext` only; ORACLE's channel is live; every
env of a batch (and every episode) has its own estimator and law; a non-finite update restores
the estimator's whole state.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest

import agents
import vs_gym  # noqa: F401  (registers the environments)
from agents import registry
from agents.base import Exploration
from agents.estimators import KalmanEstimator, LastMovesEstimator, Move, RLSEstimator
from agents.linalg import safe_solve
from vs_gym.calibration import CalibrationResult
from vs_gym.metrics import EpisodeRecorder, index_0

LIMIT = np.array([6.0, 3.0, 4.0])


TRACKING_ID = "vs_gym/StereoTracking-v0"


def tracking_env(**options):
    return gym.make("vs_gym/StereoTracking-v0", n_points=5, **{"n_trajectories": 4, **options})


class Guard:
    """Stands in for ground truth an agent must not read: any attribute access raises."""

    def __init__(self, what: str):
        object.__setattr__(self, "_what", what)

    def __getattr__(self, name):
        raise AssertionError(f"agent construction read {self._what}.{name}")

    def __call__(self, *args, **kwargs):
        raise AssertionError(f"agent construction called {self._what}")


# --- ORACLE is live -------------------------------------------------------------------------
@pytest.mark.parametrize("form", ["env", "explicit"])
def test_oracle_uses_the_live_true_jacobian_at_every_step(form):
    env = tracking_env(noise_std=0.5)
    if form == "env":
        agent = agents.make("ORACLE", env=env)
    else:
        unwrapped = env.unwrapped
        agent = agents.make(
            "ORACLE", joint_step_limit=unwrapped.joint_step_limit, jacobian_source=unwrapped.true_jacobian
        )
    assert agent.privileged and agents.is_privileged("ORACLE")
    observation, _ = env.reset(seed=0)
    start_pose = env.unwrapped.joints
    start = True
    compared = 0
    for _ in range(100):
        action, _ = agent.predict(observation, episode_start=np.array([start]))
        start = False
        (used,) = agent.jacobian_estimates()
        if used is not None:  # after the three exploratory moves
            np.testing.assert_array_equal(used, env.unwrapped.true_jacobian())
            compared += 1
        observation, *_ = env.step(action)
    assert compared >= 95
    # The stage travelled far over 100 steps: a frozen copy of the rig would be far off.
    assert np.abs(env.unwrapped.joints - start_pose).max() > 5.0


def test_oracle_without_its_channel_is_one_clear_error():
    with pytest.raises(ValueError, match="privileged.*env=env"):
        agents.make("ORACLE", joint_step_limit=LIMIT)
    context = agents.AgentContext(joint_step_limit=LIMIT)
    with pytest.raises(ValueError, match="true-Jacobian channel"):
        agents.make("ORACLE", context=context)


def test_a_privileged_agent_refuses_a_batch():
    agent = agents.make("ORACLE", joint_step_limit=LIMIT, jacobian_source=lambda: np.ones((4, 3)))
    batch = {"features": np.zeros((2, 4)), "joints": np.zeros((2, 3)), "desired": np.zeros((2, 4))}
    with pytest.raises(ValueError, match="batch of 2"):
        agent.predict(batch)


# --- the context ---------------------------------------------------------------------------
def test_agents_see_only_the_calibration_and_the_noise_measurement(monkeypatch):
    env = tracking_env(noise_std=0.5)
    unwrapped = env.unwrapped
    # A calibration and a noise measurement that differ from the rig's truth (true noise
    # hypot(0.5, 0.1) px; true F the rig's), handed over by the env's own methods.
    rng = np.random.default_rng(5)
    measured_f = rng.normal(size=(3, 3))
    measured_f /= np.linalg.norm(measured_f)
    calls = {}

    def calibrate(n_poses=30, seed=None):
        calls["calibrate"] = seed
        return CalibrationResult(measured_f, 0.8, 3 * n_poses, n_poses)

    def measure_noise(n_frames=10, seed=None):
        calls["measure_noise"] = seed
        return 0.37

    monkeypatch.setattr(unwrapped, "calibrate", calibrate, raising=False)
    monkeypatch.setattr(unwrapped, "measure_noise", measure_noise, raising=False)
    monkeypatch.setattr(unwrapped, "noise_model", Guard("env.unwrapped.noise_model"))
    monkeypatch.setattr(unwrapped, "rig", Guard("env.unwrapped.rig"))
    monkeypatch.setattr(unwrapped, "sensor", Guard("env.unwrapped.sensor"))
    monkeypatch.setattr(unwrapped, "true_jacobian", Guard("env.unwrapped.true_jacobian"))
    monkeypatch.setattr(unwrapped, "future_desired", Guard("env.unwrapped.future_desired"), raising=False)

    context = agents.AgentContext.from_env(env, seed=4)
    assert context.feature_noise_std == 0.37 and context.calibration_residual_px == 0.8
    np.testing.assert_array_equal(context.fundamental_matrix, measured_f)
    assert context.jacobian_source is None and context.reference_source is None and not context.privileged
    assert context.n_features == 20
    np.testing.assert_array_equal(context.joint_step_limit, unwrapped.joint_step_limit)
    # The two measurements draw from distinct streams derived from the seed.
    assert calls["calibrate"] != calls["measure_noise"]
    assert calls["calibrate"] == agents.context.derived_seed(4, agents.context.CALIBRATION_STREAM)

    jacobian = np.random.default_rng(1).normal(size=(20, 3))
    for name in [name for name in agents.available() if not agents.is_privileged(name)]:
        for agent in (agents.make(name, context=context), agents.make(name, env=env)):
            assert not agent.privileged
            estimator = agent.make_estimator()
            estimator.initialize(jacobian, [])
            if name == "KALMAN":  # R_upsilon = 2 sigma^2 I with the MEASURED sigma
                np.testing.assert_allclose(estimator.R_upsilon, 2 * 0.37**2 * np.eye(20))
            if name == "FUNDMAT":
                np.testing.assert_array_equal(estimator.fundamental_matrix, measured_f)


def test_context_is_frozen_validated_and_never_copied():
    source = np.ones
    context = agents.AgentContext(joint_step_limit=[6, 3, 4], feature_noise_std=0.2, jacobian_source=source)
    with pytest.raises(dataclasses.FrozenInstanceError):
        context.feature_noise_std = 1.0
    with pytest.raises(ValueError):
        context.joint_step_limit[0] = 1.0  # read-only array
    assert copy.deepcopy(context) is context and copy.copy(context) is context
    assert context.privileged and context.n_joints == 3
    for bad in ({"joint_step_limit": [6, -1, 4]}, {"joint_step_limit": LIMIT, "feature_noise_std": -0.1}):
        with pytest.raises(ValueError, match=next(iter(reversed(bad)))):
            agents.AgentContext(**bad)
    with pytest.raises(ValueError, match="jacobian_source"):
        agents.AgentContext(joint_step_limit=LIMIT, jacobian_source="J")
    with pytest.raises(ValueError, match="fundamental_matrix"):
        agents.AgentContext(joint_step_limit=LIMIT, fundamental_matrix=np.eye(2))


def test_from_env_measures_with_the_env_and_binds_the_live_channel_only_when_asked():
    env = tracking_env(noise_std=0.5)
    plain = agents.AgentContext.from_env(env, seed=2)
    again = agents.AgentContext.from_env(env, seed=2)
    np.testing.assert_array_equal(plain.fundamental_matrix, again.fundamental_matrix)  # seeded
    assert plain.feature_noise_std == again.feature_noise_std
    expected = env.unwrapped.calibrate(seed=agents.context.derived_seed(2, agents.context.CALIBRATION_STREAM))
    np.testing.assert_array_equal(plain.fundamental_matrix, expected.fundamental_matrix)
    assert plain.jacobian_source is None
    privileged = agents.AgentContext.from_env(env, seed=2, privileged=True)
    assert privileged.jacobian_source.__self__ is env.unwrapped  # bound to the live env, not a copy
    with pytest.raises(ValueError, match="seed"):
        agents.AgentContext.from_env(env, seed=-1)


# --- one estimator and one law per controller -----------------------------------------------
def linear_plant(jacobian, noise, seed):
    """Features s = 300 + J q + noise: a stream of observations driven by the agent's actions."""
    rng = np.random.default_rng(seed)

    def observe(joints, desired):
        features = 300.0 + jacobian @ joints + noise * rng.normal(size=len(jacobian))
        return {"features": features, "joints": joints.copy(), "desired": desired}

    return observe


def drive(agent, plants, steps, batched):
    """Drive ``agent`` on independent linear plants (a batch, or one plant per call)."""
    joints = [np.zeros(3) for _ in plants]
    for step in range(steps):
        desired = 300.0 + np.full(plants[0][0].shape[0], 2.0 * math.sin(0.2 * step))
        observations = [plant(q, desired + 5.0) for (_, plant), q in zip(plants, joints, strict=True)]
        if batched:
            stacked = {key: np.stack([o[key] for o in observations]) for key in observations[0]}
            actions, _ = agent.predict(stacked, episode_start=np.array([step == 0] * len(plants)))
        else:
            (observation,) = observations
            action, _ = agent.predict(observation, episode_start=np.array([step == 0]))
            actions = [action]
        joints = [q + np.asarray(a) * LIMIT for q, a in zip(joints, actions, strict=True)]


@pytest.mark.parametrize("name", ["RLS", "KALMAN", "10+REL", "BROYDEN"])
def test_envs_of_a_batch_never_share_estimator_state(name, monkeypatch):
    monkeypatch.setattr(copy, "deepcopy", lambda *_: pytest.fail("nothing may be deep-copied"))
    rng = np.random.default_rng(0)
    jacobians = [rng.normal(0.0, 2.0, size=(8, 3)) for _ in range(2)]
    batch = agents.make(name, joint_step_limit=LIMIT)
    drive(batch, [(jacobians[i], linear_plant(jacobians[i], 0.3, seed=i)) for i in range(2)], 25, batched=True)
    singles = []
    for i in range(2):
        single = agents.make(name, joint_step_limit=LIMIT)
        drive(single, [(jacobians[i], linear_plant(jacobians[i], 0.3, seed=i))], 25, batched=False)
        singles.append(single)
    # One estimator holds the batch, one row of state per env: each row is that env's single agent.
    assert batch.estimator.n_envs == 2 and batch.estimator is not singles[0].estimator
    for index, single in enumerate(singles):
        for attribute in ("J", "P", "x"):
            if getattr(single.estimator, attribute, None) is not None:
                np.testing.assert_allclose(
                    getattr(batch.estimator, attribute)[index], getattr(single.estimator, attribute)[0], atol=1e-9
                )
    assert not np.allclose(batch.estimator.J[0], batch.estimator.J[1])


def test_an_episode_start_forgets_that_env_only():
    agent = agents.make("RLS", joint_step_limit=LIMIT)
    rng = np.random.default_rng(1)
    jacobian = rng.normal(size=(8, 3))
    joints = np.zeros((2, 3))
    for step in range(6):
        observation = {"features": joints @ jacobian.T, "joints": joints.copy(), "desired": np.full((2, 8), 5.0)}
        actions, _ = agent.predict(observation, episode_start=np.array([step == 0, step in (0, 5)]))
        joints = joints + actions * LIMIT
    # Env 0 kept its estimate (explored, then learnt); env 1 started again at step 5: exploring.
    assert agent.estimator.ready.tolist() == [True, False]
    estimates = agent.jacobian_estimates()
    assert estimates[0] is not None and estimates[1] is None
    np.testing.assert_allclose(estimates[0], jacobian, atol=1e-9)
    np.testing.assert_array_equal(actions[1], [0.25, 0.0, 0.0])  # its first exploratory move


def test_a_privileged_agent_drives_a_batch_through_a_batched_channel():
    rng = np.random.default_rng(2)
    truths = rng.normal(size=(3, 8, 3))
    agent = agents.make("ORACLE", joint_step_limit=LIMIT, jacobian_source=lambda: truths)
    joints = np.zeros((3, 3))
    for step in range(5):
        observation = {
            "features": np.einsum("erc,ec->er", truths, joints),
            "joints": joints,
            "desired": np.ones((3, 8)),
        }
        actions, _ = agent.predict(observation, episode_start=np.array([step == 0] * 3))
        joints = joints + actions * LIMIT
    for estimate, truth in zip(agent.jacobian_estimates(), truths, strict=True):
        np.testing.assert_array_equal(estimate, truth)


# --- rollback inside the estimator ----------------------------------------------------------
def moves_for(jacobian, steps, seed=0):
    rng = np.random.default_rng(seed)
    joints, features = np.zeros(3), 300.0 + rng.normal(size=len(jacobian))
    moves = []
    for step in steps:
        new_joints = joints + step
        new_features = 300.0 + jacobian @ new_joints + 0.3 * rng.normal(size=len(jacobian))
        moves.append(Move.between(joints, features, new_joints, new_features))
        joints, features = new_joints, new_features
    return moves


def poisoned(move: Move) -> Move:
    """The same joint step with a non-finite feature change (a corrupted measurement)."""
    features_after = move.features_after.copy()
    features_after[0] = np.nan
    return Move.between(move.joints_before, move.features_before, move.joints_after, features_after)


def test_rollback_restores_rls_covariance_with_its_jacobian():
    jacobian = np.random.default_rng(2).normal(size=(8, 3))
    moves = moves_for(jacobian, np.random.default_rng(3).normal(size=(8, 3)))
    estimator = RLSEstimator(forgetting_factor=0.9)
    estimator.initialize(jacobian + 0.1, moves[:3])
    for move in moves[3:7]:
        estimator.update(move)
    J, P = estimator.J.copy(), estimator.P[0].copy()
    bad = poisoned(moves[7])
    # What eq. 5 alone would make of P (it does not depend on the feature change): a real change.
    gain = P @ bad.joint_step
    unrolled_P = (P - np.outer(gain, gain) / (0.9 + bad.joint_step @ gain)) / 0.9
    assert not np.allclose(unrolled_P, P)
    estimator.update(bad)
    np.testing.assert_array_equal(estimator.J, J)
    np.testing.assert_array_equal(estimator.P[0], P)
    estimator.update(moves[7])  # and it goes on learning from the good move
    assert not np.allclose(estimator.P[0], P)


def test_rollback_restores_kalman_state_and_the_move_set(monkeypatch):
    jacobian = np.random.default_rng(2).normal(size=(8, 3))
    moves = moves_for(jacobian, np.random.default_rng(3).normal(size=(8, 3)))
    kalman = KalmanEstimator(feature_noise_std=0.3)
    kalman.initialize(jacobian + 0.1, [])
    for move in moves[:5]:
        kalman.update(move)
    saved = {name: getattr(kalman, name).copy() for name in ("J", "x", "P", "K")}
    with np.errstate(invalid="ignore"):
        kalman.update(poisoned(moves[5]))
    for name, value in saved.items():
        np.testing.assert_array_equal(getattr(kalman, name), value)

    last = LastMovesEstimator(n_moves=3)
    last.initialize(jacobian, [])
    for move in moves[:5]:
        last.update(move)
    before = (last.J.copy(), len(last.history), last.move_condition, last.history.joint_steps.copy())
    monkeypatch.setattr(LastMovesEstimator, "solve", lambda *_: np.full((1, 8, 3), np.inf))
    last.update(moves[5])
    monkeypatch.undo()
    np.testing.assert_array_equal(last.J, before[0])
    assert len(last.history) == before[1] and last.move_condition[0] == before[2][0]
    np.testing.assert_array_equal(last.history.joint_steps, before[3])


# --- FIXED, move conditions, gains, specs ---------------------------------------------------
def test_fixed_keeps_the_exploration_estimate():
    rng = np.random.default_rng(4)
    jacobian = rng.normal(0.0, 2.0, size=(8, 3))
    agent = agents.make("FIXED", joint_step_limit=LIMIT)
    joints = np.zeros(3)
    seen = []
    for step in range(30):
        drifting = jacobian * (1.0 + 0.02 * step)  # the plant's Jacobian changes; FIXED must not follow
        observation = {"features": 300.0 + drifting @ joints, "joints": joints.copy(), "desired": np.full(8, 310.0)}
        seen.append(observation)
        action, _ = agent.predict(observation, episode_start=np.array([step == 0]))
        joints = joints + action * LIMIT
    exploration = [
        Move.between(a["joints"], a["features"], b["joints"], b["features"])
        for a, b in zip(seen[:3], seen[1:4], strict=True)
    ]
    np.testing.assert_allclose(agent.jacobian, Exploration.initial_jacobian(exploration), atol=1e-12)
    assert math.isnan(agent.move_conditions()[0])


def test_move_conditions_are_those_of_the_moves_solved_with():
    jacobian = np.random.default_rng(2).normal(size=(8, 3))
    steps = np.random.default_rng(3).normal(size=(6, 3))
    agent = agents.make("3LAST", joint_step_limit=LIMIT)
    estimator = agent.make_estimator()
    estimator.initialize(jacobian, [])
    for move in moves_for(jacobian, steps):
        estimator.update(move)
    assert estimator.move_condition[0] == pytest.approx(np.linalg.cond(steps[-3:]), rel=1e-12)
    rls = agents.make("RLS", joint_step_limit=LIMIT)
    rls.predict({"features": np.zeros(8), "joints": np.zeros(3), "desired": np.zeros(8)})
    assert math.isnan(rls.move_conditions()[0])


@pytest.mark.parametrize("law", ["predictive", "proportional"])
@pytest.mark.parametrize("gain", [-1.0, math.nan, 2.0, 0.0, "1"])
def test_bad_gains_are_refused(law, gain):
    with pytest.raises(ValueError, match="gain"):
        agents.make("RLS", joint_step_limit=LIMIT, law=law, gain=gain)


@pytest.mark.parametrize("law", ["predictive", "proportional"])
def test_the_gain_applies_to_the_error_term_of_both_laws(law):
    jacobian = np.random.default_rng(6).normal(0.0, 2.0, size=(8, 3))
    agent = agents.make("FIXED", joint_step_limit=LIMIT, law=law, gain=0.5)
    joints = np.zeros(3)
    desired = [np.full(8, 300.0 + k) for k in range(5)]
    for step in range(5):
        observation = {"features": 300.0 + jacobian @ joints, "joints": joints.copy(), "desired": desired[step]}
        action, _ = agent.predict(observation)
        joints = joints + action * LIMIT
    used = agent.jacobian_estimates()[0]
    error = desired[4] - observation["features"]
    target = 0.5 * error + (desired[4] - desired[3] if law == "predictive" else 0.0)
    expected = safe_solve(used, target)
    expected = expected / LIMIT
    expected = expected / max(1.0, np.abs(expected).max())
    np.testing.assert_allclose(action, expected, rtol=1e-6)


def test_agent_specs_name_the_agent_and_errors_list_what_is_valid():
    agent = agents.make("BROYDEN(alpha=0.2)", joint_step_limit=LIMIT)
    assert agent.name == "BROYDEN(alpha=0.2)" and agent.make_estimator().alpha == 0.2
    assert agents.parse_agent_spec("RLS(forgetting_factor=0.98, gain=0.5)") == (
        "RLS",
        {"forgetting_factor": 0.98, "gain": 0.5},
    )
    assert agents.make("RLS(gain=0.5)", joint_step_limit=LIMIT).gain == 0.5
    with pytest.raises(ValueError, match="valid names: 3LAST, 3\\+REL.*FIXED, .*ORACLE"):
        agents.parse_agent_spec("11LAST")
    with pytest.raises(ValueError, match="valid: forgetting_factor, initial_covariance, max_covariance, law"):
        agents.parse_agent_spec("RLS(lam=0.9)")
    with pytest.raises(ValueError, match="fixed"):
        agents.parse_agent_spec("3LAST(n_moves=4)")
    with pytest.raises(ValueError, match="NAME\\(key=value"):
        agents.parse_agent_spec("RLS(forgetting_factor)")
    with pytest.raises(ValueError, match="both in the spec and as keywords"):
        agents.make("RLS(forgetting_factor=0.9)", joint_step_limit=LIMIT, forgetting_factor=0.8)
    with pytest.raises(ValueError, match="env or context"):
        agents.make("RLS", env=tracking_env(), context=agents.AgentContext(joint_step_limit=LIMIT))
    assert not agents.is_privileged("KALMAN(process_noise=1e-4)") and agents.is_privileged("ORACLE")


def test_register_takes_plain_classes_and_context_factories(monkeypatch):
    monkeypatch.setattr(registry, "_ESTIMATORS", dict(registry._ESTIMATORS))

    class Scaled(LastMovesEstimator):
        pass

    agents.register("MINE", Scaled, n_moves=4)
    assert isinstance(agents.make("MINE", joint_step_limit=LIMIT).make_estimator(), Scaled)
    assert "n_moves" not in agents.estimator_options("MINE")

    def from_noise(context, scale=2.0):
        return KalmanEstimator(feature_noise_std=scale * context.feature_noise_std)

    agents.register("NOISY", from_noise)
    context = agents.AgentContext(joint_step_limit=LIMIT, feature_noise_std=0.25)
    estimator = agents.make("NOISY(scale=4)", context=context).make_estimator()
    assert estimator.feature_noise_std == 1.0
    assert agents.available()[-1] == "ORACLE" and "NOISY" in agents.available()
    with pytest.raises(ValueError, match="fixed option"):
        agents.register("BAD", RLSEstimator, window=3)
    with pytest.raises(ValueError, match="agent name"):
        agents.register("BAD(1)", RLSEstimator)


# --- exploratory dithering (issue 9) --------------------------------------------------------
def test_dither_is_orthogonal_to_nearly_parallel_moves_and_alternates():
    agent = agents.make("3LAST(dither=0.1)", joint_step_limit=LIMIT)
    agent._start_batch(1)
    estimator = agent.estimator
    rng = np.random.default_rng(8)
    direction = np.array([1.0, 0.5, 0.2])
    scaled_moves = np.outer([1.0, 1.1, 0.9], direction) + 1e-4 * rng.normal(size=(3, 3))
    estimator.solved_joint_steps, estimator.solved_counts = (scaled_moves * LIMIT)[None], np.array([3])
    assert estimator.move_condition[0] > 100.0
    action = np.array([0.2, 0.1, 0.05])
    first = agent._dithered(action[None], None)[0] - action
    second = agent._dithered(action[None], None)[0] - action
    np.testing.assert_allclose(np.linalg.norm(first), 0.1, rtol=1e-9)
    np.testing.assert_allclose(second, -first, atol=1e-12)  # alternating signs: no drift
    unit = first / np.linalg.norm(first)
    assert abs(unit @ direction) / np.linalg.norm(direction) < 1e-2  # orthogonal to the moves
    # The least excited direction: no unit vector is excited less by the moves.
    others = rng.normal(size=(200, 3))
    others /= np.linalg.norm(others, axis=1, keepdims=True)
    assert np.linalg.norm(scaled_moves @ unit) <= np.linalg.norm(scaled_moves @ others.T, axis=0).min() + 1e-12
    # Well-conditioned moves, or dithering off: the action is untouched.
    estimator.solved_joint_steps = np.diag(LIMIT)[None]
    np.testing.assert_array_equal(agent._dithered(action[None], None)[0], action)
    assert agents.make("3LAST", joint_step_limit=LIMIT).dither == 0.0
    with pytest.raises(ValueError, match="dither"):
        agents.make("3LAST(dither=1.5)", joint_step_limit=LIMIT)


def test_dithering_helps_3last_track_under_noise():
    indices = {}
    for spec in ("3LAST", "3LAST(dither=0.1)"):
        env = gym.make("vs_gym/StereoTracking-v0", n_points=5, noise_std=0.5, n_trajectories=5)
        agent = agents.make(spec, joint_step_limit=env.unwrapped.joint_step_limit)
        recorder = EpisodeRecorder(5)
        observation, info = env.reset(seed=0)
        recorder.record(observation, info)
        done, start = False, True
        while not done:
            action, _ = agent.predict(observation, episode_start=np.array([start]))
            start = False
            observation, _, terminated, truncated, info = env.step(action)
            recorder.record(observation, info)
            done = terminated or truncated
        assert "termination_reason" not in info
        indices[spec] = index_0(recorder.log())
    # Measured on this episode: about 319 px without dithering, 83 px with it.
    assert indices["3LAST(dither=0.1)"] < 0.5 * indices["3LAST"]


# --- the context of a batch of runs: measured values per env --------------------------------
def test_the_context_of_a_batch_holds_each_seeds_measurements():
    env = tracking_env(noise_std=0.5)
    seeds = [4, 9, 2]
    batch = agents.AgentContext.from_env(env, seed=seeds)
    singles = [agents.AgentContext.from_env(env, seed=seed) for seed in seeds]
    assert batch.n_envs == 3 and singles[0].n_envs is None and not batch.privileged
    for row, single in enumerate(singles):
        np.testing.assert_array_equal(batch.fundamental_matrix[row], single.fundamental_matrix)
        assert batch.feature_noise_std[row] == single.feature_noise_std
        assert batch.calibration_residual_px[row] == single.calibration_residual_px
    assert len(set(batch.feature_noise_std.tolist())) == 3  # the seeds' measurements do differ
    np.testing.assert_array_equal(batch.joint_step_limit, singles[0].joint_step_limit)
    stacked = agents.AgentContext.stack(singles)
    for name in ("fundamental_matrix", "calibration_residual_px", "feature_noise_std"):
        np.testing.assert_array_equal(getattr(stacked, name), getattr(batch, name))
    with pytest.raises(ValueError, match="writeable|read-only"):
        batch.feature_noise_std[0] = 1.0


@pytest.mark.parametrize("mode", ["vector_entry_point", "sync"])
def test_the_context_of_a_vector_env_of_mixed_noise_measures_each_env_with_its_own_noise(mode):
    """Env i's measured values are those of a single env of env i's noise with env i's seed."""
    stds, seeds = [0.0, 2.0, 0.5], [3, 8, 1]
    if mode == "sync":
        envs = gym.vector.SyncVectorEnv([lambda std=std: gym.make(TRACKING_ID, noise_std=std) for std in stds])
    else:
        envs = gym.make_vec(TRACKING_ID, num_envs=3, noise_std=stds)
    batch = agents.AgentContext.from_env(envs, seed=seeds)
    for row, (std, seed) in enumerate(zip(stds, seeds, strict=True)):
        single = agents.AgentContext.from_env(gym.make(TRACKING_ID, noise_std=std), seed=seed)
        np.testing.assert_array_equal(batch.fundamental_matrix[row], single.fundamental_matrix)
        assert batch.feature_noise_std[row] == single.feature_noise_std
        assert batch.calibration_residual_px[row] == single.calibration_residual_px
    assert batch.feature_noise_std[1] > 1.5 > 0.3 > batch.feature_noise_std[0]  # the 2 px env's own noise
    with pytest.raises(ValueError, match=r"seed must hold one seed per env of the vector env \(3\), got 2"):
        agents.AgentContext.from_env(envs, seed=[3, 8])
    # The context of envs 1-2 alone: their own measurements, and their rows of the true Jacobian.
    part = agents.AgentContext.from_env(envs, seed=seeds[1:], privileged=True, envs=slice(1, 3))
    assert part.n_envs == 2
    for row, index in enumerate((1, 2)):
        single = agents.AgentContext.from_env(gym.make(TRACKING_ID, noise_std=stds[index]), seed=seeds[index])
        np.testing.assert_array_equal(part.fundamental_matrix[row], single.fundamental_matrix)
        assert part.feature_noise_std[row] == single.feature_noise_std
    envs.reset(seed=seeds)
    full = agents.AgentContext.from_env(envs, seed=seeds, privileged=True)
    np.testing.assert_array_equal(part.jacobian_source(), full.jacobian_source()[1:])
    np.testing.assert_array_equal(part.reference_source(2), full.reference_source(2)[1:])
    with pytest.raises(ValueError, match=r"one seed per env of the envs slice\(1, 3, None\) \(2\), got 1"):
        agents.AgentContext.from_env(envs, seed=[8], envs=slice(1, 3))
    with pytest.raises(ValueError, match="envs must be a slice"):
        agents.AgentContext.from_env(envs, seed=[8, 1], envs=[1, 2])
    with pytest.raises(ValueError, match="envs goes with a sequence of seeds"):
        agents.AgentContext.from_env(envs, seed=8, envs=slice(1, 3))


def test_a_batch_context_is_validated_and_fits_only_its_batch():
    with pytest.raises(ValueError, match="feature_noise_std\\[1\\]"):
        agents.AgentContext(joint_step_limit=LIMIT, feature_noise_std=[0.2, -1.0])
    with pytest.raises(ValueError, match="same number of envs"):
        agents.AgentContext(joint_step_limit=LIMIT, feature_noise_std=[0.2, 0.3], calibration_residual_px=[0.1])
    with pytest.raises(ValueError, match="fundamental_matrix"):
        agents.AgentContext(joint_step_limit=LIMIT, fundamental_matrix=np.ones((2, 3, 2)))
    env = tracking_env()
    single = agents.AgentContext.from_env(env, seed=0)
    with pytest.raises(ValueError, match="privileged"):
        agents.AgentContext.stack([agents.AgentContext.from_env(env, seed=0, privileged=True), single])
    other = dataclasses.replace(single, joint_step_limit=2 * LIMIT)
    with pytest.raises(ValueError, match="same rig"):
        agents.AgentContext.stack([single, other])
    with pytest.raises(ValueError, match="every context"):
        agents.AgentContext.stack([single, dataclasses.replace(single, feature_noise_std=None)])
    # Measured values of 2 envs cannot drive a batch of 3 (nor a single env).
    agent = agents.make("KALMAN", context=agents.AgentContext.from_env(env, seed=[0, 1]))
    observation = {key: np.stack([value] * 3) for key, value in env.reset(seed=0)[0].items()}
    with pytest.raises(ValueError, match="2 env\\(s\\) but it drives a batch of 3"):
        agent.predict(observation)


@pytest.mark.parametrize("name", ["KALMAN", "MCKF", "KALMAN-RG", "FUNDMAT"])
def test_estimators_take_one_measured_value_per_env(name):
    """Each env's estimate is the one a single estimator built with that env's value makes (to the bit)."""
    rng = np.random.default_rng(5)
    jacobians = rng.normal(size=(3, 20, 3))
    fundamental = np.array([[0.0, -1e-6, 1e-3], [1e-6, 0.0, -2e-3], [-1e-3, 2e-3, 1.0]])
    values = {
        "feature_noise_std": np.array([0.1, 0.4, 0.9]),
        "fundamental_matrix": fundamental + rng.normal(scale=1e-4, size=(3, 3, 3)),
    }
    parameter = "fundamental_matrix" if name == "FUNDMAT" else "feature_noise_std"
    factory = registry._entry(name)
    build = registry._entry(name).factory.estimator

    def estimator(value):
        return build(**{parameter: value, **factory.fixed})

    batch, singles = estimator(values[parameter]), [estimator(value) for value in values[parameter]]
    swapped = estimator(values[parameter][1])  # env 0's moves with env 1's value
    # The exploration's moves (each joint alone) and the start they give, the same for every env.
    moves = [
        Move.between(np.zeros((3, 3)), np.zeros((3, 20)), np.tile(row, (3, 1)), jacobians @ row) for row in np.eye(3)
    ]
    start = jacobians + rng.normal(scale=0.1, size=jacobians.shape)
    batch.initialize(start, moves)
    for env, single in enumerate(singles):
        single.initialize(start[env], [move.rows([env]) for move in moves])
    swapped.initialize(start[0], [move.rows([0]) for move in moves])
    joints = np.zeros((3, 3))
    features = np.zeros((3, 20))
    for _ in range(25):
        step = rng.normal(scale=0.5, size=(3, 3))
        after = features + np.einsum("erc,ec->er", jacobians, step) + rng.normal(scale=0.3, size=(3, 20))
        after[1, 4] += 8.0 * (rng.random() < 0.2)  # an outlier now and then
        move = Move.between(joints, features, joints + step, after)
        batch.update(move)
        for env, single in enumerate(singles):
            single.update(move.rows([env]))
        swapped.update(move.rows([0]))
        joints, features = joints + step, after
    for env, single in enumerate(singles):
        np.testing.assert_array_equal(batch.J[env], single.J[0])
    assert np.abs(batch.J[0] - swapped.J[0]).max() > 1e-6  # each env's own value is the one used
    with pytest.raises(ValueError, match=parameter):
        build(**{parameter: values[parameter][:, :1] if name == "FUNDMAT" else -values[parameter], **factory.fixed})
