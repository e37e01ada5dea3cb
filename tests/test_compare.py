"""The comparison harness, the ``vs-gym compare`` CLI and its outputs (small configurations)."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from xml.etree import ElementTree

import cv2
import numpy as np
import pytest
from scipy import stats

from agents.experiments import cli, comparison, harness, report
from agents.experiments.comparison import CSV_COLUMNS, CompareConfig, ResultStore, compare
from agents.experiments.paper_table import paper_value
from agents.experiments.progress import ProgressBar

REPO = Path(__file__).resolve().parents[1]
RUN_EPISODE = harness.run_episode
SMALL = {"agents": ("ORACLE", "RLS"), "points": (3,), "noise": (0.5,), "trajectories": 2}


def read_csv(path) -> list[dict]:
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


def count_episodes(monkeypatch, fail_after: int | None = None) -> list:
    """Patch the harness's run_episode to count calls (and raise KeyboardInterrupt after some)."""
    calls = []

    def counting(*args, **kwargs):
        if fail_after is not None and len(calls) == fail_after:
            raise KeyboardInterrupt
        calls.append(args[2])
        return RUN_EPISODE(*args, **kwargs)

    monkeypatch.setattr(harness, "run_episode", counting)
    monkeypatch.setattr(comparison, "BATCHED_SWEEPS", False)  # every run one run_episode
    return calls


# --- end to end ---------------------------------------------------------------------------
def test_cli_end_to_end_writes_every_output(tmp_path):
    out = tmp_path / "results"
    command = [sys.executable, "-m", "agents.experiments.cli", "compare", "--agents", "ORACLE,RLS", "--points", "3"]
    command += ["--noise", "0,0.5", "--trajectories", "2", "--seeds", "2", "--jobs", "2", "--out", str(out), "--paper"]
    environment = {**os.environ, "PYTHONPATH": str(REPO)}
    result = subprocess.run(command, capture_output=True, text=True, env=environment, cwd=tmp_path, timeout=120)
    assert result.returncode == 0, result.stderr

    rows = read_csv(out / "runs.csv")
    assert list(rows[0]) == list(CSV_COLUMNS)
    assert sorted((r["agent"], r["noise"], r["seed"]) for r in rows) == sorted(
        (a, n, s) for a in ("ORACLE", "RLS") for n in ("0", "0.5") for s in ("0", "1")
    )
    assert all(r["points"] == "3" and r["completed"] == "True" and r["failures"] == "0" for r in rows)

    # A run redone in this process gives the same indices as the spawned worker did.
    env = harness.make_env(3, 0.5, n_trajectories=2)
    again = harness.run_episode(env, harness.make_agent("RLS", env, seed=1), seed=1)
    stored = next(r for r in rows if (r["agent"], r["noise"], r["seed"]) == ("RLS", "0.5", "1"))
    for name in ("index_0", "index_1", "index_2"):
        assert float(stored[name]) == pytest.approx(again[name], rel=1e-12)

    summary = json.loads((out / "comparison.json").read_text())
    assert summary["config"]["agents"] == ["ORACLE", "RLS"]
    assert summary["config"]["seeds"] == [0, 1] and summary["config"]["trajectories"] == 2
    assert summary["versions"]["numpy"] == np.__version__
    assert summary["timing"]["runs"] == 8 == summary["timing"]["runs_computed"]
    assert len(summary["cells"]) == len(report.CELL_INDICES) * 2 * 2  # statistics x agents x noise levels

    for name in ("fig_index_0", "fig_index_1", "fig_index_2", "fig_jacobian_error_median", "fig_joint_space_RLS"):
        image = cv2.imread(str(out / f"{name}.png"))
        assert image is not None and image.ndim == 3 and image.shape[2] == 3 and min(image.shape[:2]) > 200
        assert ElementTree.parse(out / f"{name}.svg").getroot().tag.endswith("svg")

    lines = (out / "table.md").read_text().splitlines()
    table = [line for line in lines if line.startswith("| ")]
    header = [cell.strip() for cell in table[0].strip("|").split("|")]
    assert header == ["index", "algorithm", "3 pts", "3 pts 0.5px"]
    body = [[cell.strip() for cell in line.strip("|").split("|")] for line in table[1:]]
    ours = [row for row in body if row[1] in ("ORACLE*", "RLS") and row[0] in "012"]
    assert sorted((row[0], row[1]) for row in ours) == sorted((i, a) for i in "012" for a in ("ORACLE*", "RLS"))
    for row in ours:  # every cell: a mean with its confidence interval over the two seeds
        for cell in row[2:]:
            mean, half_width = cell.split("±")
            assert float(mean) > 0 and float(half_width) >= 0
    assert report.PRIVILEGED_NOTE in lines
    paper_rows = [row for row in body if row[1] == "(paper)"]
    assert [row[3] for row in paper_rows] == [f"{paper_value(f'index_{i}', 'RLS', 3, 0.5):.3g}" for i in range(3)]
    assert "3 pts 0.5px" in result.stdout and "Failures: 0 of 8 runs." in result.stdout


