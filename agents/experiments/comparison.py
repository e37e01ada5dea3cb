"""The comparison of the paper's section 6: every agent on every point count, noise level and seed.

:func:`compare` runs the grid (agents x points x noise x seeds), one tracking episode per cell
and seed, and returns one record per run. Runs of the same seed are paired: every agent sees
the same trajectories, taught references, noise realisations and weak calibration.

Long runs behave: each finished run is appended at once to ``runs.jsonl`` and ``runs.csv`` in
the output directory, so an interrupted comparison (Ctrl-C, a killed process) keeps what it
finished, and a rerun over the same directory skips every run already there. Runs go to a pool
of spawned processes (``jobs``), or run in-process with ``jobs=1``.
"""

from __future__ import annotations

import concurrent.futures
import csv
import importlib
import json
import math
import multiprocessing
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

import agents
from agents.experiments import harness
from agents.experiments.progress import ProgressBar
from agents.laws import LAWS
from vs_gym.imaging import FEATURE_MODES

#: Agents of the joint-space figures (the paper's Figs. 2-4), when they are compared.
FIGURE_AGENTS = ("FUNDMAT", "RLS", "KALMAN")

#: Columns of ``runs.csv``, in order: what identifies a run, then its results.
CSV_COLUMNS = (
    "agent",
    "points",
    "noise",
    "seed",
    "law",
    "feature_mode",
    "trajectories",
    "index_0",
    "index_1",
    "index_2",
    "rms_feature_error_px",
    "max_feature_error_px",
    "index_0_noise_free",
    "failures",
    "failure_reason",
    "completed",
    "tracking_steps",
    "runaway_steps",
    "clipped_steps",
    "wall_time_s",
    "predict_time_s",
    "env_time_s",
)

RUNS_JSONL = "runs.jsonl"
RUNS_CSV = "runs.csv"
PATHS_DIR = "paths"


def default_agents() -> tuple[str, ...]:
    """Every registered agent, in the registry's order (the paper's eight, then ORACLE)."""
    return tuple(agents.available())


