"""Fixtures shared by the test modules."""

import gymnasium as gym
import pytest

import vs_gym  # noqa: F401  (registers the environments)


@pytest.fixture
def vector_and_singles():
    """Factory of a native vector env and the single envs each of its envs must follow.

    ``make(env_id, count, seed, **options)`` builds ``gym.make_vec(env_id, num_envs=count,
    **options)`` reset with ``seed`` (env ``i`` from ``seed + i``, Gymnasium's rule) and
    ``count`` single envs ``gym.make(env_id, **options)``, single ``i`` reset with ``seed + i``.
    Returns ``(envs, singles)``.
    """

    def make(env_id: str, count: int, seed: int, **options):
        envs = gym.make_vec(env_id, num_envs=count, **options)
        singles = [gym.make(env_id, **options) for _ in range(count)]
        envs.reset(seed=seed)
        for index, env in enumerate(singles):
            env.reset(seed=seed + index)
        return envs, singles

    return make