def test_cli_rejects_invalid_arguments_naming_them(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["compare", "--points", "7", "--quiet"])
    assert exit_info.value.code == 2
    assert "points must be an integer in [2, 5], got 7" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["compare", "--agents", "NOPE"])
    assert "NOPE" in capsys.readouterr().err


def test_parse_seeds_count_or_list():
    assert cli.parse_seeds("3") == (0, 1, 2)
    assert cli.parse_seeds("3,7") == (3, 7)
    assert cli.parse_seeds("7,") == (7,)
    with pytest.raises(ValueError, match="seeds"):
        cli.parse_seeds("0")
    with pytest.raises(ValueError, match="seeds"):
        cli.parse_seeds("a")
    with pytest.raises(ValueError, match="seeds must not repeat"):
        cli.parse_seeds("3,3")


def test_train_fails_clearly_without_the_training_module(monkeypatch):
    monkeypatch.setitem(sys.modules, "agents.experiments.training", None)
    with pytest.raises(SystemExit, match="training"):
        cli.main(["train"])


def test_compare_does_not_import_stable_baselines3():
    code = "import sys, agents.experiments.cli as c; c.build_parser(); print('stable_baselines3' in sys.modules)"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)}
    )
    assert result.stdout.strip() == "False", result.stderr


# --- pairing --------------------------------------------------------------------------------
def test_agents_on_the_same_seed_see_the_same_references_and_noise(monkeypatch):
    seen: dict[tuple, dict] = {}
    original = harness.run_episode

    def observed(env, agent, seed, on_step=None, **kwargs):
        rig = env.unwrapped.rig
        log = seen.setdefault((agent.name, seed), {"desired": [], "noise": [], "joints": []})

        def record(observation, info):
            log["joints"].append(observation["joints"].copy())
            log["desired"].append(observation["desired"].copy())
            log["noise"].append(observation["features"] - rig.features(observation["joints"]))
            if on_step is not None:
                on_step(observation, info)

        return original(env, agent, seed, on_step=record, **kwargs)

    monkeypatch.setattr(harness, "run_episode", observed)
    monkeypatch.setattr(comparison, "BATCHED_SWEEPS", False)  # every run one run_episode
    compare(**{**SMALL, "seeds": (0, 1)}, jobs=1)
    for seed in (0, 1):
        oracle, rls = seen[("ORACLE", seed)], seen[("RLS", seed)]
        assert len(oracle["noise"]) == len(rls["noise"]) == 3 + 2 * 30 + 1
        np.testing.assert_array_equal(np.array(oracle["desired"]), np.array(rls["desired"]))
        # Equal up to the rounding of measured - noise-free features at different poses.
        np.testing.assert_allclose(np.array(oracle["noise"]), np.array(rls["noise"]), rtol=0, atol=1e-9)
        # The agents moved differently: equal noise is not equal poses in disguise.
        assert np.abs(np.array(oracle["joints"]) - np.array(rls["joints"])).max() > 1e-3
        assert np.abs(np.array(oracle["noise"])).mean() > 0.3  # 0.5 px added, 0.1 px detection
    assert not np.allclose(np.array(seen[("RLS", 0)]["noise"]), np.array(seen[("RLS", 1)]["noise"]))
    assert not np.allclose(np.array(seen[("RLS", 0)]["desired"]), np.array(seen[("RLS", 1)]["desired"]))


