"""Issue 10, the experiment side: crashes, lost work, results shown under another configuration,
errors that must be clear. Each test fails on the v0.1 code; small configurations throughout."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from xml.etree import ElementTree

import cv2
import numpy as np
import pytest
from scipy import stats

from agents.experiments import cli, comparison, harness, plots, report
from agents.experiments.comparison import CompareConfig, ResultStore, SkippedCellWarning, Task, compare

REPO = Path(__file__).resolve().parents[1]
ENVIRONMENT = {**os.environ, "PYTHONPATH": str(REPO)}
TINY = {"agents": ("ORACLE",), "points": (2,), "noise": (0.0,), "trajectories": 1}


def count_episodes(monkeypatch) -> list:
    calls = []
    original = harness.run_episode

    def counting(*args, **kwargs):
        calls.append(args[2])
        return original(*args, **kwargs)

    monkeypatch.setattr(harness, "run_episode", counting)
    return calls


# --- crashes and lost work ---------------------------------------------------------------------
def test_an_unguarded_user_script_runs_with_two_jobs(tmp_path):
    # The README's example saved as a script, without ``if __name__ == "__main__":``.
    script = tmp_path / "my_study.py"
    script.write_text(
        "from agents.experiments import compare\n"
        "records = compare(agents=['RLS', 'ORACLE'], points=[2], noise=[0], trajectories=1, seeds=2, jobs=2)\n"
        "print('records', len(records), sorted({r['seed'] for r in records}))\n"
    )
    result = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, env=ENVIRONMENT, cwd=tmp_path, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == ["records 4 [0, 1]"]  # the script ran once, not once per worker


def test_an_agent_registered_in_a_scripts_main_runs_in_process_with_a_warning(tmp_path):
    script = tmp_path / "my_agent.py"
    script.write_text(
        "import warnings\n"
        "import agents\n"
        "from agents.estimators import RLSEstimator\n"
        "from agents.experiments import compare\n"
        "class MyRLS(RLSEstimator):\n"
        "    pass\n"
        "agents.register('MYRLS', MyRLS)\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    records = compare(agents=['MYRLS', 'RLS'], points=[2], noise=[0], trajectories=1, jobs=2)\n"
        "print([r['agent'] for r in records], any('__main__' in str(w.message) for w in caught))\n"
    )
    result = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, env=ENVIRONMENT, cwd=tmp_path, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == ["['MYRLS', 'RLS'] True"]


def test_a_worker_that_dies_is_one_clear_error_and_the_finished_runs_are_kept(tmp_path):
    (tmp_path / "killer.py").write_text(
        "import os\n"
        "import agents\n"
        "from agents.estimators import RLSEstimator\n"
        "class Killer(RLSEstimator):\n"
        "    def update(self, move, envs=None):\n"
        "        os._exit(3)  # as the kernel's OOM killer would end it\n"
        "agents.register('KILLER', Killer)\n"
    )
    command = [sys.executable, "-m", "agents.experiments.cli", "compare", "--agents", "RLS,KILLER", "--import"]
    command += ["killer", "--points", "2", "--noise", "0", "--trajectories", "1", "--jobs", "2", "--quiet"]
    command += ["--out", str(tmp_path / "out")]
    result = subprocess.run(command, capture_output=True, text=True, env=ENVIRONMENT, cwd=tmp_path, timeout=120)
    assert result.returncode == 1
    assert "a worker process died" in result.stderr and "Traceback" not in result.stderr


def _children(pid: int) -> list[int]:
    children = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                command = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if int(fields[1]) == pid and b"spawn_main" in command:
                children.append(int(entry.name))
    return children


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_die_with_a_hard_killed_parent(tmp_path):
    command = [sys.executable, "-m", "agents.experiments.cli", "compare", "--agents", "FUNDMAT,RLS,KALMAN"]
    command += ["--points", "5", "--noise", "0.5", "--seeds", "20", "--jobs", "2", "--quiet", "--out", "out"]
    parent = subprocess.Popen(command, env=ENVIRONMENT, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    runs = tmp_path / "out" / "runs.jsonl"
    try:
        # Kill only once both workers have finished a run, so both ran their initializer: on a
        # loaded machine a worker may still be importing numpy seconds after it was spawned.
        workers: list[int] = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and parent.poll() is None:
            time.sleep(0.2)
            workers = _children(parent.pid)
            if len(workers) == 2 and runs.exists() and len(runs.read_text().splitlines()) >= 2:
                break
        assert len(workers) == 2, parent.stderr.read().decode() if parent.poll() is not None else workers
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 30
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        survivors = [pid for pid in workers if _alive(pid)]
    finally:
        for pid in _children(parent.pid):
            os.kill(pid, signal.SIGKILL)
        if parent.poll() is None:
            parent.kill()
    assert survivors == []


def test_a_worker_whose_parent_is_already_gone_exits():
    # The race guard of the worker initializer: the parent died before PR_SET_PDEATHSIG took effect.
    code = "from agents.experiments.comparison import _die_with_parent; _die_with_parent(-1); print('still here')"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENVIRONMENT, timeout=60)
    assert result.returncode == 1 and "still here" not in result.stdout


# --- one meaning of seeds ----------------------------------------------------------------------
def test_seeds_an_integer_is_a_count_in_python_and_on_the_command_line():
    assert CompareConfig(**TINY, seeds=3).seeds == (0, 1, 2)
    assert CompareConfig(**TINY, seeds=np.int64(3)).seeds == (0, 1, 2)
    assert CompareConfig(**TINY, seeds=[3]).seeds == (3,)
    assert CompareConfig(**TINY, seeds=(np.int64(4), 7)).seeds == (4, 7)
    assert CompareConfig(**TINY, seeds="3").seeds == (0, 1, 2) == cli.parse_seeds("3")
    args = cli.build_parser().parse_args(["compare", "--seeds", "3"])
    assert cli.config_from_arguments(args).seeds == (0, 1, 2)
    records = compare(**TINY, seeds=2, jobs=1)
    assert [record["seed"] for record in records] == [0, 1]
    for bad in (0, -1, True, 2.0, [-1], []):
        with pytest.raises(ValueError, match="seeds"):
            CompareConfig(**TINY, seeds=bad)


# --- one identity for every stored artefact ------------------------------------------------------
def test_a_records_identity_is_its_tasks_key_and_covers_every_setting():
    config = CompareConfig(**TINY)
    task = config.tasks()[0]
    record, _ = comparison.run_task(task)
    assert comparison.record_key(record) == task.key
    assert set(comparison.IDENTITY_FIELDS) <= set(record)
    # Each setting that changes a result changes the key (and so the path file's name).
    variants = {
        "law": "proportional",
        "feature_mode": "rendered",
        "trajectories": 2,
        "teach_noise": True,
        "runaway_feature_error_px": 10.0,
    }
    keys, files = {task.key}, {task.path_file}
    for name, value in variants.items():
        other = CompareConfig(**{**TINY, name: value}).tasks()[0]
        keys.add(other.key)
        files.add(other.path_file)
    assert len(keys) == len(files) == 1 + len(variants)


def test_a_figure_never_shows_a_path_of_another_configuration(tmp_path):
    settings = {"agents": ("RLS",), "points": (2,), "noise": (0.0,), "trajectories": 1, "figure_agents": ("RLS",)}
    compare(**settings, out=tmp_path, jobs=1, figures=False)
    first = CompareConfig(**settings).tasks()[0]
    kept = ResultStore(tmp_path).load_path(first)
    compare(**settings, law="proportional", out=tmp_path, jobs=1, figures=False)
    compare(**settings, out=tmp_path, jobs=1, figures=False)  # resumed: every run is there
    again = ResultStore(tmp_path).load_path(first)
    np.testing.assert_array_equal(again["joints"], kept["joints"])
    _, expected = comparison.run_task(first)  # the path of this configuration, computed anew
    np.testing.assert_allclose(again["joints"], expected["joints"], rtol=0, atol=1e-12)
    proportional = CompareConfig(**settings, law="proportional").tasks()[0]
    assert proportional.path_file != first.path_file
    assert np.abs(ResultStore(tmp_path).load_path(proportional)["joints"] - kept["joints"]).max() > 1e-6


# --- strict JSON, and nothing deleted -------------------------------------------------------------
def strict_loads(line: str) -> dict:
    def refuse(token):
        raise ValueError(token)

    return json.loads(line, parse_constant=refuse)


def test_runs_jsonl_is_strict_json_and_reads_nan_back(tmp_path):
    store = ResultStore(tmp_path)
    task = CompareConfig(**TINY).tasks()[0]
    record = {**task.identity, "index_0": math.nan, "index_2": math.inf, "failures": 1, "completed": False}
    record["index_1"] = np.float64(0.25)
    store.add(task, record, None)
    line = (tmp_path / "runs.jsonl").read_text().splitlines()[0]
    parsed = strict_loads(line)
    assert parsed["index_0"] is None and parsed["index_2"] is None and parsed["index_1"] == 0.25
    back = ResultStore(tmp_path).records[0]
    assert math.isnan(back["index_0"]) and math.isnan(back["index_2"]) and back["index_1"] == 0.25


def test_an_unreadable_line_is_set_aside_with_a_warning_never_deleted(tmp_path):
    compare(**TINY, seeds=2, out=tmp_path, jobs=1, figures=False)
    lines = (tmp_path / "runs.jsonl").read_text().splitlines(keepends=True)
    damaged = '{"agent": "ORACLE", "index_0": NaN}\n'  # the v0.1 form: not strict JSON
    (tmp_path / "runs.jsonl").write_text(lines[0] + damaged + "garbage\n" + lines[1])
    with pytest.warns(UserWarning, match="is an unreadable line") as caught:
        store = ResultStore(tmp_path)
    assert len(caught) == 2 and len(store.records) == 2
    assert (tmp_path / "runs.rejected.jsonl").read_text() == damaged + "garbage\n"
    assert (tmp_path / "runs.jsonl").read_text() == lines[0] + lines[1]


# --- errors that must be clear ---------------------------------------------------------------------
def test_out_on_a_file_or_an_impossible_path_is_refused_before_any_run(tmp_path, monkeypatch, capsys):
    calls = count_episodes(monkeypatch)
    a_file = tmp_path / "results.txt"
    a_file.write_text("not a directory")
    for out in (a_file, a_file / "sub"):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(["compare", "--agents", "ORACLE", "--points", "2", "--trajectories", "1", "--out", str(out)])
        assert exit_info.value.code == 2
        error = capsys.readouterr().err
        assert "out" in error and str(out) in error and "Traceback" not in error
        with pytest.raises(ValueError, match="out"):
            compare(**TINY, out=out, jobs=1)
    assert calls == []


def test_bad_settings_are_one_clear_error(capsys):
    bad = [
        ({"noise": None}, "noise must be a list"),
        ({"noise": [-1]}, "noise"),
        ({"agents": None}, "agents must be a list"),
        ({"agents": ["RLS", "RLS"]}, "agents must not repeat"),
        ({"agents": ["SB3:/no/such/run"]}, "/no/such/run"),
        ({"agents": ["RLS(forgetting_factor=0.9"]}, "NAME or NAME"),
        ({"points": "2,x"}, "points must hold integers"),
        ({"imports": ["no_such_module_here"]}, "cannot import module 'no_such_module_here'"),
        ({"runaway_feature_error_px": math.nan}, "runaway_feature_error_px"),
        ({"teach_noise": "yes"}, "teach_noise"),
        ({"agents": ["RLS(forgetting_factor=2)"]}, r"agents: 'RLS\(forgetting_factor=2\)': forgetting_factor must be"),
    ]
    for settings, message in bad:
        with pytest.raises(ValueError, match=message):
            CompareConfig(**{**TINY, **settings})
    for argv, message in (
        (["--agents", "SB3:/no/such/run"], "/no/such/run"),
        (["--noise", "0,-1"], "noise"),
        (["--import", "no_such_module_here"], "no_such_module_here"),
        (["--jobs", "0"], "--jobs must be an integer >= 1"),
        (["--index", "nope"], "--index (table groups) must be one of"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(["compare", "--quiet", *argv])
        assert exit_info.value.code == 2
        error = capsys.readouterr().err
        assert message in error and "Traceback" not in error
        # Told with the usage of the command given, not of `vs-gym` itself.
        assert "vs-gym compare: error: " in error and "usage: vs-gym compare" in error


def test_benchmark_has_no_noise_options_its_scenarios_set_the_noise(capsys):
    for argv in (["--noise", "0.5"], ["--teach-noise"]):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(["benchmark", "--quiet", *argv])
        assert exit_info.value.code == 2
        assert f"unrecognized arguments: {' '.join(argv)}" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["benchmark", "--help"])
    help_text = capsys.readouterr().out
    assert "--seeds" in help_text and "--noise" not in help_text and "--teach-noise" not in help_text
    # compare keeps both, refused beside --scenario with one line.
    with pytest.raises(SystemExit):
        cli.main(["compare", "--quiet", "--scenario", "paper", "--noise", "0.5"])
    assert "do not pass --noise or --teach-noise" in capsys.readouterr().err


def test_import_finds_a_module_in_the_working_directory(tmp_path):
    # As the console script runs: sys.path starts at the script's directory, not the user's.
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "vs_gym_console.py").write_text(
        "import sys\nfrom agents.experiments.cli import main\nsys.exit(main())\n"
    )
    work = tmp_path / "work"
    work.mkdir()
    (work / "mymodule.py").write_text("import sys\nprint('mymodule imported', file=sys.stderr)\n")
    command = [sys.executable, str(bin_dir / "vs_gym_console.py"), "compare", "--import", "mymodule"]
    command += ["--agents", "ORACLE", "--points", "2", "--noise", "0", "--trajectories", "1", "--jobs", "1", "--quiet"]
    result = subprocess.run(command, capture_output=True, text=True, env=ENVIRONMENT, cwd=work, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "mymodule imported" in result.stderr


def test_a_policy_trained_on_other_points_skips_those_cells_with_one_line_each(monkeypatch):
    monkeypatch.setattr(harness, "describe_sb3", lambda name: {"points": 3})
    built = []

    def make_agent(spec, env, law="predictive", seed=0, **options):
        built.append((spec, env.observation_space["features"].shape[0] // 4))  # 2 coordinates x 2 cameras
        return original(spec.replace("SB3:runs/ppo", "ORACLE"), env, law=law, seed=seed)

    original = harness.make_agent
    monkeypatch.setattr(harness, "make_agent", make_agent)
    with pytest.warns(SkippedCellWarning) as caught:
        records = compare(agents=["SB3:runs/ppo", "RLS"], points=[2, 3, 4], noise=[0], trajectories=1, jobs=1)
    assert [str(w.message) for w in caught] == [
        f"skipped: SB3:runs/ppo was trained on 3 points, not run on the {p}-point cells" for p in (2, 4)
    ]
    assert sorted(points for spec, points in built if spec.startswith("SB3:")) == [3]
    assert sorted((r["agent"], r["points"]) for r in records) == sorted(
        [("SB3:runs/ppo", 3), ("RLS", 2), ("RLS", 3), ("RLS", 4)]
    )
    text = report.format_table(records)
    assert "Failures: 0 of 4 runs." in text


def fake_train_run(directory: Path, points: int) -> Path:
    """A folder laid out as ``vs-gym train`` saves a run (describe_run reads only its configuration)."""
    directory.mkdir(parents=True)
    (directory / "model.zip").write_bytes(b"not read")
    (directory / "vecnormalize.pkl").write_bytes(b"not read")
    (directory / "config.yaml").write_text(f"algo: sac\nn_points: {points}\nnoise: [0.5]\n")
    return directory


def test_saved_policies_are_described_up_front(tmp_path, capsys):
    run = fake_train_run(tmp_path / "runs" / "sac", points=5)
    config = CompareConfig(agents=[f"SB3:{run}", "RLS"], points=[2, 5], noise=[0], trajectories=1)
    assert config.skipped_cells() == [f"skipped: SB3:{run} was trained on 5 points, not run on the 2-point cells"]
    assert [(task.agent, task.points) for task in config.tasks()] == [(f"SB3:{run}", 5), ("RLS", 5), ("RLS", 2)]
    (tmp_path / "broken").mkdir()
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["compare", "--agents", f"SB3:{tmp_path / 'broken'}", "--quiet"])
    assert exit_info.value.code == 2 and "is not a saved run" in capsys.readouterr().err


def test_agent_specs_with_options_keep_their_commas_and_their_label():
    args = cli.build_parser().parse_args(["compare", "--agents", "BROYDEN(alpha=0.2),RLS(forgetting_factor=0.98)"])
    config = cli.config_from_arguments(args)
    assert config.agents == ("BROYDEN(alpha=0.2)", "RLS(forgetting_factor=0.98)")
    records = compare(agents="BROYDEN(alpha=0.2),BROYDEN", points=[3], noise="0.5", trajectories=1, jobs=1)
    assert [record["agent"] for record in records] == ["BROYDEN(alpha=0.2)", "BROYDEN"]
    assert records[0]["index_2"] != records[1]["index_2"]  # the option reached the estimator
    with pytest.raises(ValueError, match="BROYDEN"):
        CompareConfig(**{**TINY, "agents": ["BROYDEN(no_such_option=1)"]})


def test_version():
    result = subprocess.run(
        [sys.executable, "-m", "agents.experiments.cli", "--version"], capture_output=True, text=True, env=ENVIRONMENT
    )
    assert result.returncode == 0 and result.stdout.strip() == f"vs-gym {cli.version()}"
    import vs_gym

    assert cli.version() == vs_gym.__version__


# --- figures with matplotlib --------------------------------------------------------------------
def test_joint_space_figure_is_3d_references_red_path_blue(tmp_path):
    from matplotlib.colors import to_rgba

    rng = np.random.default_rng(0)
    lower, upper = np.array([-60.0, -20.0, -30.0]), np.array([60.0, 20.0, 30.0])
    references = lower + (upper - lower) * rng.uniform(0.2, 0.8, size=(40, 3))
    path = {
        "joints": references + 0.5,
        "references": references,
        "lower": lower,
        "upper": upper,
        "joint_names": np.array(["carriage", "tilt", "roll"]),
        "joint_units": np.array(["mm", "deg", "deg"]),
    }
    figure = plots.joint_space_figure([("without noise", path), ("with noise", path)])
    panels = figure.axes
    assert len(panels) == 2 and all(axes.name == "3d" for axes in panels)
    axes = panels[0]
    (line,) = axes.get_lines()
    x, y, z = line.get_data_3d()
    np.testing.assert_array_equal(np.stack([x, y, z], axis=1), path["joints"])
    assert to_rgba(line.get_color()) == to_rgba("blue")
    (scatter,) = axes.collections
    np.testing.assert_array_equal(np.stack(scatter._offsets3d, axis=1), references)
    assert tuple(scatter.get_facecolor()[0]) == to_rgba("red")
    assert axes.get_xlim() == (-60.0, 60.0) and axes.get_zlabel() == "roll (deg)"
    written = plots.save_figure(figure, tmp_path / "figs" / "fig_joint_space_X", ("png", "svg", "pdf"))
    assert [p.name for p in written] == ["fig_joint_space_X.png", "fig_joint_space_X.svg", "fig_joint_space_X.pdf"]
    image = cv2.imread(str(written[0]))
    assert image is not None and image.shape[1] > image.shape[0]
    assert ElementTree.parse(written[1]).getroot().tag.endswith("svg")
    assert written[2].read_bytes().startswith(b"%PDF")


def test_index_chart_draws_means_with_their_95_percent_intervals():
    base = {"law": "predictive", "feature_mode": "projected", "trajectories": 1, "completed": True, "failures": 0}
    values = {("RLS", 0): [1.0, 1.4, 1.1], ("RLS", 1): [2.0, 2.5, 2.2], ("ORACLE", 0): [0.5, 0.6, 0.7]}
    records = [
        {**base, "agent": agent, "points": 3, "noise": "0.5", "seed": seed, "index_2": value}
        for (agent, _), runs in values.items()
        for seed, value in enumerate(runs)
    ]
    for record in records[3:6]:  # RLS's second group of runs: the 5-point cell
        record["points"] = 5
    cells = report.aggregate(records)
    figure = plots.index_chart(cells, "index_2", ["RLS", "ORACLE"], [3, 5], ["0.5"])
    (axes,) = figure.axes
    drawn = {}
    for container in axes.containers:
        marker, _, (bars,) = container
        x, y = marker.get_data()
        segment = bars.get_segments()[0]
        drawn[round(float(x[0]), 3)] = (float(y[0]), (segment[1][1] - segment[0][1]) / 2)
    for points, runs in {3: values[("RLS", 0)], 5: values[("RLS", 1)]}.items():
        mean = np.mean(runs)
        low, high = stats.t.interval(0.95, len(runs) - 1, loc=mean, scale=stats.sem(runs))
        x = round(0 + 0.6 * (([3, 5].index(points) + 0.5) / 2 - 0.5), 3)
        assert drawn[x][0] == pytest.approx(mean) and drawn[x][1] == pytest.approx((high - low) / 2)
    assert [label.get_text() for label in axes.get_xticklabels()] == ["RLS", "ORACLE*"]


# --- the Jacobian measured ------------------------------------------------------------------------
class Recording:
    """Wraps an agent and records, at each action, its estimate and the rig's true Jacobian."""

    def __init__(self, agent, env):
        self.agent, self.env, self.pairs = agent, env, []
        self.name = agent.name

    def __getattr__(self, name):
        return getattr(self.agent, name)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        result = self.agent.predict(observation, state, episode_start, deterministic)
        estimate = self.agent.jacobian_estimates()[0]
        if estimate is not None:
            self.pairs.append((np.array(estimate), self.env.unwrapped.true_jacobian()))
        return result


