"""Linked twisted quadratic trajectories: inside the ranges, visible, continuous, as documented."""

import numpy as np
import pytest

from vs_gym.rig import StereoRig
from vs_gym.trajectory import link_trajectories, quadratic_arc


@pytest.fixture(scope="module")
def rig():
    return StereoRig()


def test_references_are_inside_the_ranges_and_visible(rig):
    for seed in range(5):
        plan = link_trajectories(rig, np.random.default_rng(seed), n_trajectories=50, points_per_trajectory=30)
        q = plan.joint_positions
        assert q.shape == (50 * 30 + 1, 3)
        assert np.all(q >= rig.stage.lower_array) and np.all(q <= rig.stage.upper_array)
        assert all(rig.visible(p) for p in q)


def test_references_follow_the_documented_arcs_and_link_up(rig):
    plan = link_trajectories(rig, np.random.default_rng(3), n_trajectories=4, points_per_trajectory=5, bow=0.15)
    np.testing.assert_allclose(plan.joint_positions[0], plan.waypoints[0])
    t = np.arange(1, 6) / 5
    for j in range(4):
        start, end, bow = plan.waypoints[j], plan.waypoints[j + 1], plan.bows[j]
        expected = [(1 - s) * start + s * end + 4 * s * (1 - s) * bow for s in t]
        np.testing.assert_allclose(plan.joint_positions[1 + 5 * j : 6 + 5 * j], expected, atol=1e-12)
        np.testing.assert_allclose(quadratic_arc(start, end, bow, t), expected, atol=1e-12)
    span = rig.stage.upper_array - rig.stage.lower_array
    assert np.all(np.abs(plan.bows) <= 0.15 * span + 1e-12)
    assert plan.n_trajectories == 4


def test_waypoints_keep_the_margin_and_the_arcs_twist(rig):
    plan = link_trajectories(rig, np.random.default_rng(8), n_trajectories=50)
    lower, upper = rig.stage.lower_array, rig.stage.upper_array
    margin = 0.1 * (upper - lower)
    assert np.all(plan.waypoints >= lower + margin) and np.all(plan.waypoints <= upper - margin)
    # Successive arcs bow in independent directions: the bow directions are not all parallel.
    directions = plan.bows / np.linalg.norm(plan.bows, axis=1, keepdims=True)
    assert np.abs(directions @ directions.T).min() < 0.5


def test_same_generator_seed_gives_the_same_plan(rig):
    a = link_trajectories(rig, np.random.default_rng(5), n_trajectories=3)
    b = link_trajectories(rig, np.random.default_rng(5), n_trajectories=3)
    c = link_trajectories(rig, np.random.default_rng(6), n_trajectories=3)
    np.testing.assert_array_equal(a.joint_positions, b.joint_positions)
    assert not np.allclose(a.joint_positions, c.joint_positions)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"n_trajectories": 0}, "n_trajectories"),
        ({"points_per_trajectory": 1}, "points_per_trajectory"),
        ({"bow": 0.7}, "bow"),
    ],
)
def test_invalid_arguments_are_rejected(rig, kwargs, name):
    with pytest.raises(ValueError, match=name):
        link_trajectories(rig, np.random.default_rng(0), **kwargs)