# --- resumption and interruption -------------------------------------------------------------
def test_rerun_over_the_same_out_recomputes_nothing(tmp_path, monkeypatch):
    first = compare(**SMALL, out=tmp_path, jobs=1, figures=False)
    rows = read_csv(tmp_path / "runs.csv")
    calls = count_episodes(monkeypatch)
    second = compare(**SMALL, out=tmp_path, jobs=1, figures=False)
    assert calls == []
    assert read_csv(tmp_path / "runs.csv") == rows
    assert second == first
    # One more seed: only its runs are computed.
    third = compare(**{**SMALL, "seeds": (0, 1)}, out=tmp_path, jobs=1, figures=False)
    assert calls == [1, 1] and len(third) == 4 and len(read_csv(tmp_path / "runs.csv")) == 4


def test_interrupted_run_keeps_finished_rows_and_a_rerun_completes(tmp_path, monkeypatch):
    config = {**SMALL, "noise": (0.0, 0.5), "seeds": (0, 1)}  # 8 runs
    count_episodes(monkeypatch, fail_after=3)
    with pytest.raises(KeyboardInterrupt):
        compare(**config, out=tmp_path, jobs=1, figures=False)
    assert len(read_csv(tmp_path / "runs.csv")) == 3
    assert len((tmp_path / "runs.jsonl").read_text().splitlines()) == 3
    calls = count_episodes(monkeypatch)
    records = compare(**config, out=tmp_path, jobs=1, figures=False)
    assert len(calls) == 5 and len(records) == 8 and len(read_csv(tmp_path / "runs.csv")) == 8


