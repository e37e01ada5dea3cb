"""A batch of N envs stepped by one agent gives the actions of N independent single agents.

Every registered classical agent drives N envs (N = 1, 3, 8) as one batch and, beside it, N
single agents drive N copies of the same envs (same seeds, so the same observations as long
as the actions agree). Some envs start a new episode in the middle of the batch's run, at
different steps, and one env receives a corrupted (non-finite) measurement, which its
estimator must roll back without touching the others. The second implementation the batch is
checked against is the agent run on one env at a time.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import agents
import vs_gym  # noqa: F401  (registers the environments)

STEPS = 30
#: Env i (odd) starts a new episode at this step plus 2 i: episode starts at different times.
RESTART_STEP = 8
#: The env whose measurement is corrupted at CORRUPT_STEP (after its exploration).
CORRUPT_ENV, CORRUPT_STEP = 1, 14


class Batch:
    """The few attributes :meth:`agents.AgentContext.from_env` reads of a ``SyncVectorEnv``."""

    def __init__(self, envs):
        self.envs = envs
        self.single_observation_space = envs[0].observation_space


def make_envs(count):
    return [gym.make("vs_gym/StereoTracking-v0", n_points=3, noise_std=0.5, n_trajectories=2) for _ in range(count)]


def corrupted(observation, env, step):
    if env == CORRUPT_ENV and step == CORRUPT_STEP:
        observation = dict(observation, features=observation["features"].copy())
        observation["features"][0] = np.nan
    return observation


def run_batch_and_singles(name, count):
    batch_envs, single_envs = make_envs(count), make_envs(count)
    context = agents.AgentContext.from_env(Batch(batch_envs), seed=0, privileged=agents.is_privileged(name))
    batch_agent = agents.make(name, context=context)
    single_agents = []
    for env in single_envs:
        own = context
        if context.privileged:  # the same knowledge, with the channel of its own env
            own = dataclasses.replace(context, jacobian_source=env.unwrapped.true_jacobian, reference_source=None)
        single_agents.append(agents.make(name, context=own))
    batch_observations = [env.reset(seed=10 + i)[0] for i, env in enumerate(batch_envs)]
    single_observations = [env.reset(seed=10 + i)[0] for i, env in enumerate(single_envs)]
    starts = np.ones(count, bool)
    differences = []
    for step in range(STEPS):
        for i in range(1, count, 2):
            if step == RESTART_STEP + 2 * i:  # a new episode for env i, mid-batch
                batch_observations[i] = batch_envs[i].reset(seed=100 + i)[0]
                single_observations[i] = single_envs[i].reset(seed=100 + i)[0]
                starts[i] = True
        seen = [corrupted(o, i, step) for i, o in enumerate(batch_observations)]
        stacked = {key: np.stack([o[key] for o in seen]) for key in seen[0]}
        actions, _ = batch_agent.predict(stacked, episode_start=starts.copy())
        estimates = batch_agent.jacobian_estimates()
        for i, (agent, observation) in enumerate(zip(single_agents, single_observations, strict=True)):
            action, _ = agent.predict(corrupted(observation, i, step), episode_start=np.array([starts[i]]))
            differences.append(float(np.abs(actions[i] - action).max()))
            (single_estimate,) = agent.jacobian_estimates()
            assert (estimates[i] is None) == (single_estimate is None), f"env {i} step {step}"
            if single_estimate is not None:
                differences.append(float(np.abs(estimates[i] - single_estimate).max()))
            single_observations[i] = single_envs[i].step(action)[0]
            batch_observations[i] = batch_envs[i].step(actions[i])[0]
        starts[:] = False
    return np.array(differences), batch_agent


@pytest.mark.parametrize("count", [1, 3, 8])
@pytest.mark.parametrize("name", agents.available())
def test_a_batch_gives_the_actions_of_independent_single_agents(name, count):
    differences, agent = run_batch_and_singles(name, count)
    assert np.isfinite(differences).all()
    assert differences.max() <= 1e-9, f"{name}, batch of {count}: largest difference {differences.max():.2e}"
    # Every env tracked: after the restarts all envs have estimates again.
    assert all(estimate is not None for estimate in agent.jacobian_estimates())


def test_a_non_finite_update_rolls_back_that_env_only():
    agent = agents.make("RLS", joint_step_limit=[6.0, 3.0, 4.0])
    rng = np.random.default_rng(3)
    jacobians = rng.normal(size=(2, 8, 3))
    joints = np.zeros((2, 3))
    for step in range(8):
        features = np.einsum("erc,ec->er", jacobians, joints) + 0.1 * rng.normal(size=(2, 8))
        if step == 7:
            before = agent.estimator.J.copy(), agent.estimator.P.copy()
            features[0, 3] = np.inf
        observation = {"features": features, "joints": joints.copy(), "desired": np.full((2, 8), 3.0)}
        actions, _ = agent.predict(observation, episode_start=np.array([step == 0] * 2))
        joints = joints + actions * np.array([6.0, 3.0, 4.0])
    # Env 0's update was not finite: its J and P are what they were; env 1 learnt from its move.
    np.testing.assert_array_equal(agent.estimator.J[0], before[0][0])
    np.testing.assert_array_equal(agent.estimator.P[0], before[1][0])
    assert not np.array_equal(agent.estimator.J[1], before[0][1])
    assert not np.array_equal(agent.estimator.P[1], before[1][1])


def test_context_of_a_sync_vector_env_reads_each_envs_ground_truth():
    vector = gym.vector.SyncVectorEnv(
        [lambda: gym.make("vs_gym/StereoTracking-v0", n_points=3, n_trajectories=1) for _ in range(3)]
    )
    vector.reset(seed=[0, 1, 2])
    context = agents.AgentContext.from_env(vector, seed=0, privileged=True)
    single = agents.AgentContext.from_env(vector.envs[0], seed=0)
    np.testing.assert_array_equal(context.fundamental_matrix, single.fundamental_matrix)
    assert context.n_features == 12 and context.feature_noise_std == single.feature_noise_std
    truths = context.jacobian_source()
    assert truths.shape == (3, 12, 3)
    for row, env in zip(truths, vector.envs, strict=True):
        np.testing.assert_array_equal(row, env.unwrapped.true_jacobian())
    np.testing.assert_array_equal(context.reference_source(1)[2], vector.envs[2].unwrapped.future_desired(1))
    with pytest.raises(ValueError, match="batch of 2"):
        agents.context.channel_rows(truths, 2, name="jacobian_source")


def test_normalise_scales_each_step_as_a_whole_and_zeroes_unusable_ones():
    """The batch normalisation against its definition row by row (within the limit, beyond it, not finite)."""
    agent = agents.make("FIXED", joint_step_limit=[6.0, 3.0, 4.0])
    limit = np.array([6.0, 3.0, 4.0])
    steps = np.array([[1.0, -0.5, 2.0], [12.0, 1.0, -2.0], [np.nan, 0.0, 1.0], [0.0, -9.0, np.inf], [6.0, 3.0, -4.0]])
    expected = []
    for step in steps:
        action = step / limit
        if not np.isfinite(action).all():
            action = np.zeros(3)
        expected.append(action / max(np.abs(action).max(), 1.0))
    np.testing.assert_array_equal(agent.normalise(steps), np.array(expected))
    np.testing.assert_array_equal(agent.normalise(steps[1]), expected[1])
    np.testing.assert_array_equal(agent.normalise(steps[:1]), np.array(expected[:1]))
    np.testing.assert_array_equal(agent.normalise(None), np.zeros(3))


@pytest.mark.parametrize("name", ["KALMAN", "FUNDMAT"])
def test_an_episode_start_of_the_wrong_length_is_refused_and_changes_nothing(name):
    """The refused call names ``episode_start``; the agent then acts as a twin that never saw it."""
    envs = gym.make_vec("vs_gym/StereoTracking-v0", num_envs=3, n_points=3, noise_std=0.5)
    agent, twin = agents.make(name, env=envs), agents.make(name, env=envs)
    observation, _ = envs.reset(seed=4)
    starts = np.ones(3, bool)
    for step in range(12):
        for wrong in (np.ones(2, bool), np.zeros(5, bool)):
            with pytest.raises(ValueError, match=r"episode_start must hold one bool per env \(3\)"):
                agent.predict(observation, episode_start=wrong)
        actions, _ = agent.predict(observation, episode_start=starts)
        expected, _ = twin.predict(observation, episode_start=starts)
        np.testing.assert_array_equal(actions, expected, err_msg=f"step {step}")
        observation, _, terminated, truncated, _ = envs.step(actions)
        starts = terminated | truncated


def test_a_single_episode_start_is_every_envs():
    envs = gym.make_vec("vs_gym/StereoTracking-v0", num_envs=3, n_points=3)
    agent, twin = agents.make("RLS", env=envs), agents.make("RLS", env=envs)
    observation, _ = envs.reset(seed=4)
    np.testing.assert_array_equal(
        agent.predict(observation, episode_start=True)[0], twin.predict(observation, episode_start=np.ones(3, bool))[0]
    )


def test_an_agent_refuses_observations_of_another_point_count_and_changes_nothing():
    five, two = (gym.make_vec("vs_gym/StereoTracking-v0", num_envs=2, n_points=n) for n in (5, 2))
    agent, twin = agents.make("KALMAN", env=five), agents.make("KALMAN", env=five)
    observation, _ = five.reset(seed=6)
    other, _ = two.reset(seed=6)
    starts = np.ones(2, bool)
    for step in range(10):
        with pytest.raises(ValueError, match="KALMAN was built for observations of 20 features, got 8"):
            agent.predict(other, episode_start=starts)
        actions, _ = agent.predict(observation, episode_start=starts)
        np.testing.assert_array_equal(actions, twin.predict(observation, episode_start=starts)[0], err_msg=f"{step}")
        observation, _, terminated, truncated, _ = five.step(actions)
        starts = terminated | truncated
