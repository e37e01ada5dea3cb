"""Learned agents on the leaderboard: provenance recorded by training, seeds refused, footnotes per row."""

from __future__ import annotations

import os
import warnings

import gymnasium as gym
import numpy as np
import pytest
import yaml

import agents

pytest.importorskip("stable_baselines3")
import torch  # noqa: E402

import vs_gym  # noqa: E402, F401
from agents.experiments import leaderboard, training  # noqa: E402
from agents.experiments.comparison import CompareConfig, compare  # noqa: E402
from agents.experiments.residual_task import ResidualTask  # noqa: E402
from agents.sb3_agent import describe_run, run_provenance  # noqa: E402

torch.set_num_threads(1)

TINY = {"n_points": 2, "n_trajectories": 1, "points_per_trajectory": 4}
SMOKE = {"learning_starts": 32, "batch_size": 16, "policy_kwargs": {"net_arch": [8]}}
#: A benchmark small enough for a test: two scenarios (one that changes the stage), one short run each.
SMALL = {"scenarios": "paper,wide-workspace", "points": (2,), "trajectories": 1, "jobs": 1}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny residual SAC on RLS: training seeds 40, 41 (two envs), evaluation seeds 70, 71."""
    out = tmp_path_factory.mktemp("learned") / "residual"
    config = training.TrainConfig(
        algo="sac", timesteps=64, noise=(0.0, 0.5), seed=40, eval_seed=70, eval_freq=64, eval_episodes=1,
        eval_trajectories=1, time_limit_minutes=5.0, residual_on="RLS", residual_penalty=0.25, out=str(out),
        hyperparams=SMOKE, **TINY,
    )  # fmt: skip
    training.fit(config)
    return out


def _proc_field(path, key):
    with open(path) as stream:
        for line in stream:
            name, _, value = line.partition(":")
            if name.strip() == key:
                return value.strip()
    return None


# --- what vs-gym train records --------------------------------------------------------------------
def test_training_records_seeds_budget_machine_and_load(run):
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["seeds"] == {"training": [40, 41], "evaluation": [70, 71]}
    machine = saved["machine"]
    if os.path.exists("/proc/cpuinfo"):
        assert machine["cpu_model"] == _proc_field("/proc/cpuinfo", "model name")
    assert machine["logical_cores"] == os.cpu_count() and machine["usable_cores"] == len(os.sched_getaffinity(0))
    assert machine["torch_threads"] == 1 and machine["versions"]["torch"] == str(torch.__version__)
    record = saved["training"]
    assert record["time_limit_minutes"] == 5.0 and record["trained_timesteps"] == 64
    assert 0 < record["elapsed_seconds"] < 300
    load = record["load_average"]
    assert len(load["start"]) == 3 and len(load["end"]) == 3 and load["samples"] >= 2
    assert load["min_1min"] <= load["mean_1min"] <= load["max_1min"]
    assert saved["residual"]["penalty"] == 0.25
    assert saved["code"]["vs_gym"] == vs_gym.__version__


def test_the_recorded_training_seeds_are_those_the_training_envs_reset_with(run):
    """Independently of the record: env i of the training setup starts as a raw env reset with seed i."""
    config = training.TrainConfig(seed=40, noise=(0.0, 0.5), out=str(run.parent / "unused"), **TINY)
    venv = training.make_vec_env(config, 2, config.seed, config.n_trajectories, {"norm_obs": False}, training=False)
    first = venv.reset()
    recorded = yaml.safe_load((run / "config.yaml").read_text())["seeds"]["training"]
    for index, seed in enumerate(recorded):
        raw = gym.make("vs_gym/StereoTracking-v0", noise_std=config.noise[index], **TINY)
        flat, _ = training.ServoingObservation(raw).reset(seed=seed)
        np.testing.assert_allclose(first[index], flat, rtol=1e-6)
        assert not np.allclose(first[1 - index], flat)  # the seeds tell the envs apart


def test_the_residual_penalty_subtracts_its_size_from_the_reward_and_changes_nothing_else():
    context_env = gym.make("vs_gym/StereoTracking-v0", noise_std=0.5, **TINY)
    context = agents.AgentContext.from_env(context_env, seed=3)
    tasks = [
        ResidualTask(gym.make("vs_gym/StereoTracking-v0", noise_std=0.5, **TINY), agents.make("RLS", context=context),
                     scale=0.2, penalty=penalty)
        for penalty in (0.0, 0.4)
    ]  # fmt: skip
    for task in tasks:
        task.reset(seed=8)
    rng = np.random.default_rng(0)
    for _ in range(3):
        residual = rng.uniform(-1, 1, 3).astype(np.float32)
        (flat_0, reward_0, *_), (flat_1, reward_1, *_) = (task.step(residual) for task in tasks)
        np.testing.assert_array_equal(flat_0, flat_1)
        assert reward_1 == pytest.approx(reward_0 - 0.4 * float(np.mean(residual.astype(np.float64) ** 2)), abs=1e-12)
    with pytest.raises(ValueError, match="penalty"):
        ResidualTask(context_env, agents.make("RLS", context=context), penalty=-0.1)


def test_the_penalty_is_an_option_of_residual_runs_only(tmp_path):
    names = training.OPTION_NAMES
    with pytest.raises(ValueError, match="--residual-penalty.*--residual-on"):
        training.check_config(training.TrainConfig(residual_penalty=0.1, out=str(tmp_path / "a")), names)
    with pytest.raises(ValueError, match="--residual-penalty"):
        training.check_config(training.TrainConfig(residual_on="RLS", residual_penalty=-1.0, out=str(tmp_path)), names)
    parser = __import__("argparse").ArgumentParser()
    training.add_arguments(parser)
    parsed = parser.parse_args(["--residual-on", "KALMAN", "--residual-penalty", "0.1"])
    assert training.config_from_args(parsed).residual_penalty == 0.1
    assert training.config_from_args(parser.parse_args([])).residual_penalty == 0.0


# --- the seed check ------------------------------------------------------------------------------
def test_a_learned_agent_is_refused_on_a_seed_it_trained_or_evaluated_on(run, tmp_path):
    spec = f"SB3:{run}"
    with pytest.raises(ValueError, match=r"training on 41") as error:
        leaderboard.benchmark([spec], seeds=(41, 1), out=tmp_path / "refused", **SMALL)
    assert "choose other --seeds" in str(error.value) and not (tmp_path / "refused").exists()  # before any run
    with pytest.raises(ValueError, match=r"evaluation on 71"):
        leaderboard.check_learned_seeds(["KALMAN", spec], (5, 71))
    assert leaderboard.check_learned_seeds(["KALMAN", spec], (0, 42, 69, 72)) == []


def test_the_command_line_refuses_it_with_one_line(run, tmp_path, capsys):
    from agents.experiments import cli

    with pytest.raises(SystemExit) as exit_status:
        cli.main(["benchmark", "--agents", f"DEFAULT,SB3:{run}", "--seeds", "70,", "--out", str(tmp_path / "b")])
    assert exit_status.value.code == 2
    assert "evaluation on 70" in capsys.readouterr().err and not (tmp_path / "b").exists()


def test_an_older_run_without_recorded_seeds_gets_them_derived_and_unknown_facts_shown_as_unknown(run, tmp_path):
    old = tmp_path / "old"
    old.mkdir()
    for name in ("model.zip", "vecnormalize.pkl"):
        (old / name).write_bytes((run / name).read_bytes())
    saved = yaml.safe_load((run / "config.yaml").read_text())
    for key in ("seeds", "machine", "code"):
        saved.pop(key)
    saved["training"].pop("load_average")
    (old / "config.yaml").write_text(yaml.safe_dump(saved))
    provenance = run_provenance(describe_run(old))
    assert provenance["seeds_source"] == "derived"
    assert provenance["training_seeds"] == [40, 41] and provenance["evaluation_seeds"] == [70, 71]
    with pytest.raises(ValueError, match="training on 40"):
        leaderboard.check_learned_seeds([f"SB3:{old}"], (40,))
    note = leaderboard.provenance_note(f"SB3:{old}", (0,))
    assert "machine unknown" in note and "load average unknown" in note and "derived" in note
    # Without its seed the seeds cannot be known: scored with a note, not refused.
    saved.pop("seed")
    (old / "config.yaml").write_text(yaml.safe_dump(saved))
    notes = leaderboard.check_learned_seeds([f"SB3:{old}"], (40,))
    assert len(notes) == 1 and "unknown" in notes[0]
    assert "trained on seeds unknown" in leaderboard.provenance_note(f"SB3:{old}", (40,))


# --- the rows and their footnotes -----------------------------------------------------------------
def test_learned_rows_carry_their_provenance_and_skip_a_stage_they_were_not_trained_for(run, tmp_path):
    spec = f"SB3:{run}"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        board = leaderboard.benchmark(["RLS", spec], seeds=(0,), out=tmp_path / "board", **SMALL)
    skipped = [str(w.message) for w in caught if "skipped" in str(w.message)]
    assert skipped == [f"skipped: {spec} was trained with joint_lower [-60.0, -20.0, -30.0] (mm, deg, deg); this "
                       "stage has [-90.0, -40.0, -60.0]: not run on scenario wide-workspace"]  # fmt: skip
    assert {record["scenario"] for record in board.records if record["agent"] == spec} == {"paper"}
    assert len(board.records) == 2 + 1
    markdown = board.markdown()
    assert markdown == (tmp_path / "board" / "leaderboard.md").read_text()
    rows = [line for line in markdown.splitlines() if line.startswith("|") and "SB3:residual" in line]
    assert len(rows) == 2 and all("SB3:residual [^L1] |" in line for line in rows)  # rank matrix, paper table
    assert leaderboard.expand_agents(f"DEFAULT,{spec}") == (*leaderboard.DEFAULT_AGENTS, spec)
    note = next(line for line in markdown.splitlines() if line.startswith("[^L1]: "))
    machine = yaml.safe_load((run / "config.yaml").read_text())["machine"]
    for part in (
        "SAC, residual on RLS (scale 0.2, penalty 0.25 px)",
        "trained on seeds 40, 41, evaluated during training on 70, 71;",
        "budget 5 min; trained 64 env steps in",
        f"machine {machine['cpu_model']}, {machine['usable_cores']} cores, torch threads 1, load average (1 min)",
        "no scoring seed seen in training or evaluation",
    ):
        assert part in note


def test_a_leaderboard_that_skipped_the_check_flags_the_seen_seeds(run):
    """``compare`` over several scenarios does not refuse; its leaderboard's footnote says so."""
    config = CompareConfig(agents=(f"SB3:{run}", "RLS"), seeds=(40,), scenarios="paper,latency", points=(2,),
                           trajectories=1)  # fmt: skip
    markdown = leaderboard.format_leaderboard(compare(config, jobs=1), config)
    assert "**WARNING: scored on seeds it has seen (training on 40): not an honest score**" in markdown