def test_a_torn_last_line_of_a_killed_run_is_redone(tmp_path, monkeypatch):
    compare(**SMALL, out=tmp_path, jobs=1, figures=False)
    lines = (tmp_path / "runs.jsonl").read_text().splitlines(keepends=True)
    torn = lines[1][: len(lines[1]) // 2]
    (tmp_path / "runs.jsonl").write_text(lines[0] + torn)
    with pytest.warns(UserWarning, match="line 2 is a torn last line"):
        assert len(ResultStore(tmp_path).records) == 1
    assert (tmp_path / "runs.rejected.jsonl").read_text() == torn + "\n"  # kept aside, not deleted
    calls = count_episodes(monkeypatch)
    compare(**SMALL, out=tmp_path, jobs=1, figures=False)
    assert len(calls) == 1
    assert [json.loads(line)["agent"] for line in (tmp_path / "runs.jsonl").read_text().splitlines()] == [
        json.loads(lines[0])["agent"],
        json.loads(lines[1])["agent"],
    ]


# --- failures are counted and shown ---------------------------------------------------------
class ConstantAgent:
    """Always the same action: drives the stage off its path."""

    def __init__(self, action):
        self.action = np.asarray(action, dtype=np.float32)
        self.name = "CONSTANT"

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return self.action, state


def test_failures_are_counted_and_reported():
    env = harness.make_env(3, 0.0, n_trajectories=3)
    non_finite = harness.run_episode(env, ConstantAgent([np.nan, 0, 0]), seed=0)
    assert non_finite["failures"] == 1 and not non_finite["completed"]
    assert "non-finite action at step 1" in non_finite["failure_reason"]
    assert non_finite["tracking_steps"] == 0 and math.isnan(non_finite["index_0"])
    # Full speed on every joint: the stage ends at its limits, far from the references.
    runaway = harness.run_episode(env, ConstantAgent([1, 1, 1]), seed=0)
    assert runaway["failures"] == 1 and "runaway" in runaway["failure_reason"]
    good = harness.run_episode(env, harness.make_agent("ORACLE", env), seed=0)
    assert good["failures"] == 0 and good["completed"] and good["failure_reason"] == ""

    base = {"points": 3, "noise": "0", "law": "predictive", "feature_mode": "projected", "trajectories": 3}
    records = [
        {**base, **non_finite, "agent": "CONSTANT", "seed": 0},
        {**base, **runaway, "agent": "CONSTANT", "seed": 1},
        {**base, **good, "agent": "ORACLE", "seed": 0},
    ]
    cell = report.aggregate(records)[("index_2", "CONSTANT", 3, "0")]
    assert cell.n_runs == 2 and cell.n_failed == 2
    assert cell.n_completed == int(runaway["completed"])  # the cut-short run is not averaged in
    text = report.format_table(records)
    assert ("F2/2" if runaway["completed"] else "FAILED 2/2") in text
    assert "Failures: 2 of 3 runs." in text and "non-finite action" in text and "runaway" in text
    only_cut_short = report.format_table(records[:1] + records[2:])
    assert "FAILED 1/1" in only_cut_short


def test_runaway_steps_are_a_failure_even_when_the_run_completes():
    env = harness.make_env(3, 0.0, n_trajectories=2)
    record = harness.run_episode(env, harness.make_agent("ORACLE", env), seed=0, runaway_feature_error_px=1e-3)
    assert record["completed"] and record["failures"] == 1
    assert record["runaway_steps"] == record["steps"]  # every step's error exceeds a tiny threshold


# --- statistics, paper table, progress, plots ------------------------------------------------
def test_confidence_interval_is_students_t():
    values = [1.0, 2.5, 2.0, 4.0, 3.1]
    mean, half_width = report.confidence_interval(values)
    low, high = stats.t.interval(0.95, len(values) - 1, loc=np.mean(values), scale=stats.sem(values))
    assert mean == pytest.approx((low + high) / 2) and half_width == pytest.approx((high - low) / 2)
    assert math.isnan(report.confidence_interval([1.0])[1])


def test_paper_table_values_as_printed_in_the_paper():
    assert paper_value("index_0", "KALMAN", 2, 0.0) == 16.0
    assert paper_value("index_1", "3LAST", 2, 0.5) == 2.22
    assert paper_value("index_2", "FUNDMAT", 5, 0.5) == 0.29
    assert paper_value("index_2", "3LAST", 2, 0.5) == 7.08
    assert paper_value("index_2", "ORACLE", 5, 0.5) is None
    assert paper_value("index_2", "RLS", 5, 0.3) is None


def test_config_validation_names_the_argument():
    with pytest.raises(ValueError, match="noise"):
        CompareConfig(noise=(-1.0,))
    with pytest.raises(ValueError, match="trajectories"):
        CompareConfig(trajectories=0)
    with pytest.raises(ValueError, match="law"):
        CompareConfig(law="fast")
    with pytest.raises(ValueError, match="noise must be a list"):
        compare(agents=["ORACLE"], points=[2], noise=None, trajectories=1, jobs=1)
    with pytest.raises(ValueError, match="points must be an integer"):
        CompareConfig(points=[2.5])
    with pytest.raises(ValueError, match="trajectories must be an integer"):
        CompareConfig(trajectories=True)
    with pytest.raises(ValueError, match="jobs must be an integer"):
        compare(agents=["ORACLE"], points=[2], noise=[0.0], trajectories=1, jobs=1.0)
    with pytest.raises(ValueError, match="jobs"):
        compare(agents=["ORACLE"], points=[2], noise=[0.0], trajectories=1, jobs=0)


def test_default_agents_are_the_papers_eight_then_fixed_and_oracle():
    paper = "3LAST 3+REL 10LASTW 10+REL FUNDMAT BROYDEN RLS KALMAN".split()  # paper section 3.3
    assert CompareConfig().agents == (*paper, "FIXED", "ORACLE")


def test_display_names_of_saved_policies():
    assert report.display_name("SB3:runs/sac_30min/model.zip") == "SB3:sac_30min"
    assert report.display_name("SB3:runs/ppo_fast.zip") == "SB3:ppo_fast"
    assert report.display_name("SB3:runs/td3_run/") == "SB3:td3_run"
    assert report.display_name("FUNDMAT") == "FUNDMAT"
    # Two runs with the same folder name get distinct labels; the privileged agent its mark.
    labels = report.display_names(["SB3:a/ppo", "SB3:b/ppo/model.zip", "SB3:c/sac", "ORACLE", "RLS"])
    assert labels == {
        "SB3:a/ppo": "SB3:a/ppo",
        "SB3:b/ppo/model.zip": "SB3:b/ppo",
        "SB3:c/sac": "SB3:sac",
        "ORACLE": "ORACLE*",
        "RLS": "RLS",
    }


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_draws_on_a_terminal_within_80_columns():
    stream = Terminal()
    bar = ProgressBar(4, stream=stream)
    bar.update("FUNDMAT 5 pts")
    bar.update("RLS(forgetting_factor=0.98) 5 pts noise contaminated(p=0.02,outlier=5) seed 12")
    bar.close()
    assert "2/4" in stream.getvalue() and "RLS(" in stream.getvalue() and stream.getvalue().endswith("\n")
    assert all(len(line) <= 80 for line in stream.getvalue().replace("\r", "\n").splitlines())
    quiet = Terminal()
    ProgressBar(4, enabled=False, stream=quiet).update("x")
    assert quiet.getvalue() == ""


def test_progress_off_a_terminal_is_a_plain_line_every_few_seconds():
    now = [0.0]
    stream = io.StringIO()  # not a terminal: a CI log
    bar = ProgressBar(10, stream=stream, interval=5.0, clock=lambda: now[0])
    for second in range(1, 11):  # one run finished per second
        now[0] = float(second)
        bar.update("run")
    bar.close()
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue()
    assert lines == [
        "progress: 5/10 runs (50%), 00:05 elapsed, eta 00:05",
        "progress: 10/10 runs (100%), 00:10 elapsed, eta 00:00",
        "progress: 10/10 runs (100%), 00:10 elapsed, eta 00:00",
    ]


# --- figures drawn while the runs go on ------------------------------------------------------
def test_figures_drawn_while_the_runs_go_on_are_the_ones_drawn_at_the_end(monkeypatch, tmp_path):
    settings = {"agents": ("RLS", "ORACLE", "KALMAN"), "points": (2, 3), "noise": ("0", "0.5"), "trajectories": 2}
    drawn_in = []
    original = comparison._draw_joint_space

    def recording(config, store, agent):
        import threading

        drawn_in.append((agent, threading.current_thread().name))
        return original(config, store, agent)

    monkeypatch.setattr(comparison, "_draw_joint_space", recording)
    compare(**settings, out=tmp_path / "pool", jobs=2)  # the workers run, this process draws meanwhile
    assert sorted(drawn_in) == [("KALMAN", "vs-gym-figures"), ("RLS", "vs-gym-figures")]
    drawn_in.clear()
    compare(**settings, out=tmp_path / "alone", jobs=1)  # in-process: every figure at the end
    assert sorted(drawn_in) == [("KALMAN", "MainThread"), ("RLS", "MainThread")]
    names = sorted(path.name for path in (tmp_path / "alone").glob("fig_*.png"))
    assert names == sorted(path.name for path in (tmp_path / "pool").glob("fig_*.png"))
    assert "fig_joint_space_KALMAN.png" in names and "fig_index_0.png" in names
    for name in names:  # the same pixels, to the byte
        assert (tmp_path / "alone" / name).read_bytes() == (tmp_path / "pool" / name).read_bytes(), name


def test_a_figure_drawer_draws_stored_figures_at_once_and_raises_what_drawing_raised(monkeypatch, tmp_path):
    config = CompareConfig(**SMALL)
    compare(config, out=tmp_path, jobs=1, figures=False)
    store = ResultStore(tmp_path)
    drawer = comparison.FigureDrawer(config, store)  # every path is stored: drawn without waiting
    assert drawer.close() == {"RLS"} and (tmp_path / "fig_joint_space_RLS.png").exists()

    def broken(config, store, agent):
        raise RuntimeError("no fonts")

    monkeypatch.setattr(comparison, "_draw_joint_space", broken)
    with pytest.raises(RuntimeError, match="no fonts"):
        comparison.FigureDrawer(config, store).close()
    stopped = comparison.FigureDrawer(config, store)
    stopped.stop()  # an interrupted comparison: nothing raised, the thread ends
    stopped._thread.join(timeout=30)
    assert not stopped._thread.is_alive()