@dataclass(frozen=True)
class CompareConfig:
    """What a comparison runs. The defaults are the paper's experiment (section 6, Table 1).

    Attributes
    ----------
    agents : tuple of str
        Registered agent names, or ``SB3:PATH`` entries. Default: every registered agent.
    points : tuple of int
        Dot counts, each in 2..5. Default 2, 3, 4, 5.
    noise : tuple of float
        Added Gaussian noise (px), each >= 0; 0 leaves the detection error alone. Default 0, 0.5.
    seeds : tuple of int
        Seeds, each >= 0; one episode per agent, cell and seed. Default (0,): the paper ran
        one experiment; more seeds give confidence intervals.
    trajectories : int
        Linked trajectories per episode, >= 1. Default 50.
    law : str
        Control law, ``"predictive"`` (default) or ``"proportional"``.
    feature_mode : str
        ``"projected"`` (default) or ``"rendered"``.
    figure_agents : tuple of str
        Agents whose joint-space paths are kept for the figures (at the largest point count).
    imports : tuple of str
        Modules imported before agents are built, in this process and in every worker, so that
        agents registered by a user's module (``agents.register``) are known there too.
    runaway_feature_error_px : float
        Threshold of a runaway step (px), see :func:`agents.experiments.harness.run_episode`.
    """

    agents: tuple[str, ...] = field(default_factory=default_agents)
    points: tuple[int, ...] = (2, 3, 4, 5)
    noise: tuple[float, ...] = (0.0, 0.5)
    seeds: tuple[int, ...] = (0,)
    trajectories: int = 50
    law: str = "predictive"
    feature_mode: str = "projected"
    figure_agents: tuple[str, ...] = FIGURE_AGENTS
    imports: tuple[str, ...] = ()
    runaway_feature_error_px: float = harness.RUNAWAY_FEATURE_ERROR_PX

    def __post_init__(self):
        for name in ("agents", "points", "noise", "seeds", "figure_agents", "imports"):
            value = getattr(self, name)
            if isinstance(value, (str, int, float)):
                value = (value,)
            object.__setattr__(self, name, tuple(value))
        object.__setattr__(self, "noise", tuple(float(noise) for noise in self.noise))
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first invalid setting and its allowed values."""
        for module in self.imports:
            importlib.import_module(module)
        if not self.agents:
            raise ValueError("agents must name at least one agent")
        known = agents.available()
        for name in self.agents:
            if not (harness.is_sb3_spec(name) or name in known):
                raise ValueError(f"agents: unknown agent {name!r}; valid: {known} or SB3:PATH")
        if len(set(self.agents)) != len(self.agents):
            raise ValueError(f"agents must not repeat a name, got {list(self.agents)}")
        _check_values("points", self.points, lambda p: isinstance(p, (int, np.integer)) and 2 <= p <= 5, "2..5")
        _check_values("noise", self.noise, lambda s: math.isfinite(s) and s >= 0, "finite numbers >= 0 (px)")
        _check_values("seeds", self.seeds, lambda s: isinstance(s, (int, np.integer)) and s >= 0, "integers >= 0")
        if not (isinstance(self.trajectories, (int, np.integer)) and self.trajectories >= 1):
            raise ValueError(f"trajectories must be an integer >= 1, got {self.trajectories!r}")
        if self.law not in LAWS:
            raise ValueError(f"law must be one of {LAWS}, got {self.law!r}")
        if self.feature_mode not in FEATURE_MODES:
            raise ValueError(f"feature_mode must be one of {FEATURE_MODES}, got {self.feature_mode!r}")
        if not self.runaway_feature_error_px > 0:
            raise ValueError(f"runaway_feature_error_px must be > 0 (px), got {self.runaway_feature_error_px!r}")

    def tasks(self) -> list[Task]:
        """Every run of the comparison, largest point count first (longest runs first)."""
        figure_points = max(self.points)
        figure_agents = [name for name in self.agents if name in self.figure_agents] or list(self.agents[:1])
        tasks = []
        for points in sorted(self.points, reverse=True):
            for noise in self.noise:
                for seed in self.seeds:
                    for name in self.agents:
                        keep_path = points == figure_points and seed == self.seeds[0] and name in figure_agents
                        tasks.append(Task(name, int(points), noise, int(seed), self, keep_path))
        return tasks

    def to_json(self) -> dict:
        """The configuration as plain JSON values."""
        return {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(self).items()}


def _check_values(name, values, valid, allowed: str) -> None:
    if not values:
        raise ValueError(f"{name} must hold at least one value ({allowed})")
    for value in values:
        if isinstance(value, bool) or not valid(value):
            raise ValueError(f"{name} must be {allowed}, got {value!r}")
    if len(set(values)) != len(values):
        raise ValueError(f"{name} must not repeat a value, got {list(values)}")


@dataclass(frozen=True)
class Task:
    """One run: an agent on one cell (points, noise) and seed."""

    agent: str
    points: int
    noise: float
    seed: int
    config: CompareConfig
    keep_path: bool = False

    @property
    def key(self) -> tuple:
        """What identifies the run's result (see :func:`record_key`)."""
        return (
            self.agent,
            self.points,
            round(self.noise, 9),
            self.seed,
            self.config.law,
            self.config.feature_mode,
            self.config.trajectories,
        )

    @property
    def path_file(self) -> str:
        """File name of the run's joint-space path (``paths/...npz``)."""
        return f"{safe_file_name(self.agent)}_{self.points}pts_noise{self.noise:g}_seed{self.seed}.npz"

    @property
    def label(self) -> str:
        """Short description for the progress bar."""
        return f"{self.agent} {self.points} pts noise {self.noise:g} seed {self.seed}"


def record_key(record: dict) -> tuple:
    """The identity of a run's record: agent, points, noise, seed, law, feature mode, trajectories."""
    return (
        record["agent"],
        int(record["points"]),
        round(float(record["noise"]), 9),
        int(record["seed"]),
        record["law"],
        record["feature_mode"],
        int(record["trajectories"]),
    )


def run_task(task: Task) -> tuple[dict, dict | None]:
    """Run one task: build its env and agent, run the episode, return (record, path or None).

    The path, kept for the figure runs only, holds the joints and reference joints of every
    tracking step and the stage's ranges.
    """
    started = time.perf_counter()
    config = task.config
    env = harness.make_env(task.points, task.noise, config.feature_mode, config.trajectories)
    try:
        agent = harness.make_agent(task.agent, env, law=config.law, seed=task.seed)
        joints, references = [], []

        def keep(observation, info):
            if info.get("phase") == "tracking":
                joints.append(np.array(observation["joints"], dtype=float))
                references.append(np.array(info["desired_joints"], dtype=float))

        result = harness.run_episode(
            env,
            agent,
            task.seed,
            on_step=keep if task.keep_path else None,
            runaway_feature_error_px=config.runaway_feature_error_px,
        )
        stage = env.unwrapped.rig.stage
    finally:
        env.close()
    record = {
        "agent": task.agent,
        "points": task.points,
        "noise": task.noise,
        "seed": task.seed,
        "law": config.law,
        "feature_mode": config.feature_mode,
        "trajectories": config.trajectories,
        **result,
        "wall_time_s": time.perf_counter() - started,
    }
    path = None
    if task.keep_path:
        path = {
            "joints": np.array(joints).reshape(-1, 3),
            "references": np.array(references).reshape(-1, 3),
            "lower": stage.lower_array,
            "upper": stage.upper_array,
            "joint_names": np.array(stage.joint_names),
            "joint_units": np.array(stage.joint_units),
        }
    return record, path