def test_the_jacobian_error_columns_are_the_relative_frobenius_errors_of_each_step():
    env = harness.make_env(3, 0.5, n_trajectories=1)
    wrapped = Recording(harness.make_agent("RLS", env, seed=0), env)
    record = harness.run_episode(env, wrapped, seed=0)
    errors = [np.sqrt(((e - t) ** 2).sum() / (t**2).sum()) for e, t in wrapped.pairs]
    assert len(errors) == record["steps"] - 3  # every step after the three exploratory moves
    assert record["jacobian_error_median"] == pytest.approx(np.median(errors), rel=1e-12)
    assert record["jacobian_error_p95"] == pytest.approx(np.percentile(errors, 95), rel=1e-12)
    assert 0 < record["jacobian_error_median"] < record["jacobian_error_p95"] < 1


def test_oracle_driven_by_the_harness_uses_the_live_true_jacobian_at_every_step():
    env = harness.make_env(5, 0.5, n_trajectories=2)
    wrapped = Recording(harness.make_agent("ORACLE", env, seed=0), env)
    record = harness.run_episode(env, wrapped, seed=0)
    assert len(wrapped.pairs) >= 60
    for estimate, truth in wrapped.pairs:
        np.testing.assert_allclose(estimate, truth, rtol=0, atol=1e-12)
    assert record["jacobian_error_p95"] < 1e-12
    assert Task("ORACLE", 2, "0", 0, CompareConfig(**TINY)).key[0] == "ORACLE"


def test_law_specs_are_checked_and_a_privileged_law_marks_every_agent(capsys):
    assert CompareConfig(**TINY, law="filtered(window=5)").law == "filtered(window=5)"
    for law, message in (("nope", "unknown law 'nope'"), ("predictive(window=5)", "unknown option")):
        with pytest.raises(ValueError, match=message):
            CompareConfig(**TINY, law=law)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["compare", "--law", "nope", "--quiet"])
    assert exit_info.value.code == 2 and "feedforward" in capsys.readouterr().err  # the valid laws listed
    assert report.display_names(["RLS", "ORACLE"], law="feedforward") == {"RLS": "RLS*", "ORACLE": "ORACLE*"}
    assert report.display_names(["RLS", "ORACLE"]) == {"RLS": "RLS", "ORACLE": "ORACLE*"}
