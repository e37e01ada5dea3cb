"""Batched sweeps: the seeds of a cell as one batched episode give the records of single episodes.

The second implementation is the single-episode path (``run_episode`` on one env per seed, the
path of v0.1 that every other test checks): the batched path (the native vector env and a
batched agent) must give every run the same record, field for field except the timing
columns, including runs that fail mid-episode while the other envs of their batch go on.
Skipped until the native vector env and the batched agents are installed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import agents
from agents.experiments import comparison, harness
from agents.experiments.comparison import CompareConfig, compare, plan_units

TIMING_COLUMNS = ("wall_time_s", "predict_time_s", "env_time_s")

needs_batches = pytest.mark.skipif(
    not harness.supports_batch("RLS"), reason="needs the native vector env and batched agents"
)


def assert_same_records(batched: list[dict], single: list[dict]) -> None:
    """Same records but for the timing columns, to the bit (a sweep's records do not depend on batching)."""
    assert len(batched) == len(single)
    for ours, theirs in zip(batched, single, strict=True):
        assert set(ours) == set(theirs)
        for key in set(ours) - set(TIMING_COLUMNS):
            a, b = ours[key], theirs[key]
            if isinstance(a, float) and math.isnan(a):
                assert isinstance(b, float) and math.isnan(b), (key, ours, theirs)
            else:
                assert a == b, (key, ours, theirs)


@needs_batches
def test_compare_batched_gives_the_records_of_single_episodes(monkeypatch, tmp_path):
    config = CompareConfig(
        agents=("RLS", "ORACLE", "10LASTW", "FUNDMAT"), points=(3,), noise=("0.5",), seeds=4, trajectories=2
    )
    units = plan_units(config.tasks(), workers=2)
    assert sorted(len(unit) for unit in units) == [4, 4, 4, 4]  # FUNDMAT too, with each seed's F
    # In one process, every agent in one batched episode (each on its own envs).
    assert [len(unit) for unit in plan_units(config.tasks())] == [16]
    monkeypatch.setattr(comparison, "BATCHED_SWEEPS", False)
    single = compare(config, jobs=1)
    monkeypatch.setattr(comparison, "BATCHED_SWEEPS", True)
    out = tmp_path / "runs"
    assert_same_records(compare(config, out=out, jobs=1, figures=False), single)
    # The stored figure path of the batched ORACLE run is the single run's path.
    task = next(task for task in config.tasks() if task.keep_path)
    _, expected = comparison.run_task(task)
    stored = comparison.ResultStore(out).load_path(task)
    np.testing.assert_array_equal(stored["joints"], expected["joints"])
    np.testing.assert_array_equal(stored["references"], expected["references"])


@needs_batches
@pytest.mark.parametrize("agent", ["RLS", "KALMAN"])  # KALMAN: the missing seeds' own measured noise
def test_a_partly_finished_cell_reruns_only_its_missing_seeds(tmp_path, agent):
    settings = {"agents": (agent,), "points": (2,), "noise": ("0.5",), "trajectories": 1}
    compare(CompareConfig(**settings, seeds=(0, 2)), out=tmp_path, jobs=1, figures=False)
    config = CompareConfig(**settings, seeds=4)
    store = comparison.ResultStore(tmp_path)
    todo = [task for task in config.tasks() if not store.finished(task)]
    assert [[task.seed for task in unit] for unit in plan_units(todo)] == [[1, 3]]
    records = compare(config, out=tmp_path, jobs=1, figures=False)
    singles = [comparison.run_task(task)[0] for task in config.tasks()]
    assert_same_records(records, singles)


class Misbehaving:
    """A classical agent whose action for some seeds goes wrong at a given step (single or batched).

    For the seed ``push_seed`` every action from step ``PUSH_STEP`` on is the largest step on
    every joint, until a dot leaves an image; for ``nan_seed`` the action at ``NAN_STEP`` is
    NaN. The rest of the agent (its estimates, its move conditions) is the agent's own.
    """

    PUSH_STEP, NAN_STEP = 12, 20

    def __init__(self, agent, seeds, push_seed, nan_seed):
        self.agent, self.seeds = agent, list(seeds)
        self.push_seed, self.nan_seed = push_seed, nan_seed
        self.calls = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        actions, state = self.agent.predict(observation, state, episode_start, deterministic)
        self.calls += 1
        actions = np.array(actions, dtype=np.float64).reshape(len(self.seeds), -1)
        for row, seed in enumerate(self.seeds):
            if seed == self.push_seed and self.calls >= self.PUSH_STEP:
                actions[row] = [1.0, 1.0, 1.0]
            if seed == self.nan_seed and self.calls == self.NAN_STEP:
                actions[row] = np.nan
        return (actions if len(self.seeds) > 1 else actions[0]), state

    def jacobian_estimates(self):
        return self.agent.jacobian_estimates()

    def move_conditions(self):
        return self.agent.move_conditions()


@needs_batches
def test_runs_failing_mid_episode_end_alone_with_the_single_paths_reasons():
    from vs_gym.stage import Stage

    # A carriage that can take the plate out of the view (the default stage cannot).
    options = {"n_trajectories": 2, "stage": Stage(lower=(-250.0, -20.0, -30.0), upper=(250.0, 20.0, 30.0))}
    seeds = [5, 6, 7, 8]
    push_seed, nan_seed = 6, 8
    vector = harness.make_vector_env(len(seeds), 3, "0.5", **options)
    agent = Misbehaving(harness.make_agent("RLS", vector, seed=seeds[0]), seeds, push_seed, nan_seed)
    batched = harness.run_batched_episodes(vector, agent, seeds)
    single = []
    for seed in seeds:
        env = harness.make_env(3, "0.5", **options)
        single.append(
            harness.run_episode(
                env, Misbehaving(harness.make_agent("RLS", env, seed=seed), [seed], push_seed, nan_seed), seed
            )
        )
    assert_same_records(batched, single)
    reasons = {seed: record["failure_reason"] for seed, record in zip(seeds, batched, strict=True)}
    assert "left the image" in reasons[push_seed]
    assert reasons[nan_seed] == f"non-finite action at step {Misbehaving.NAN_STEP}"
    assert reasons[5] == reasons[7] == ""
    assert batched[0]["completed"] and batched[2]["completed"] and not batched[1]["completed"]
    assert batched[1]["steps"] < batched[0]["steps"]


@needs_batches
def test_an_interrupted_batched_sweep_keeps_its_finished_batches(monkeypatch, tmp_path):
    # In one process: one batched episode per point count, both agents in it.
    config = CompareConfig(agents=("RLS", "ORACLE"), points=(2, 3), noise=("0",), seeds=3, trajectories=1)
    original, batches = harness.run_batched_episodes, []

    def interrupted_second(env, agent, seeds, **kwargs):
        if batches:
            raise KeyboardInterrupt
        batches.append(list(seeds))
        return original(env, agent, seeds, **kwargs)

    monkeypatch.setattr(harness, "run_batched_episodes", interrupted_second)
    with pytest.raises(KeyboardInterrupt):
        compare(config, out=tmp_path, jobs=1, figures=False)
    assert batches == [[0, 1, 2, 0, 1, 2]]
    assert len((tmp_path / "runs.jsonl").read_text().splitlines()) == 6  # the first point count's runs, one each
    monkeypatch.setattr(harness, "run_batched_episodes", original)
    compare(config, out=tmp_path, jobs=1, figures=False)
    assert len((tmp_path / "runs.jsonl").read_text().splitlines()) == 12


class Recording:
    """An agent's actions, step by step (one row per env), passed on unchanged."""

    def __init__(self, agent):
        self.agent, self.actions = agent, []

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        actions, state = self.agent.predict(observation, state, episode_start, deterministic)
        self.actions.append(np.array(actions, dtype=float).reshape(-1, 3))
        return actions, state

    def jacobian_estimates(self):
        return self.agent.jacobian_estimates()

    def move_conditions(self):
        return self.agent.move_conditions()


@needs_batches
@pytest.mark.parametrize("name", ["FUNDMAT", "FUNDMAT-HUBER", "KALMAN", "MCKF", "KALMAN-RG", "KALMAN-RGF"])
def test_a_batch_of_seeds_with_their_own_measurements_gives_the_single_runs(name):
    """Agents that read each seed's calibrated F or measured noise: per-env context values, batched."""
    assert harness.supports_batch(name)
    seeds = [11, 12, 13]
    vector = harness.make_vector_env(len(seeds), 3, "0.5", n_trajectories=2)
    agent = harness.make_agent(name, vector, seed=seeds)
    context = agent.context
    assert context.n_envs == len(seeds) and len(set(context.feature_noise_std.tolist())) == len(seeds)
    batched_agent = Recording(agent)
    batched = harness.run_batched_episodes(vector, batched_agent, seeds)
    singles, single_actions = [], []
    for seed in seeds:
        env = harness.make_env(3, "0.5", n_trajectories=2)
        single_agent = Recording(harness.make_agent(name, env, seed=seed))
        singles.append(harness.run_episode(env, single_agent, seed))
        single_actions.append(np.concatenate(single_agent.actions))
    assert_same_records(batched, singles)
    for row, actions in enumerate(single_actions):
        theirs = np.array([step[row] for step in batched_agent.actions[: len(actions)]])
        np.testing.assert_allclose(theirs, actions, rtol=0, atol=1e-9)
    # Each env's own values are the ones used: the contexts of other seeds give other runs.
    vector = harness.make_vector_env(len(seeds), 3, "0.5", n_trajectories=2)
    other = harness.run_batched_episodes(vector, harness.make_agent(name, vector, seed=seeds[::-1]), seeds)
    assert other[0]["index_2"] != batched[0]["index_2"]


@needs_batches
def test_the_jacobian_error_columns_are_those_of_the_truth_read_at_every_step(monkeypatch):
    """The harness computes the true Jacobians after the episode; the reference reads them step by step."""

    class TruthEveryStep(Recording):
        def __init__(self, agent, env):
            super().__init__(agent)
            self.env, self.errors = env, []

        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            result = super().predict(observation, state, episode_start, deterministic)
            (estimate,) = self.agent.jacobian_estimates()
            if estimate is not None:
                truth = self.env.unwrapped.true_jacobian()
                self.errors.append(float(np.linalg.norm(estimate - truth) / np.linalg.norm(truth)))
            return result

    summarised = []
    summary = harness.jacobian_summary
    monkeypatch.setattr(
        harness, "jacobian_summary", lambda errors, conditions: summarised.append(errors) or summary(errors, conditions)
    )
    for name, points in (("RLS", 2), ("3LAST", 3), ("FUNDMAT", 4), ("KALMAN", 5)):
        env = harness.make_env(points, "0.5", n_trajectories=3)
        agent = TruthEveryStep(harness.make_agent(name, env, seed=2), env)
        record = harness.run_episode(env, agent, 2)
        assert len(agent.errors) > 50
        assert summarised[-1] == agent.errors  # every step's error, to the bit
        assert record["jacobian_error_median"] == float(np.median(agent.errors))
        assert record["jacobian_error_p95"] == float(np.percentile(agent.errors, 95))


def test_true_jacobians_of_a_batch_of_poses_are_those_of_single_poses():
    """``rig.jacobian_many`` row for row is ``rig.jacobian`` (to the bit), whatever the batch's size."""
    for points in (2, 5):
        rig = harness.make_env(points, "0").unwrapped.rig
        poses = rig.stage.sample_positions(np.random.default_rng(points), 257)
        singles = np.array([rig.jacobian(pose) for pose in poses])
        for count in (1, 2, 7, 64, 257):
            np.testing.assert_array_equal(rig.jacobian_many(poses[:count]), singles[:count])


@pytest.mark.parametrize("capacity", [1, 256])  # 1: the rows grow at many steps; 256: never
def test_a_batch_recorder_gives_each_env_the_log_of_its_own_recorder(capacity):
    """``BatchEpisodeRecorder`` (one row of every env per step) against one ``EpisodeRecorder`` per env."""
    from vs_gym.metrics import BatchEpisodeRecorder, EpisodeRecorder

    count = 4
    vector = harness.make_vector_env(count, 3, "0.5", n_trajectories=2)
    batch = BatchEpisodeRecorder(count, 2, capacity=capacity)
    singles = [EpisodeRecorder(2) for _ in range(count)]
    rng = np.random.default_rng(0)
    observation, info = vector.reset(seed=[1, 2, 3, 4])
    counted = np.ones(count, dtype=bool)
    for step in range(140):
        batch.record(observation, info, None if step == 0 else counted)
        for index in np.flatnonzero(counted):
            singles[index].record(observation, info, env_index=index)
        if step == 70:
            counted[2] = False  # env 2 stops counting, as a failed run of a batch does
        observation, _, _, _, info = vector.step(rng.uniform(-0.3, 0.3, size=(count, 3)))
    for index, single in enumerate(singles):
        ours, theirs = batch.log(index), single.log()
        for field in ("features", "desired", "joints", "desired_joints", "moves", "features_detected"):
            np.testing.assert_array_equal(getattr(ours, field), getattr(theirs, field))
        np.testing.assert_array_equal(ours.desired_detected, theirs.desired_detected)
        assert len(theirs.features) > 20
    assert len(batch.log(2).features) < len(batch.log(1).features)
    with pytest.raises(ValueError, match="before tracking started"):
        BatchEpisodeRecorder(2, 1).log(0)


@needs_batches
@pytest.mark.parametrize(("name", "points"), [("3+REL", 2), ("10LASTW", 3), ("FUNDMAT", 4), ("RLS", 5), ("ORACLE", 3)])
def test_the_estimators_arrays_give_the_per_step_readings_of_estimates_and_move_conditions(monkeypatch, name, points):
    """The harness reads the library's agents through their estimator's arrays (move conditions after the
    episode); the reference is the public per-step interface (``jacobian_estimates()``,
    ``move_conditions()`` after every ``predict``), which a wrapper agent is read through."""
    summarised = []
    summary = harness.jacobian_summary
    monkeypatch.setattr(
        harness,
        "jacobian_summary",
        lambda errors, conditions: summarised.append((errors, conditions)) or summary(errors, conditions),
    )
    seeds = [3, 4, 5]
    env = harness.make_env(points, "0.5", n_trajectories=3)
    fast = harness.run_episode(env, harness.make_agent(name, env, seed=seeds[0]), seeds[0])
    reference = harness.run_episode(env, Recording(harness.make_agent(name, env, seed=seeds[0])), seeds[0])
    assert_same_records([fast], [reference])
    (errors, conditions), (their_errors, their_conditions) = summarised
    assert len(errors) > 50 and errors == their_errors
    np.testing.assert_array_equal(conditions, their_conditions)  # NaN where there is no move set
    has_move_set = name not in ("RLS", "ORACLE")
    assert np.isfinite(conditions).any() == has_move_set
    summarised.clear()
    vector = harness.make_vector_env(len(seeds), points, "0.5", n_trajectories=3)
    fast = harness.run_batched_episodes(vector, harness.make_agent(name, vector, seed=seeds), seeds)
    reference = harness.run_batched_episodes(vector, Recording(harness.make_agent(name, vector, seed=seeds)), seeds)
    assert_same_records(fast, reference)
    for (errors, conditions), (their_errors, their_conditions) in zip(
        summarised[: len(seeds)], summarised[len(seeds) :], strict=True
    ):
        assert errors == their_errors
        np.testing.assert_array_equal(conditions, their_conditions)


def test_units_come_longest_first_each_run_once_in_equal_batches(monkeypatch):
    config = CompareConfig(agents=("RLS", "FUNDMAT", "3LAST", "ORACLE"), points=(2, 5), seeds=5, trajectories=1)
    monkeypatch.setattr(comparison, "MAX_BATCH", 3)
    units = plan_units(config.tasks())
    runs = [task.key for unit in units for task in unit]
    assert sorted(runs) == sorted(task.key for task in config.tasks())  # every run, once
    if harness.supports_batch("RLS"):
        assert sorted({len(unit) for unit in units}) == [2, 3]  # 5 seeds in batches of at most 3: 3 + 2
    costs = [comparison.unit_cost(unit) for unit in units]
    assert costs == sorted(costs, reverse=True)
    assert units[0][0].agent == "FUNDMAT" and units[-1][0].agent in ("RLS", "ORACLE")
    # Among units of one cost, the one keeping a figure's path comes first (its figure is drawn early).
    keeps = [any(task.keep_path for task in unit) for unit in units]
    assert sum(keeps) == 4  # FUNDMAT and RLS (the figure agents compared) at 5 points, both noise levels
    for index in range(len(units) - 1):
        assert not (costs[index] == costs[index + 1] and keeps[index + 1] and not keeps[index])
    assert comparison.relative_run_cost("FUNDMAT") > comparison.relative_run_cost("3LAST(rcond=1e-3)") > 1.0
    assert comparison.relative_run_cost("RLS") == 1.0


@needs_batches
def test_every_noise_level_of_an_agent_runs_in_one_batch_with_the_records_of_single_episodes(monkeypatch):
    """Noise levels mixed in one batched episode (each env its own model, and each run's context
    measured with its own): KALMAN reads the noise measured at rest, FUNDMAT the weak calibration,
    ORACLE the privileged channel of every env."""
    noise = ("0", "0.5", "contaminated(outlier=5,p=0.05)")
    config = CompareConfig(agents=("KALMAN", "FUNDMAT", "ORACLE"), points=(3,), noise=noise, seeds=2, trajectories=2)
    units = plan_units(config.tasks(), workers=2)
    assert len(units) == 3 and all(sorted({task.noise for task in unit}) == sorted(config.noise) for unit in units)
    assert all(len(unit) == 6 for unit in units)
    batched = compare(config, jobs=1)
    monkeypatch.setattr(comparison, "BATCHED_SWEEPS", False)
    single = compare(config, jobs=1)
    assert_same_records(batched, single)
    # The measured noise differs between the levels, so a shared context would give other runs.
    kalman = [record for record in batched if record["agent"] == "KALMAN" and record["seed"] == 0]
    assert len({record["index_0"] for record in kalman}) == 3


def test_step_rows_keep_every_row_as_they_grow():
    from vs_gym.metrics import StepRows

    rows = StepRows(capacity=2)
    assert rows.get("values") is None
    rng = np.random.default_rng(1)
    written = [rng.normal(size=(3, 2)) for _ in range(9)]
    for step, values in enumerate(written):
        row = rows.add_row()
        assert row == step
        rows.put("values", row, values)
        if step >= 4:  # an array first written at a later step: the rows before are zeros
            rows.put("late", row, step % 2 == 0, bool)
    np.testing.assert_array_equal(rows.get("values"), np.stack(written))
    assert rows.get("late").dtype == bool and rows.get("late").tolist() == [False] * 4 + [True, False] * 2 + [True]


@needs_batches
def test_the_logs_after_a_batched_episode_hold_the_paths_seen_step_by_step():
    """``on_log``'s tracking steps (the figure runs' paths) are those an ``on_step`` reads at every step."""
    seeds = [3, 4]
    vector = harness.make_vector_env(len(seeds), 3, ["0", "0.5"], n_trajectories=2)
    joints, references = {0: [], 1: []}, {0: [], 1: []}

    def on_step(index, observation, info):
        if info["phase"][index] == "tracking":
            joints[index].append(observation["joints"][index].copy())
            references[index].append(info["desired_joints"][index].copy())

    logs = {}
    records = harness.run_batched_episodes(
        vector, harness.make_agent("RLS", vector, seed=seeds), seeds, on_step=on_step, on_log=logs.__setitem__
    )
    assert sorted(logs) == [0, 1]
    for index, record in enumerate(records):
        assert len(joints[index]) == record["tracking_steps"] == 60
        np.testing.assert_array_equal(logs[index].joints, np.array(joints[index]))
        np.testing.assert_array_equal(logs[index].desired_joints, np.array(references[index]))


class FailingAtOnce(Misbehaving):
    """Misbehaving's NaN action at the first step: a run that ends before it counted any step."""

    PUSH_STEP, NAN_STEP = 10**9, 1


@needs_batches
def test_a_run_of_a_batch_ending_before_its_first_step_gets_the_single_runs_record():
    seeds = [5, 6]
    vector = harness.make_vector_env(len(seeds), 2, "0.5", n_trajectories=1)
    agent = FailingAtOnce(harness.make_agent("KALMAN", vector, seed=seeds), seeds, None, 6)
    batched = harness.run_batched_episodes(vector, agent, seeds)
    single = []
    for seed in seeds:
        env = harness.make_env(2, "0.5", n_trajectories=1)
        agent = FailingAtOnce(harness.make_agent("KALMAN", env, seed=seed), [seed], None, 6)
        single.append(harness.run_episode(env, agent, seed))
    assert_same_records(batched, single)
    assert batched[1]["steps"] == 0 and batched[1]["failure_reason"] == "non-finite action at step 1"
    assert math.isnan(batched[1]["index_0"]) and batched[0]["completed"]


class RaisingAt:
    """An agent that raises ``LinAlgError`` at its ``step``-th ``predict`` (a numerical failure of a batched agent)."""

    def __init__(self, agent, step):
        self.agent, self.step, self.calls = agent, step, 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.calls += 1
        if self.calls == self.step:
            raise np.linalg.LinAlgError("singular by design")
        return self.agent.predict(observation, state, episode_start, deterministic)


@needs_batches
def test_agents_sharing_a_batch_get_their_own_records_and_one_that_raises_stops_alone():
    """Two agents on one vector env (each its slice, ORACLE's channels its own rows) against separate batches."""
    seeds, noise = [1, 2, 1, 2], ["0", "0", "0.5", "0.5"]
    vector = harness.make_vector_env(4, 3, noise, n_trajectories=2)
    drivers = []
    for name, envs in (("ORACLE", slice(0, 2)), ("KALMAN", slice(2, 4))):
        drivers.append((harness.make_agent(name, vector, seed=seeds[envs], envs=envs), envs))
    shared = harness.run_batched_episodes(vector, drivers, seeds)
    alone = []
    for name, envs in (("ORACLE", slice(0, 2)), ("KALMAN", slice(2, 4))):
        own = harness.make_vector_env(2, 3, noise[envs], n_trajectories=2)
        agent = harness.make_agent(name, own, seed=seeds[envs])
        alone += harness.run_batched_episodes(own, agent, seeds[envs])
    assert_same_records(shared, alone)
    # KALMAN raising at step 30: its envs stop there, ORACLE's run on to the same records.
    vector = harness.make_vector_env(4, 3, noise, n_trajectories=2)
    drivers = [
        (harness.make_agent("ORACLE", vector, seed=[1, 2], envs=slice(0, 2)), slice(0, 2)),
        (RaisingAt(harness.make_agent("KALMAN", vector, seed=[1, 2], envs=slice(2, 4)), 30), slice(2, 4)),
    ]
    with pytest.raises(harness.BatchFailed, match="singular by design") as failure:
        harness.run_batched_episodes(vector, drivers, seeds)
    assert failure.value.records[2:] == [None, None]
    assert_same_records(failure.value.records[:2], alone[:2])


@needs_batches
def test_privileged_channels_of_a_slice_give_its_envs_ground_truth_at_every_step():
    """The channels of an agent driving envs 2-3 of a shared vector env, step by step: the Jacobian
    against central finite differences of the features at each of its envs' poses, the references
    against single envs seeded as those envs and given the same actions."""
    seeds, envs = [5, 6, 7, 8], slice(2, 4)
    vector = harness.make_vector_env(4, 3, "0.5", n_trajectories=2)
    singles = [harness.make_env(3, "0.5", n_trajectories=2) for _ in range(2)]
    context = agents.AgentContext.from_env(vector, seed=seeds[envs], privileged=True, envs=envs)
    vector.reset(seed=seeds)
    for single, seed in zip(singles, seeds[envs], strict=True):
        single.reset(seed=seed)
    rig = singles[0].unwrapped.rig
    actions = np.random.default_rng(11).uniform(-0.5, 0.5, (25, 4, 3)).astype(np.float32)
    step = 1e-4
    for action in actions:
        jacobians, references = context.jacobian_source(), context.reference_source(2)
        assert jacobians.shape == (2, rig.n_features, 3)
        for row, (single, pose) in enumerate(zip(singles, vector.unwrapped.joints[envs], strict=True)):
            np.testing.assert_array_equal(pose, single.unwrapped.joints)
            for joint in range(3):
                offset = np.zeros(3)
                offset[joint] = step
                difference = (rig.features(pose + offset) - rig.features(pose - offset)) / (2 * step)
                np.testing.assert_allclose(jacobians[row][:, joint], difference, rtol=1e-6, atol=1e-6)
            np.testing.assert_array_equal(references[row], single.unwrapped.future_desired(2))
        vector.step(action)
        for single, single_action in zip(singles, action[envs], strict=True):
            single.step(single_action)