def _init_worker(imports: tuple[str, ...]) -> None:
    for module in imports:
        importlib.import_module(module)


class ResultStore:
    """The runs finished in an output directory: ``runs.jsonl`` (the log) and ``runs.csv``.

    ``runs.jsonl`` is the source of truth: one record per line, flushed and synced as each run
    finishes. A line cut short by a killed process is ignored (that run is redone). Opening the
    store rewrites ``runs.csv`` from the valid records, then rows are appended as runs finish.
    Records of another configuration (law, feature mode, trajectories) stay in the files but
    are not used by a comparison that differs from them.
    """

    def __init__(self, directory):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        (self.directory / PATHS_DIR).mkdir(exist_ok=True)
        self.jsonl = self.directory / RUNS_JSONL
        self.csv = self.directory / RUNS_CSV
        self.records = self._read()
        self._keys = {record_key(record) for record in self.records}
        self._rewrite_csv()

    def _read(self) -> list[dict]:
        if not self.jsonl.exists():
            return []
        records, valid_text = [], []
        with self.jsonl.open() as stream:
            for line in stream:
                try:
                    record = json.loads(line)
                    record_key(record)
                except (ValueError, KeyError, TypeError):
                    continue
                if not line.endswith("\n"):
                    line += "\n"
                records.append(record)
                valid_text.append(line)
        # Drop a torn last line so that appends start on a fresh line.
        self.jsonl.write_text("".join(valid_text))
        return records

    def _rewrite_csv(self) -> None:
        temporary = self.csv.with_suffix(".csv.tmp")
        with temporary.open("w", newline="") as stream:
            writer = csv.DictWriter(stream, fieldnames=CSV_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(self.records)
        os.replace(temporary, self.csv)

    def finished(self, task: Task) -> bool:
        """Whether the task's record is here (and its path file, if it keeps one)."""
        if task.key not in self._keys:
            return False
        return not task.keep_path or (self.directory / PATHS_DIR / task.path_file).exists()

    def add(self, task: Task, record: dict, path: dict | None) -> None:
        """Store one finished run: its path file first, then its record (so a record implies its path)."""
        if path is not None:
            np.savez_compressed(self.directory / PATHS_DIR / task.path_file, **path)
        with self.jsonl.open("a") as stream:
            stream.write(json.dumps(record) + "\n")
            stream.flush()
            os.fsync(stream.fileno())
        with self.csv.open("a", newline="") as stream:
            csv.DictWriter(stream, fieldnames=CSV_COLUMNS, extrasaction="ignore").writerow(record)
        self.records.append(record)
        self._keys.add(record_key(record))

    def load_path(self, task: Task) -> dict | None:
        """The stored joint-space path of a figure run, or None."""
        file = self.directory / PATHS_DIR / task.path_file
        if not file.exists():
            return None
        with np.load(file) as data:
            return {key: data[key] for key in data.files}


def compare(
    config: CompareConfig | None = None,
    out=None,
    jobs: int | None = None,
    quiet: bool = True,
    **settings,
) -> list[dict]:
    """Run the comparison and return one record per run of the configuration.

    Parameters
    ----------
    config : CompareConfig, optional
        What to run; default the paper's experiment. Alternatively pass its fields as keyword
        arguments (``compare(agents=["RLS", "ORACLE"], points=[5], trajectories=5)``).
    out : path, optional
        Output directory: runs are stored there as they finish and skipped on a rerun, and the
        reports (table, figures, JSON) are written at the end (:func:`write_reports`). Without
        it, nothing is written and nothing is resumed.
    jobs : int, optional
        Worker processes (spawned); 1 runs in-process. Default: every core.
    quiet : bool
        No progress bar (default True for notebooks; the CLI shows one on a terminal).
    **settings
        Fields of :class:`CompareConfig`, when ``config`` is not given.

    Returns
    -------
    list of dict
        The records of every run of the configuration (resumed ones included), in task order;
        the keys are those of :func:`run_task` (see :data:`CSV_COLUMNS`).

    Raises
    ------
    KeyboardInterrupt
        When interrupted; the runs finished so far are stored in ``out``.
    """
    if config is None:
        config = CompareConfig(**settings)
    elif settings:
        raise ValueError(f"pass either config or settings, not both (got settings {sorted(settings)})")
    if jobs is None:
        jobs = os.cpu_count() or 1
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
    started = time.perf_counter()
    tasks = config.tasks()
    store = ResultStore(out) if out is not None else None
    results: dict[tuple, dict] = {}
    paths: dict[tuple, dict] = {}
    todo = []
    for task in tasks:
        if store is not None and store.finished(task):
            continue
        todo.append(task)
    progress = ProgressBar(len(todo), enabled=False if quiet else None)

    def finish(task: Task, record: dict, path: dict | None) -> None:
        if store is not None:
            store.add(task, record, path)
        results[task.key] = record
        if path is not None:
            paths[task.key] = path
        progress.update(task.label)

    try:
        if jobs == 1 or len(todo) <= 1:
            for task in todo:
                finish(task, *run_task(task))
        else:
            _run_parallel(todo, min(jobs, len(todo)), config.imports, finish)
    finally:
        progress.close()
    if store is not None:
        stored = {record_key(record): record for record in store.records}
        records = [stored[task.key] for task in tasks]
        write_reports(records, config, store, elapsed_s=time.perf_counter() - started, jobs=jobs, n_new=len(todo))
    else:
        records = [results[task.key] for task in tasks]
    return records


def _run_parallel(todo: list[Task], jobs: int, imports: tuple[str, ...], finish) -> None:
    context = multiprocessing.get_context("spawn")
    executor = concurrent.futures.ProcessPoolExecutor(
        max_workers=jobs, mp_context=context, initializer=_init_worker, initargs=(imports,)
    )
    try:
        futures = {executor.submit(run_task, task): task for task in todo}
        for future in concurrent.futures.as_completed(futures):
            finish(futures[future], *future.result())
    except BaseException:
        executor.shutdown(wait=False, cancel_futures=True)
        raise
    executor.shutdown(wait=True)


def package_versions() -> dict[str, str]:
    """Versions of Python and of the packages a comparison's results depend on."""
    import platform

    versions = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in ("vs_gym", "numpy", "scipy", "gymnasium", "cv2", "stable_baselines3", "torch"):
        module = sys.modules.get(name)
        if module is None and name not in ("stable_baselines3", "torch"):
            module = importlib.import_module(name)
        if module is not None:
            versions[name] = str(getattr(module, "__version__", "unknown"))
    return versions


def write_reports(records: list[dict], config: CompareConfig, store: ResultStore, elapsed_s: float, jobs: int, n_new):
    """Write the reports of a finished comparison into the store's directory.

    Files: ``table.md`` (Table 1 layout, ours and the paper's), ``comparison.json`` (the full
    configuration, package versions, timing and every cell's statistics), the joint-space figures
    ``fig_joint_space_<AGENT>.png`` and the index charts ``fig_<index>.png``.
    """
    from agents.experiments import plots, report

    directory = store.directory
    cells = report.aggregate(records)
    (directory / "table.md").write_text(report.format_table(records, config, paper=True, markdown=True) + "\n")
    summary = {
        "config": config.to_json(),
        "versions": package_versions(),
        "timing": {"elapsed_s": elapsed_s, "jobs": jobs, "runs": len(records), "runs_computed": n_new},
        "cells": [_finite_or_none(asdict(cell)) for cell in cells.values()],
    }
    (directory / "comparison.json").write_text(json.dumps(summary, indent=2) + "\n")
    for name, panels in _figure_panels(config, store).items():
        plots.save_png(directory / f"fig_joint_space_{safe_file_name(name)}.png", plots.joint_space_figure(panels))
    for index_name in report.INDEX_NAMES:
        image = plots.index_chart(cells, index_name, list(config.agents), list(config.points), list(config.noise))
        plots.save_png(directory / f"fig_{index_name}.png", image)


def _figure_panels(config: CompareConfig, store: ResultStore) -> dict[str, list]:
    panels: dict[str, list] = {}
    for task in config.tasks():
        if not task.keep_path:
            continue
        path = store.load_path(task)
        if path is not None:
            title = f"{task.agent}, {task.points} points, noise {task.noise:g} px (seed {task.seed})"
            panels.setdefault(task.agent, []).append((title, path))
    return panels


def safe_file_name(name: str) -> str:
    """``name`` with every character other than letters, digits and ``+-_`` replaced by ``_``."""
    return "".join(c if c.isalnum() or c in "+-_" else "_" for c in name)


def _finite_or_none(values: dict) -> dict:
    return {
        key: None if isinstance(value, float) and not math.isfinite(value) else value for key, value in values.items()
    }


__all__ = ["CSV_COLUMNS", "CompareConfig", "ResultStore", "Task", "compare", "run_task", "write_reports"]
