"""The comparison of the paper's section 6: every agent on every point count, noise level and seed.

:func:`compare` runs the grid (agents x points x noise x seeds), one tracking episode per cell
and seed, and returns one record per run. Runs of the same seed are paired: every agent sees
the same trajectories, taught references, noise realisations and weak calibration.

Long runs behave: each finished run is appended at once to ``runs.jsonl`` (strict JSON, one
record a line) and ``runs.csv`` in the output directory, so an interrupted comparison (Ctrl-C,
a killed process) keeps what it finished, and a rerun over the same directory skips every run
already there. A run is identified by :data:`IDENTITY_FIELDS` (one definition, used for the
records, the resumption and the stored joint-space paths), so a result is never shown under
another configuration than the one it was computed under.

Runs go to a pool of spawned worker processes (``jobs``), or run in-process with ``jobs=1``.
The workers import only the project's modules (and ``imports``), never the caller's main
module, so an unguarded user script (no ``if __name__ == "__main__":``) works as written; and
they die with the process that started them, even when it is killed hard.

Batched sweeps. The runs of one agent at one point count (every seed at every noise level, in
one scenario) run as one batched episode where the agent supports it
(:func:`agents.experiments.harness.supports_batch`): the native vector env steps one env per
run, each with its run's seed and noise model, and one batched agent acts on all of them. Each
run still gets its own record, the one a single episode of it gives (a run that fails
mid-episode stops there, with the same reason, while the others go on), and a partly finished
comparison reruns only its missing runs. Estimators that read each run's weak calibration or
measured noise get them per env (the batch's context holds every run's, measured as when it
runs alone); saved policies run one episode per seed. The batches of different agents at one
point count are merged into one vector env, each agent driving its own envs, down to a few
units per worker (:func:`plan_units`): the one-seed table's 2-run batches then share the env's
steps and the harness's work.

Ray, for more than one machine (``backend="ray"``, ``vs-gym compare --backend ray``). The
units of work (a batch of runs of one agent and point count, or one run) become Ray tasks of
one CPU each; the records come back to this process as each task finishes and go into the same
resumable store, so Ctrl-C (or a lost node) keeps what finished, and a rerun does the rest, on Ray or not.
Without an address a local Ray instance of ``jobs`` CPUs is started for the comparison. To use
a cluster:

1. install the same vs-gym (``pip install "vs-gym[ray]"``), and any module named in
   ``imports``, on every node (the tasks import the project there; only the tasks and their
   records travel);
2. start Ray: ``ray start --head`` on one node, ``ray start --address=HEAD:6379`` on the
   others (or any Ray cluster launcher: ``ray up cluster.yaml``);
3. run the comparison on a node of the cluster with ``--backend ray --address auto`` (or
   ``--address HEAD:6379``), or from outside it through Ray Client,
   ``--address ray://HEAD:10001``. The output directory is written by this process only.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import hashlib
import importlib
import json
import math
import multiprocessing
import numbers
import os
import signal
import socket
import sys
import threading
import time
import types
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from agents.experiments import harness, scenarios
from agents.experiments.progress import ProgressBar
from vs_gym.validation import check_choice, check_integer, check_number, split_list

#: Agents of the joint-space figures (the paper's Figs. 2-4), when they are compared.
FIGURE_AGENTS = ("FUNDMAT", "RLS", "KALMAN")

#: What identifies a run: every setting that changes its result. The one definition of a run's
#: identity, used for the records, the resumption and the file names of the stored paths.
IDENTITY_FIELDS = (
    "agent",
    "points",
    "noise",
    "seed",
    "law",
    "feature_mode",
    "trajectories",
    "teach_noise",
    "runaway_feature_error_px",
    "scenario",
)

#: Results of a run, in the order of ``runs.csv`` after the identity.
RESULT_COLUMNS = (
    "index_0",
    "index_1",
    "index_2",
    "index_0_measured",
    "index_0_noise_free",
    "rms_feature_error_px",
    "max_feature_error_px",
    "jacobian_error_median",
    "jacobian_error_p95",
    "move_condition_median",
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

#: Columns of ``runs.csv``, in order: what identifies a run, then its results.
CSV_COLUMNS = IDENTITY_FIELDS + RESULT_COLUMNS

RUNS_JSONL = "runs.jsonl"
RUNS_CSV = "runs.csv"
#: Lines of ``runs.jsonl`` that could not be read, set aside (never deleted).
REJECTED_JSONL = "runs.rejected.jsonl"
PATHS_DIR = "paths"

#: Where the runs go: a pool of processes on this machine, or tasks on a Ray cluster.
BACKENDS = ("process", "ray")

#: Run every seed of a cell as one batched episode where the agent supports it (the records are
#: those of single episodes either way; False runs every seed alone, for checks and timings).
BATCHED_SWEEPS = True

#: Seconds between two checks of a worker that its parent process is still alive.
WATCHDOG_INTERVAL_S = 0.5


class WorkerError(RuntimeError):
    """A worker process died mid-run (killed, out of memory, a crash in compiled code)."""


class SkippedCellWarning(UserWarning):
    """A cell of the grid that an agent cannot run (for example a policy trained on other points)."""


#: The baselines of the default comparison beside the paper's eight: the constant Jacobian
#: (how much the task rewards estimation at all) and the true one (privileged, the upper bound).
BASELINE_AGENTS = ("FIXED", "ORACLE")


def default_agents() -> tuple[str, ...]:
    """The default agents: the paper's eight (its order, section 3.3), then FIXED and ORACLE.

    Agents registered beyond these (the robust estimators, a user's own) run when named
    (``agents=[...]``, ``--agents``): the default stays the paper's Table 1 plus its two
    reference points, and fast (``vs-gym compare`` with defaults in under a minute).
    """
    import agents
    from agents.experiments.paper_table import ALGORITHMS

    known = set(agents.available())
    return tuple(name for name in ALGORITHMS + BASELINE_AGENTS if name in known)


# --- the settings, parsed and checked the same way from Python and from the command line -------
def _entries(name: str, value) -> list:
    """A list setting's entries: a comma-separated string (the command line's syntax) or an iterable."""
    if value is None:
        raise ValueError(f"{name} must be a list or a comma-separated string, got None")
    if isinstance(value, str):
        return split_list(value, name)
    if isinstance(value, (numbers.Number, np.generic)):
        return [value]
    try:
        entries = list(value)
    except TypeError:
        raise ValueError(f"{name} must be a list or a comma-separated string, got {value!r}") from None
    if not entries:
        raise ValueError(f"{name} needs at least one value, got {value!r}")
    return entries


def _refuse_repeats(name: str, values) -> tuple:
    values = tuple(values)
    if len(set(values)) != len(values):
        raise ValueError(f"{name} must not repeat a value, got {list(values)}")
    return values


def _integer_entry(name: str, entry, low: int, high: int | None = None) -> int:
    if isinstance(entry, str):
        try:
            entry = int(entry.strip())
        except ValueError:
            raise ValueError(f"{name} must hold integers, got {entry!r}") from None
    return check_integer(name, entry, low=low, high=high)


def parse_points(value) -> tuple[int, ...]:
    """Dot counts: ``"2,3"``, ``[2, 3]`` or ``5``, each in 2..5."""
    return _refuse_repeats("points", (_integer_entry("points", p, 2, 5) for p in _entries("points", value)))


def parse_seeds(value) -> tuple[int, ...]:
    """Seeds: an integer N is a count (seeds 0..N-1); a list holds the seeds themselves.

    The command line's syntax is accepted too: ``"3"`` is seeds 0, 1, 2; ``"3,7"`` seeds 3 and
    7; ``"7,"`` seed 7 alone.

    >>> parse_seeds(3), parse_seeds([3]), parse_seeds("3,7")
    ((0, 1, 2), (3,), (3, 7))
    """
    if isinstance(value, str) and "," not in value:
        value = _integer_entry("seeds", value, 1)
    if isinstance(value, (numbers.Integral, np.integer)) and not isinstance(value, bool):
        count = check_integer("seeds (a number of seeds)", value, low=1)
        return tuple(range(count))
    return _refuse_repeats("seeds", (_integer_entry("seeds", s, 0) for s in _entries("seeds", value)))


def parse_noise(value) -> tuple[str, ...]:
    """Noise models: their canonical specs (:func:`harness.noise_spec`), e.g. ``("0", "0.5")``."""
    entries = _entries("noise", value)
    return _refuse_repeats("noise", (harness.noise_spec(entry) for entry in entries))


def parse_agents(value) -> tuple[str, ...]:
    """Agent specs as written (``"RLS"``, ``"BROYDEN(alpha=0.2)"``, ``"SB3:PATH"``), each checked."""
    entries = [str(entry).strip() if isinstance(entry, str) else entry for entry in _entries("agents", value)]
    for entry in entries:
        if not isinstance(entry, str):
            raise ValueError(f"agents must hold agent specs (strings), got {entry!r}")
        harness.check_agent_spec(entry)
    return _refuse_repeats("agents", entries)


@dataclass(frozen=True)
class CompareConfig:
    """What a comparison runs. The defaults are the paper's experiment (section 6, Table 1).

    Every list setting takes a list or the command line's comma-separated string
    (``points="2,3"``, ``agents="BROYDEN(alpha=0.2),RLS"``); it is parsed and checked once here,
    so the Python API and ``vs-gym compare`` give a setting the same meaning.

    Attributes
    ----------
    agents : tuple of str
        Agent specs: registered names with options (``"RLS(forgetting_factor=0.98)"``; the label
        in every table is the spec as written), or ``SB3:PATH`` of a saved policy. Default
        (:func:`default_agents`): the paper's eight, then FIXED and ORACLE.
    points : tuple of int
        Dot counts, each in 2..5. Default 2, 3, 4, 5.
    noise : tuple of str
        Added noise models, as specs of :func:`vs_gym.noise.make_noise` (a number is Gaussian
        noise of that standard deviation, px; ``"contaminated(p=0.02,outlier=5)"``); stored as
        the model's canonical spec. ``0`` leaves the detection error alone. Default 0, 0.5.
    seeds : tuple of int
        An integer N means seeds 0..N-1 (a count, as ``--seeds N``); a list holds the seeds,
        each >= 0. One episode per agent, cell and seed. Default 1 (seed 0): the paper ran one
        experiment; more seeds give confidence intervals.
    trajectories : int
        Linked trajectories per episode, >= 1. Default 50.
    law : str
        Control-law spec of the classical agents (:func:`agents.laws.make_law`):
        ``"predictive"`` (default, paper eq. 11), ``"proportional"``, ``"filtered(window=10)"``,
        ... A privileged law (``feedforward``) makes every classical agent privileged (marked).
    feature_mode : str
        ``"projected"`` (default) or ``"rendered"``.
    teach_noise : bool
        Put the added noise on the taught references too (the protocol of v0.1). Default False:
        the paper's protocol, the added noise corrupts only what the controller sees while
        servoing (paper.md section 6, "Reading (where the noise goes)").
    figure_agents : tuple of str
        Agents whose joint-space paths are kept for the figures (at the largest point count).
    imports : tuple of str
        Modules imported before agents are built, in this process and in every worker, so that
        agents registered by a user's module (``agents.register``) are known there too. An
        agent registered in a script's ``__main__`` is not: the workers never import it (put it
        in a module, or use ``jobs=1``).
    runaway_feature_error_px : float
        Threshold of a runaway step (px), see :func:`agents.experiments.harness.run_episode`.
    scenarios : tuple of str
        Named scenarios of :mod:`agents.experiments.scenarios` (``"outliers-2pct,latency"``,
        ``"all"``); default none. Each sets the added noise, the protocol and env options of
        its runs: with one scenario, ``noise`` and ``teach_noise`` are replaced by its own; with
        several, the comparison runs each under its own (:meth:`scenario_configs`). The scenario
        is part of every run's identity, so results of different scenarios never mix.
    """

    agents: tuple[str, ...] = field(default_factory=default_agents)
    points: tuple[int, ...] = (2, 3, 4, 5)
    noise: tuple[str, ...] = ("0", "0.5")
    seeds: tuple[int, ...] = (0,)
    trajectories: int = 50
    law: str = "predictive"
    feature_mode: str = "projected"
    teach_noise: bool = False
    figure_agents: tuple[str, ...] = FIGURE_AGENTS
    imports: tuple[str, ...] = ()
    runaway_feature_error_px: float = harness.RUNAWAY_FEATURE_ERROR_PX
    scenarios: tuple[str, ...] = ()

    def __post_init__(self):
        names = () if self.scenarios in (None, ()) else scenarios.parse_scenarios(self.scenarios)
        object.__setattr__(self, "scenarios", names)
        if names:
            chosen = [scenarios.get_scenario(name) for name in names]
            object.__setattr__(self, "noise", tuple(dict.fromkeys(scenario.noise for scenario in chosen)))
            object.__setattr__(self, "teach_noise", len(chosen) == 1 and chosen[0].teach_noise)
        imports = () if self.imports in (None, ()) else tuple(_entries("imports", self.imports))
        object.__setattr__(self, "imports", imports)
        for module in imports:
            import_user_module(module)
        object.__setattr__(self, "agents", parse_agents(self.agents))
        object.__setattr__(self, "points", parse_points(self.points))
        object.__setattr__(self, "noise", parse_noise(self.noise))
        object.__setattr__(self, "seeds", parse_seeds(self.seeds))
        object.__setattr__(self, "trajectories", check_integer("trajectories", self.trajectories, low=1))
        harness.check_law(self.law)
        check_choice("feature_mode", self.feature_mode, harness.FEATURE_MODES)
        check_choice("teach_noise", self.teach_noise, (False, True))
        object.__setattr__(self, "teach_noise", bool(self.teach_noise))
        figure_agents = () if not self.figure_agents else tuple(_entries("figure_agents", self.figure_agents))
        object.__setattr__(self, "figure_agents", figure_agents)
        threshold = check_number("runaway_feature_error_px", self.runaway_feature_error_px, 0, low_open=True, unit="px")
        object.__setattr__(self, "runaway_feature_error_px", threshold)
        harness.check_agents_build(self.agents, self.law, max(self.points))

    def validate(self) -> None:
        """Check the settings again (they are checked when the configuration is built)."""
        CompareConfig(**asdict(self))

    def skipped_cells(self) -> list[str]:
        """One line per (agent, point count) that the agent cannot run, saying why."""
        return [reason for _, _, reason in self._impossible()]

    def _impossible(self) -> list[tuple[str, int, str]]:
        if len(self.scenarios) > 1:  # per scenario (a stage of its own); a point count's reason once
            found = [entry for part in self.scenario_configs() for entry in part._impossible()]
            return list({entry[2]: entry for entry in found}.values())
        found = []
        for name in self.agents:
            trained = harness.sb3_points(name)
            if trained is None:
                continue
            stage = harness.sb3_stage_mismatch(name, self.env_options())
            if stage is not None:
                reason = f"skipped: {name} was trained with {stage}: not run on scenario {self.scenario}"
                found.extend((name, points, reason) for points in self.points)
                continue
            for points in self.points:
                if points != trained:
                    reason = f"skipped: {name} was trained on {trained} points, not run on the {points}-point cells"
                    found.append((name, points, reason))
        return found

    @property
    def scenario(self) -> str:
        """The scenario of a configuration of one scenario, "" without any (ValueError for several)."""
        if len(self.scenarios) > 1:
            raise ValueError(f"a configuration of {len(self.scenarios)} scenarios has no single scenario")
        return self.scenarios[0] if self.scenarios else ""

    def scenario_configs(self) -> list[CompareConfig]:
        """One configuration per scenario (its noise and protocol), or ``[self]`` for at most one."""
        if len(self.scenarios) <= 1:
            return [self]
        return [replace(self, scenarios=(name,)) for name in self.scenarios]

    def env_options(self) -> dict:
        """The env keywords of the configuration's scenario (none without one)."""
        return scenarios.get_scenario(self.scenario).env_kwargs() if self.scenario else {}

    def tasks(self) -> list[Task]:
        """Every run of the comparison, largest point count first (longest runs first), scenario by scenario."""
        if len(self.scenarios) > 1:
            return [task for part in self.scenario_configs() for task in part.tasks()]
        impossible = {(name, points) for name, points, _ in self._impossible()}
        figure_points = max(self.points)
        figure_agents = [name for name in self.agents if name in self.figure_agents] or list(self.agents[:1])
        tasks = []
        for points in sorted(self.points, reverse=True):
            for noise in self.noise:
                for seed in self.seeds:
                    for name in self.agents:
                        if (name, points) in impossible:
                            continue
                        keep_path = points == figure_points and seed == self.seeds[0] and name in figure_agents
                        tasks.append(Task(name, int(points), noise, int(seed), self, keep_path))
        return tasks

    def to_json(self) -> dict:
        """The configuration as plain JSON values."""
        return {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(self).items()}


def import_user_module(module: str) -> None:
    """Import ``module`` (an ``imports`` entry); ValueError naming it if it cannot be imported."""
    if not isinstance(module, str) or not module.strip():
        raise ValueError(f"imports must hold module names, got {module!r}")
    try:
        importlib.import_module(module.strip())
    except ImportError as error:
        raise ValueError(f"imports: cannot import module {module!r}: {error}") from None


def run_identity(source: dict) -> tuple:
    """The identity of a run (:data:`IDENTITY_FIELDS`), from a record or a task's identity dict.

    Raises KeyError for a record that lacks a field (a record of an older version: it is kept in
    the files but never taken for a run of today's configuration).
    """
    return (
        str(source["agent"]),
        int(source["points"]),
        str(source["noise"]),
        int(source["seed"]),
        str(source["law"]),
        str(source["feature_mode"]),
        int(source["trajectories"]),
        bool(source["teach_noise"]),
        round(float(source["runaway_feature_error_px"]), 9),
        # Runs stored before scenarios existed ran under none.
        str(source.get("scenario", "") or ""),
    )


def identity_digest(identity: tuple) -> str:
    """A short stable digest of a run's identity (for file names)."""
    return hashlib.sha256(json.dumps(list(identity)).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Task:
    """One run: an agent on one cell (points, noise) and seed, under a configuration."""

    agent: str
    points: int
    noise: str
    seed: int
    config: CompareConfig
    keep_path: bool = False

    @property
    def identity(self) -> dict:
        """The run's identity fields (:data:`IDENTITY_FIELDS`), as its record carries them."""
        config = self.config
        return {
            "agent": self.agent,
            "points": self.points,
            "noise": self.noise,
            "seed": self.seed,
            "law": config.law,
            "feature_mode": config.feature_mode,
            "trajectories": config.trajectories,
            "teach_noise": config.teach_noise,
            "runaway_feature_error_px": config.runaway_feature_error_px,
            "scenario": config.scenario,
        }

    @property
    def key(self) -> tuple:
        """What identifies the run's result: :func:`run_identity` of :attr:`identity`."""
        return run_identity(self.identity)

    @property
    def path_file(self) -> str:
        """File name of the run's joint-space path (``paths/...npz``), keyed by the whole identity."""
        return f"{safe_file_name(self.agent)}_{self.points}pts_{identity_digest(self.key)}.npz"

    @property
    def label(self) -> str:
        """Short description for the progress bar."""
        where = f"{self.config.scenario} " if self.config.scenario else ""
        return f"{where}{self.agent} {self.points} pts noise {self.noise} seed {self.seed}"


def record_key(record: dict) -> tuple:
    """The identity of a run's record (:func:`run_identity`)."""
    return run_identity(record)


def run_task(task: Task) -> tuple[dict, dict | None]:
    """Run one task: build its env and agent, run the episode, return (record, path or None).

    The path, kept for the figure runs only, holds the joints and reference joints of every
    tracking step, the stage's ranges and the run's identity.
    """
    started = time.perf_counter()
    config = task.config
    env = harness.make_env(
        task.points, task.noise, config.feature_mode, config.trajectories, config.teach_noise, **config.env_options()
    )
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
    record = {**task.identity, **result, "wall_time_s": time.perf_counter() - started}
    return record, (_path(task, stage, joints, references) if task.keep_path else None)


#: Most runs of one batched episode: larger batches gain little and leave fewer units to share out.
MAX_BATCH = 32

#: Batched units of different agents at one point count are merged (their agents then share one
#: vector env, :func:`run_batch`) only down to this many units per worker: fewer would leave
#: workers idle at the end.
UNITS_PER_WORKER = 2

#: Rough cost of a run of an agent, relative to one of a plain estimator (RLS, BROYDEN, FIXED),
#: by the class of its estimator (the first that matches); from the per-agent column of
#: ``benchmarks/compare_speed.py``. It only orders the units (:func:`plan_units`), so a stale
#: value costs a little balance between the workers, never a result.
RELATIVE_RUN_COST = (
    ("FundamentalMatrixEstimator", 5.0),  # the LM solve of the epipolar problem at every step
    ("LastMovesEstimator", 2.0),  # move selection and least squares over the history
    ("KalmanEstimator", 1.3),
)
#: The relative cost of a run of an agent whose estimator is unknown (a saved policy, a user's factory).
UNKNOWN_RUN_COST = 2.0


def relative_run_cost(spec: str) -> float:
    """The rough cost of one run of agent ``spec`` (:data:`RELATIVE_RUN_COST`), for scheduling only."""
    estimator = getattr(harness._registered_factory(spec), "estimator", None)
    if not isinstance(estimator, type):
        return UNKNOWN_RUN_COST
    names = {klass.__name__ for klass in estimator.__mro__}
    return next((cost for name, cost in RELATIVE_RUN_COST if name in names), 1.0)


def unit_cost(unit: tuple[Task, ...]) -> float:
    """The rough cost of a unit of :func:`plan_units` (the sum of its runs' relative costs x trajectories)."""
    costs = {agent: relative_run_cost(agent) for agent in {task.agent for task in unit}}
    return sum(costs[task.agent] for task in unit) * unit[0].config.trajectories


def _chunks(group: list[Task], size: int) -> list[tuple[Task, ...]]:
    """``group`` in consecutive chunks of at most ``size``, as equal as possible (20 seeds at 32: one of 20)."""
    count = -(-len(group) // size)
    bounds = [round(index * len(group) / count) for index in range(count + 1)]
    return [tuple(group[start:stop]) for start, stop in zip(bounds, bounds[1:], strict=False)]


def _merged(chunks: list[tuple[Task, ...]], parts: int) -> list[tuple[Task, ...]]:
    """Chunks of one point count (one agent each) merged into about ``parts`` units of similar cost, each of at
    most :data:`MAX_BATCH` runs, its chunks in their order (most costly first into the cheapest unit with room)."""
    bins: list[list[int]] = [[] for _ in range(min(parts, len(chunks)))]
    sizes, costs = [0] * len(bins), [0.0] * len(bins)
    for position in sorted(range(len(chunks)), key=lambda position: -unit_cost(chunks[position])):
        chunk = chunks[position]
        room = [index for index in range(len(bins)) if sizes[index] + len(chunk) <= MAX_BATCH or not bins[index]]
        if not room:
            bins.append([])
            sizes.append(0)
            costs.append(0.0)
            room = [len(bins) - 1]
        target = min(room, key=lambda index: costs[index])
        bins[target].append(position)
        sizes[target] += len(chunk)
        costs[target] += unit_cost(chunk)
    return [tuple(task for position in sorted(chosen) for task in chunks[position]) for chosen in bins if chosen]


def plan_units(tasks: list[Task], batched: bool = True, workers: int = 1) -> list[tuple[Task, ...]]:
    """The units of work of ``tasks``, longest first: a batch of runs at one point count, or one run.

    The runs of one agent at one point count (the same identity but for the noise model and
    the seed: every seed at every noise level) are batched when the agent supports batched
    episodes (:func:`agents.experiments.harness.supports_batch`), split into equal chunks of at
    most :data:`MAX_BATCH` runs, in the order of ``tasks`` (noise level by noise level); every
    other run is a unit of its own. The chunks of different agents at one point count are then
    merged into units of at most :data:`MAX_BATCH` runs (one vector env for several agents,
    each on its own runs: :func:`run_batch`): into one unit per point count for one worker, else
    down to about :data:`UNITS_PER_WORKER` units per worker of ``workers``. A partly finished
    comparison passes only its missing runs, so only they are run.

    The units are ordered by their estimated cost (:func:`unit_cost`), longest first, so that
    workers taking them in turn end together (the longest-processing-time rule); among units of
    the same cost, those that keep a figure's path come first (its figure can then be drawn
    while the others run), then the order of ``tasks``.
    """
    groups: dict[tuple, list[Task]] = {}
    for task in tasks:
        key = task.key
        groups.setdefault(key[:2] + key[4:], []).append(task)  # the identity but for the noise and seed
    units: list[tuple[Task, ...]] = []
    cells: dict[tuple, list[tuple[Task, ...]]] = {}  # batched chunks by the identity but for agent, noise, seed
    for key, group in groups.items():
        if batched and harness.supports_batch(group[0].agent, group[0].config.law):
            cells.setdefault(key[1:], []).extend(_chunks(group, MAX_BATCH))
        else:
            units += [(task,) for task in group]
    if cells:
        parts = 1 if workers <= 1 else -(-UNITS_PER_WORKER * workers // len(cells))
        for chunks in cells.values():
            units += _merged(chunks, parts)
    order = {task.key: position for position, task in enumerate(tasks)}
    return sorted(units, key=lambda unit: (-unit_cost(unit), not any(t.keep_path for t in unit), order[unit[0].key]))


def run_unit(unit: tuple[Task, ...]) -> list[tuple[dict, dict | None]]:
    """Run a unit of :func:`plan_units`: (record, path or None) per task, in order."""
    if len(unit) == 1:
        return [run_task(unit[0])]
    return run_batch(unit)


def _run_unit_with_imports(unit: tuple[Task, ...], imports: tuple[str, ...]) -> list[tuple[dict, dict | None]]:
    """:func:`run_unit` after importing ``imports`` (a Ray worker: agents registered by a user's module)."""
    for module in imports:
        importlib.import_module(module)
    return run_unit(unit)


def run_batch(tasks: tuple[Task, ...]) -> list[tuple[dict, dict | None]]:
    """Run the tasks of one point count (agents, seeds, noise levels) as one batched episode.

    The native vector env steps one env per task, each with its task's seed and noise model,
    and one batched agent per agent acts on its tasks' envs (the tasks of an agent are
    consecutive; :func:`agents.experiments.harness.run_batched_episodes`); each env's measured
    values (weak calibration, noise at rest) are those of its task run alone (measured on that
    env, with its own noise model), so each task gets the record and path that
    :func:`run_task` gives it. If a batched agent raises a numerical error, each of its
    tasks is run alone instead, so that the failing runs fail as they do alone.

    A record's ``wall_time_s`` is its run's predict and env times plus an even share of the
    rest of the batch's time (building the envs and agents, the harness, the scores).
    """
    started = time.perf_counter()
    first = tasks[0]
    config = first.config
    seeds = [task.seed for task in tasks]
    noises = [task.noise for task in tasks]
    env = harness.make_vector_env(
        len(tasks),
        first.points,
        noises if len(set(noises)) > 1 else first.noise,
        config.feature_mode,
        config.trajectories,
        config.teach_noise,
        **config.env_options(),
    )
    try:
        drivers = []
        for envs in _agent_slices(tasks):
            name = tasks[envs.start].agent
            # Each env's context is measured on it (its own noise model), as when its run is alone.
            agent_seeds = [task.seed for task in tasks[envs]]
            drivers.append((harness.make_agent(name, env, law=config.law, seed=agent_seeds, envs=envs), envs))
        kept = {index for index, task in enumerate(tasks) if task.keep_path}
        joints, references = {}, {}

        def keep(index, log):
            # The path of a figure run: the joints and reference joints of its tracking steps.
            if index in kept:
                joints[index] = [] if log is None else log.joints
                references[index] = [] if log is None else log.desired_joints

        try:
            results = harness.run_batched_episodes(
                env,
                drivers[0][0] if len(drivers) == 1 else drivers,
                seeds,
                runaway_feature_error_px=config.runaway_feature_error_px,
                on_log=keep if kept else None,
            )
        except harness.BatchFailed as failure:
            results = failure.records
        stage = env.env.unwrapped.rig.stage
    finally:
        env.close()
    batched = [result for result in results if result is not None]
    spent = sum(result["predict_time_s"] + result["env_time_s"] for result in batched)
    rest = (time.perf_counter() - started - spent) / max(len(batched), 1)
    finished = []
    for index, (task, result) in enumerate(zip(tasks, results, strict=True)):
        if result is None:  # its agent raised in the batch: run alone, it fails (or not) as it does alone
            finished.append(run_task(task))
            continue
        record = {**task.identity, **result, "wall_time_s": result["predict_time_s"] + result["env_time_s"] + rest}
        path = _path(task, stage, joints[index], references[index]) if index in kept else None
        finished.append((record, path))
    return finished


def _agent_slices(tasks: tuple[Task, ...]) -> list[slice]:
    """The slices of ``tasks`` of one agent each (consecutive tasks of the same agent)."""
    slices, start = [], 0
    for index in range(1, len(tasks) + 1):
        if index == len(tasks) or tasks[index].agent != tasks[start].agent:
            slices.append(slice(start, index))
            start = index
    return slices


def _path(task: Task, stage, joints: list, references: list) -> dict:
    """The stored joint-space path of a figure run."""
    return {
        "joints": np.array(joints).reshape(-1, 3),
        "references": np.array(references).reshape(-1, 3),
        "lower": stage.lower_array,
        "upper": stage.upper_array,
        "joint_names": np.array(stage.joint_names),
        "joint_units": np.array(stage.joint_units),
        "identity": np.array(json.dumps(list(task.key))),
    }


# --- strict JSON ------------------------------------------------------------------------------
def to_strict_json(record: dict) -> str:
    """One record as strict JSON: non-finite numbers (NaN, inf) are written as null."""
    clean = {}
    for key, value in record.items():
        if isinstance(value, (np.generic,)):
            value = value.item()
        if isinstance(value, float) and not math.isfinite(value):
            value = None
        clean[key] = value
    return json.dumps(clean, allow_nan=False)


def from_strict_json(line: str) -> dict:
    """A record of ``runs.jsonl``: null reads back as NaN. ValueError if the line is not a JSON object."""

    def refuse(token):
        raise ValueError(f"not strict JSON: {token}")

    record = json.loads(line, parse_constant=refuse)
    if not isinstance(record, dict):
        raise ValueError("a record must be a JSON object")
    return {key: math.nan if value is None else value for key, value in record.items()}


class ResultStore:
    """The runs finished in an output directory: ``runs.jsonl`` (the log) and ``runs.csv``.

    ``runs.jsonl`` is the source of truth: one strict-JSON record per line (NaN written as
    null), flushed and synced as each run finishes. A line that cannot be read (a torn last line
    of a killed process, or a line damaged by hand) is moved to ``runs.rejected.jsonl`` with a
    warning, never deleted; its run is redone. Opening the store rewrites ``runs.csv`` from the
    valid records, then rows are appended as runs finish. Records of another configuration stay
    in the files but are used only by a comparison with the same run identity.

    Raises
    ------
    ValueError
        If ``directory`` is an existing file or cannot be created or written.
    """

    def __init__(self, directory):
        self.directory = check_output_directory(directory)
        (self.directory / PATHS_DIR).mkdir(exist_ok=True)
        self.jsonl = self.directory / RUNS_JSONL
        self.csv = self.directory / RUNS_CSV
        self.rejected = self.directory / REJECTED_JSONL
        self.records = self._read()
        #: The last record of each run identity (records of an older version, without one, are left out).
        self._latest: dict[tuple, dict] = {}
        for record in self.records:
            with contextlib.suppress(KeyError, TypeError, ValueError):
                self._latest[record_key(record)] = record
        self._rewrite_csv()

    def _read(self) -> list[dict]:
        if not self.jsonl.exists():
            return []
        text = self.jsonl.read_text()
        lines = text.splitlines(keepends=True)
        records, valid, rejected = [], [], []
        for number, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                records.append(from_strict_json(line))
            except ValueError as error:
                torn = number == len(lines) and not line.endswith("\n")
                rejected.append((number, line if line.endswith("\n") else line + "\n", torn, error))
                continue
            valid.append(line if line.endswith("\n") else line + "\n")
        if rejected:
            with self.rejected.open("a") as stream:
                stream.writelines(line for _, line, _, _ in rejected)
            for number, _, torn, error in rejected:
                what = "a torn last line (a run cut short)" if torn else f"an unreadable line ({error})"
                warnings.warn(
                    f"{self.jsonl}: line {number} is {what}; set aside in {self.rejected}, its run will be redone",
                    stacklevel=3,
                )
            temporary = self.jsonl.with_suffix(".jsonl.tmp")
            temporary.write_text("".join(valid))
            os.replace(temporary, self.jsonl)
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
        if task.key not in self._latest:
            return False
        return not task.keep_path or (self.directory / PATHS_DIR / task.path_file).exists()

    def add(self, task: Task, record: dict, path: dict | None) -> None:
        """Store one finished run: its path file first, then its record (so a record implies its path)."""
        self.add_many([(task, record, path)])

    def add_many(self, finished) -> None:
        """Store finished runs ``(task, record, path or None)`` (a unit's): path files first, then the records.

        The records are appended to ``runs.jsonl`` as one write and synced once (the runs of a
        batched unit finish at once); a process killed meanwhile leaves whole lines and at
        most one torn last line, which the next opening sets aside (its run is redone).
        """
        finished = list(finished)
        for task, _, path in finished:
            if path is not None:
                np.savez_compressed(self.directory / PATHS_DIR / task.path_file, **path)
        with self.jsonl.open("a") as stream:
            stream.write("".join(to_strict_json(record) + "\n" for _, record, _ in finished))
            stream.flush()
            os.fsync(stream.fileno())
        with self.csv.open("a", newline="") as stream:
            csv.DictWriter(stream, fieldnames=CSV_COLUMNS, extrasaction="ignore").writerows(
                record for _, record, _ in finished
            )
        for _, record, _ in finished:
            self.records.append(record)
            self._latest[record_key(record)] = record

    def record(self, task: Task) -> dict:
        """The stored record of a task (the last one, if a run was stored twice)."""
        return self._latest[task.key]

    def load_path(self, task: Task) -> dict | None:
        """The stored joint-space path of a figure run, or None (also if it is another run's)."""
        file = self.directory / PATHS_DIR / task.path_file
        if not file.exists():
            return None
        with np.load(file) as data:
            path = {key: data[key] for key in data.files}
        if "identity" not in path or tuple(json.loads(str(path["identity"]))) != tuple(
            json.loads(json.dumps(task.key))
        ):
            return None
        return path


def check_output_directory(directory) -> Path:
    """``directory`` as a Path, created if needed; ValueError if it is a file or cannot be written."""
    if directory is None or (isinstance(directory, str) and not directory.strip()):
        raise ValueError(f"out must be a directory path, got {directory!r}")
    path = Path(directory)
    if path.exists() and not path.is_dir():
        raise ValueError(f"out must be a directory, but {str(path)!r} is an existing file")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ValueError(f"out: cannot create the directory {str(path)!r}: {error.strerror or error}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"out: the directory {str(path)!r} is not writable")
    return path


def compare(
    config: CompareConfig | None = None,
    out=None,
    jobs: int | None = None,
    quiet: bool = True,
    figures: bool = True,
    backend: str = "process",
    address: str | None = None,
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
        reports (table, figures, JSON) are written at the end (:func:`write_reports`). Checked
        before any run. Without it, nothing is written and nothing is resumed.
    jobs : int, optional
        Worker processes (spawned; they import neither the caller's main module nor anything
        but the project and ``imports``, and die with this process); 1 runs in-process.
        Default: every core.
    quiet : bool
        No progress (default True for notebooks; the CLI shows it: a bar on a terminal, a plain
        line every few seconds otherwise).
    figures : bool
        With ``out``, also draw the figures (default True; they take about a second).
    backend : str
        ``"process"`` (default): a pool of ``jobs`` worker processes on this machine (in-process
        with ``jobs=1``). ``"ray"``: batches of runs are Ray tasks (needs the ``ray`` extra),
        on a local Ray instance of ``jobs`` CPUs, or on the cluster at ``address``; their
        records stream into ``out`` as they finish, as with the pool (see the module notes).
    address : str, optional
        With ``backend="ray"``: the Ray cluster to use (``"auto"``, ``"HOST:6379"``, or
        ``"ray://HOST:10001"`` for Ray Client), passed to ``ray.init``. Default: start a local
        instance (stopped at the end). ``jobs``, if given, caps the runs in flight there too.
    **settings
        Fields of :class:`CompareConfig`, when ``config`` is not given.

    Returns
    -------
    list of dict
        The records of every run of the configuration (resumed ones included), in task order;
        the keys are :data:`CSV_COLUMNS`. Cells an agent cannot run (a saved policy trained on
        another point count) are skipped, each with a :class:`SkippedCellWarning`.

    Raises
    ------
    ValueError
        For an invalid setting, ``jobs``, ``backend``, ``address`` or ``out`` (before any run),
        or ``backend="ray"`` without Ray installed.
    WorkerError
        If a worker process died mid-run; the runs finished so far are stored in ``out``.
    ConnectionError
        With ``address``, if no Ray cluster can be joined there (before any run).
    KeyboardInterrupt
        When interrupted; the runs finished so far are stored in ``out``.
    """
    if config is None:
        config = CompareConfig(**settings)
    elif settings:
        raise ValueError(f"pass either config or settings, not both (got settings {sorted(settings)})")
    elif not isinstance(config, CompareConfig):
        raise ValueError(f"config must be a CompareConfig, got {config!r}")
    jobs_given = jobs is not None
    jobs = (os.cpu_count() or 1) if jobs is None else check_integer("jobs", jobs, low=1)
    check_backend(backend, address)
    in_main = [spec for spec in config.agents if harness.registered_in_main(spec)]
    if (jobs > 1 or backend == "ray") and in_main:
        warnings.warn(
            f"agent(s) {in_main} are registered in the script's __main__, which worker processes do not "
            "import: running in this process (jobs=1); register them in a module and pass imports=[...] "
            "to use every core",
            stacklevel=2,
        )
        jobs, backend = 1, "process"
    store = ResultStore(out) if out is not None else None
    for reason in config.skipped_cells():
        warnings.warn(reason, SkippedCellWarning, stacklevel=2)
    started = time.perf_counter()
    tasks = config.tasks()
    results: dict[tuple, dict] = {}
    todo = [task for task in tasks if store is None or not store.finished(task)]
    progress = ProgressBar(len(todo), enabled=False if quiet else None)

    def finish(unit: tuple[Task, ...], finished: list[tuple[dict, dict | None]]) -> None:
        """Store the runs of a finished unit, (record, path) per task, and show them."""
        if store is not None:
            store.add_many((task, record, path) for task, (record, path) in zip(unit, finished, strict=True))
            if drawer is not None:
                drawer.stored(unit)
        for task, (record, _) in zip(unit, finished, strict=True):
            results[task.key] = record
            progress.update(task.label)

    units = plan_units(todo, batched=BATCHED_SWEEPS, workers=jobs)
    in_process = backend != "ray" and (jobs == 1 or len(units) <= 1)
    # Runs in other processes leave this one idle: it draws the figures meanwhile.
    drawer = None
    if store is not None and figures and not in_process and len(config.scenarios) <= 1:
        drawer = FigureDrawer(config, store)
    try:
        if backend == "ray":
            _run_ray(units, jobs, jobs_given, address, config.imports, finish)
        elif in_process:
            for unit in units:
                finish(unit, run_unit(unit))
        else:
            _run_parallel(units, min(jobs, len(units)), config.imports, finish)
    except BaseException:
        if drawer is not None:
            drawer.stop()
        raise
    finally:
        progress.close()
    if store is not None:
        records = [store.record(task) for task in tasks]
        elapsed = time.perf_counter() - started
        write_reports(
            records, config, store, elapsed_s=elapsed, jobs=jobs, n_new=len(todo), figures=figures, drawer=drawer
        )
    else:
        records = [results[task.key] for task in tasks]
    return records


# --- the worker processes -------------------------------------------------------------------
@contextlib.contextmanager
def _main_module_hidden():
    """Hide the caller's ``__main__`` while worker processes are spawned.

    A spawned worker re-imports the parent's main module (by path or by name) before it runs
    anything; an unguarded user script would then run again in every worker and start pools of
    its own (``BrokenProcessPool``). The workers need only importable modules, so they are
    started while ``sys.modules["__main__"]`` is an empty module: multiprocessing then has no
    main module to hand them.
    """
    main = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if main is not None:
            sys.modules["__main__"] = main


def _die_with_parent(parent_pid: int) -> None:
    """Make this worker exit when the process ``parent_pid`` dies, however it dies.

    On Linux the kernel sends SIGKILL at the parent's death (``prctl(PR_SET_PDEATHSIG)``);
    everywhere a daemon thread checks every :data:`WATCHDOG_INTERVAL_S` that the parent is
    still this process's parent, and ends the process if not (a blocked worker would otherwise
    wait for work forever).
    """
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            pr_set_pdeathsig = 1
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)

    def watch():
        while True:
            time.sleep(WATCHDOG_INTERVAL_S)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="vs-gym-parent-watchdog", daemon=True).start()


def _init_worker(parent_pid: int, imports: tuple[str, ...]) -> None:
    _die_with_parent(parent_pid)
    # Ctrl-C reaches the whole process group: the parent handles it and stops the pool.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for module in imports:
        importlib.import_module(module)


def _run_parallel(units: list[tuple[Task, ...]], jobs: int, imports: tuple[str, ...], finish) -> None:
    context = multiprocessing.get_context("spawn")
    with _main_module_hidden():
        executor = concurrent.futures.ProcessPoolExecutor(
            max_workers=jobs, mp_context=context, initializer=_init_worker, initargs=(os.getpid(), imports)
        )
        try:
            futures = {executor.submit(run_unit, unit): unit for unit in units}
        except BaseException:
            executor.shutdown(wait=False, cancel_futures=True)
            raise
    try:
        for future in concurrent.futures.as_completed(futures):
            try:
                result = future.result()
            except concurrent.futures.process.BrokenProcessPool:
                # Every run in flight fails with the pool, so which one crashed is not known.
                unfinished = sum(len(futures[f]) for f in futures if not f.done() or f.exception() is not None)
                raise WorkerError(
                    "a worker process died (killed, out of memory, or a crash in compiled code); "
                    f"{unfinished} run(s) not finished; the finished runs are kept (with out=), rerun to continue"
                ) from None
            finish(futures[future], result)
    except BaseException:
        # Interrupted (or a run raised): stop at once, do not wait for the runs in flight.
        workers = list((getattr(executor, "_processes", None) or {}).values())
        executor.shutdown(wait=False, cancel_futures=True)
        for worker in workers:
            with contextlib.suppress(Exception):
                worker.terminate()
        raise
    executor.shutdown(wait=True)


# --- Ray ----------------------------------------------------------------------------------
def check_backend(backend: str, address: str | None = None) -> None:
    """ValueError unless ``backend`` is one of :data:`BACKENDS` (``address`` only with Ray, which must be installed)."""
    check_choice("backend", backend, BACKENDS)
    if address is not None:
        if backend != "ray":
            raise ValueError(f"address is for backend 'ray' only, got backend {backend!r} with address {address!r}")
        if not isinstance(address, str) or not address.strip():
            raise ValueError(f"address must be a Ray cluster address such as auto or HOST:6379, got {address!r}")
    if backend == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise ValueError("backend 'ray' needs Ray: pip install 'vs-gym[ray]' (or pip install 'ray>=2.9')")


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """ConnectionError if nothing answers at a ``HOST:PORT`` (or ``ray://HOST:PORT``) address.

    Ray retries an unreachable cluster address for minutes before it fails; a plain TCP
    connection tells at once. Other forms (``auto``) are left to Ray, which fails fast.
    """
    host, colon, port = address.strip().removeprefix("ray://").rpartition(":")
    if not colon or not host or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as error:
        raise ConnectionError(
            f"address {address!r}: nothing answers at {host}:{port} ({error.strerror or error}); "
            "start the cluster with `ray start --head` or give its address"
        ) from None


def _run_ray(units, jobs: int, jobs_given: bool, address: str | None, imports: tuple[str, ...], finish) -> None:
    """Run the units as Ray tasks (one CPU each), storing each unit's records as soon as it is back.

    Without ``address`` a local Ray instance of ``jobs`` CPUs is started and stopped at the
    end; with it, the cluster there is joined (and left as it was). At most ``jobs`` units are
    in flight when ``jobs`` was given (always, on a local instance). On an interrupt the units
    in flight are cancelled; what finished is already stored.
    """
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        options = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address is None:
            ray.init(num_cpus=jobs, **options)
        else:
            _check_reachable(address)
            try:
                ray.init(address=address.strip(), **options)
            except (ConnectionError, ValueError, RuntimeError) as error:  # no cluster there, no Ray Client
                raise ConnectionError(f"address {address!r}: cannot join a Ray cluster there: {error}") from None
    remote = ray.remote(num_cpus=1, max_retries=0)(_run_unit_with_imports)
    limit = jobs if (jobs_given or address is None) else len(units)
    waiting = list(units)
    in_flight: dict = {}
    try:
        while waiting or in_flight:
            while waiting and len(in_flight) < limit:
                unit = waiting.pop(0)
                in_flight[remote.remote(unit, imports)] = unit
            done, _ = ray.wait(list(in_flight), num_returns=1)
            for reference in done:
                unit = in_flight.pop(reference)
                try:
                    results = ray.get(reference)
                except ray.exceptions.RayTaskError as error:
                    raise error.as_instanceof_cause() from None
                except ray.exceptions.RayError as error:  # a worker or node died, an object was lost
                    unfinished = len(unit) + sum(len(other) for other in in_flight.values()) + sum(map(len, waiting))
                    raise WorkerError(
                        f"a Ray worker failed ({type(error).__name__}: {error}); {unfinished} run(s) not finished; "
                        "the finished runs are kept (with out=), rerun to continue"
                    ) from None
                finish(unit, results)
    except BaseException:
        for reference in in_flight:
            with contextlib.suppress(Exception):
                ray.cancel(reference, force=True)
        raise
    finally:
        if started_here:
            with contextlib.suppress(Exception):
                ray.shutdown()


# --- reports ---------------------------------------------------------------------------------
def package_versions() -> dict[str, str]:
    """Versions of Python and of the packages a comparison's results depend on."""
    import platform

    versions = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in ("vs_gym", "numpy", "scipy", "gymnasium", "cv2", "matplotlib", "stable_baselines3", "torch"):
        module = sys.modules.get(name)
        if module is None and name not in ("stable_baselines3", "torch"):
            module = importlib.import_module(name)
        if module is not None:
            versions[name] = str(getattr(module, "__version__", "unknown"))
    return versions


#: Formats of every figure: PNG for screens, SVG for papers (vector).
FIGURE_FORMATS = ("png", "svg")


def write_reports(
    records: list[dict],
    config: CompareConfig,
    store: ResultStore,
    elapsed_s: float,
    jobs: int,
    n_new: int,
    figures: bool = True,
    drawer: FigureDrawer | None = None,
):
    """Write the reports of a finished comparison into the store's directory.

    Files: ``table.md`` (Table 1 layout, ours and the paper's, and the Jacobian-error section),
    ``comparison.json`` (the full configuration, package versions, timing and every cell's
    statistics), the joint-space figures ``fig_joint_space_<AGENT>.png/.svg`` and the index
    charts ``fig_<index>.png/.svg`` (unless ``figures`` is False). The figures that ``drawer``
    (a :class:`FigureDrawer` of this comparison) drew while the runs went on are not drawn again.
    """
    from agents.experiments import report

    directory = store.directory
    if len(config.scenarios) > 1:
        _write_scenario_reports(records, config, directory, elapsed_s, jobs, n_new, figures)
        return
    cells = report.aggregate(records)
    (directory / "table.md").write_text(report.format_table(records, config, paper=True, markdown=True) + "\n")
    summary = {
        "config": config.to_json(),
        "versions": package_versions(),
        "timing": {"elapsed_s": elapsed_s, "jobs": jobs, "runs": len(records), "runs_computed": n_new},
        "skipped": config.skipped_cells(),
        "cells": [_finite_or_none(asdict(cell)) for cell in cells.values()],
    }
    (directory / "comparison.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    if not figures:
        return
    drawn = set() if drawer is None else drawer.close()
    for name in _figure_agents(config):
        if name not in drawn:
            _draw_joint_space(config, store, name)
    for index_name in report.CHART_INDICES:
        _draw_index_chart(config, directory, cells, index_name)


def _figure_agents(config: CompareConfig) -> list[str]:
    """The agents with a joint-space figure: those whose runs keep their paths (:attr:`Task.keep_path`)."""
    return list(dict.fromkeys(task.agent for task in config.tasks() if task.keep_path))


def _draw_joint_space(config: CompareConfig, store: ResultStore, agent: str) -> bool:
    """Draw the joint-space figure of ``agent`` (Figs. 2-4) from its stored paths; False if it has none."""
    from agents.experiments import plots, report

    labels = report.display_names(config.agents, law=config.law)
    panels = _figure_panels(config, store, labels, agent)
    if not panels:
        return False
    figure = plots.joint_space_figure(panels)
    plots.save_figure(figure, store.directory / f"fig_joint_space_{safe_file_name(agent)}", FIGURE_FORMATS)
    return True


def _draw_index_chart(config: CompareConfig, directory: Path, cells: dict, index_name: str) -> None:
    """Draw the chart of one index across agents (none if no cell of it has a value)."""
    from agents.experiments import plots

    if not any(cell.index == index_name and math.isfinite(cell.mean) for cell in cells.values()):
        return
    figure = plots.index_chart(
        cells, index_name, list(config.agents), list(config.points), list(config.noise), law=config.law
    )
    plots.save_figure(figure, directory / f"fig_{index_name}", FIGURE_FORMATS)


class FigureDrawer:
    """Draws a comparison's joint-space figures in a thread of this process while the runs go on.

    When the runs are computed by other processes (the pool's workers, Ray), this process only
    waits and stores their records: a thread here imports the plotting modules and draws each
    joint-space figure as soon as the paths it shows are stored (:meth:`stored`), so that only
    the figures that need every run (the index charts) are left for the end. The figures are
    the ones :func:`write_reports` draws, from the same stored paths.

    Parameters
    ----------
    config : CompareConfig
        The comparison (one scenario at most).
    store : ResultStore
        Where its runs and paths are stored, and its figures go.
    """

    def __init__(self, config: CompareConfig, store: ResultStore):
        import queue

        self.config, self.store = config, store
        #: Per figure agent, the runs whose paths its figure shows and which are not stored yet.
        self.waiting: dict[str, set[tuple]] = {}
        for task in config.tasks():
            if task.keep_path and not store.finished(task):
                self.waiting.setdefault(task.agent, set()).add(task.key)
        self.drawn: set[str] = set()
        self.error: BaseException | None = None
        self._queue: queue.Queue = queue.Queue()
        self._stopped = threading.Event()
        self._thread = threading.Thread(target=self._work, name="vs-gym-figures", daemon=True)
        self._thread.start()
        for agent in _figure_agents(config):
            if agent not in self.waiting:  # every path already stored (a resumed comparison)
                self._queue.put(agent)

    def stored(self, unit) -> None:
        """The runs of ``unit`` are stored: queue each figure whose paths are now all there."""
        for task in unit:
            waiting = self.waiting.get(task.agent)
            if waiting is None or task.key not in waiting:
                continue
            waiting.discard(task.key)
            if not waiting:
                self._queue.put(task.agent)

    def close(self) -> set[str]:
        """Wait for the figures queued so far; the agents whose figure was drawn. Raises what drawing raised."""
        self._queue.put(None)
        self._thread.join()
        if self.error is not None:
            raise self.error
        return set(self.drawn)

    def stop(self) -> None:
        """Stop after the figure being drawn (an interrupted comparison); nothing is raised."""
        self._stopped.set()
        self._queue.put(None)

    def _work(self) -> None:
        try:
            # Imported here, while the runs go on, rather than at the end (about a second).
            import matplotlib.backends.backend_agg  # noqa: F401
            import matplotlib.figure  # noqa: F401
            import mpl_toolkits.mplot3d  # noqa: F401
            import scipy.stats  # noqa: F401  (the table's rank agreement and intervals)

            while not self._stopped.is_set():
                agent = self._queue.get()
                if agent is None or self._stopped.is_set():
                    return
                if _draw_joint_space(self.config, self.store, agent):
                    self.drawn.add(agent)
        except Exception as error:  # raised by close(), in the comparison's thread
            self.error = error


def _write_scenario_reports(records, config, directory: Path, elapsed_s: float, jobs: int, n_new: int, figures: bool):
    """The reports of a comparison of several scenarios: a table per scenario, the leaderboard and its chart."""
    from agents.experiments import leaderboard, plots, report

    sections, cells = [], []
    for part in config.scenario_configs():
        mine = [record for record in records if str(record.get("scenario", "")) == part.scenario]
        table = report.format_table(mine, part, paper=False, markdown=True)
        sections.append(f"## Scenario {part.scenario}\n\n{table}\n")
        cells += [
            {"scenario": part.scenario, **_finite_or_none(asdict(cell))} for cell in report.aggregate(mine).values()
        ]
    (directory / "table.md").write_text("\n".join(sections))
    (directory / "leaderboard.md").write_text(leaderboard.format_leaderboard(records, config))
    summary = {
        "config": config.to_json(),
        "scenarios": {
            part.scenario: scenarios.get_scenario(part.scenario).to_json() for part in config.scenario_configs()
        },
        "versions": package_versions(),
        "timing": {"elapsed_s": elapsed_s, "jobs": jobs, "runs": len(records), "runs_computed": n_new},
        "skipped": config.skipped_cells(),
        "cells": cells,
    }
    (directory / "comparison.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    if figures:
        plots.save_figure(leaderboard.leaderboard_chart(records, config), directory / "fig_leaderboard", FIGURE_FORMATS)


def _figure_panels(config: CompareConfig, store: ResultStore, labels: dict[str, str], agent: str) -> list:
    """The (title, path) panels of ``agent``'s joint-space figure, from its stored paths."""
    from agents.experiments import report

    panels = []
    for task in config.tasks():
        if not task.keep_path or task.agent != agent:
            continue
        path = store.load_path(task)
        if path is not None:
            title = f"{labels[task.agent]}, {task.points} points, {report.noise_title(task.noise)} (seed {task.seed})"
            panels.append((title, path))
    return panels


def safe_file_name(name: str) -> str:
    """``name`` with every character other than letters, digits and ``+-_`` replaced by ``_``."""
    return "".join(c if c.isalnum() or c in "+-_" else "_" for c in name)


def _finite_or_none(values: dict) -> dict:
    return {
        key: None if isinstance(value, float) and not math.isfinite(value) else value for key, value in values.items()
    }


__all__ = [
    "BACKENDS",
    "CSV_COLUMNS",
    "check_backend",
    "IDENTITY_FIELDS",
    "CompareConfig",
    "ResultStore",
    "SkippedCellWarning",
    "WorkerError",
    "Task",
    "FigureDrawer",
    "compare",
    "plan_units",
    "run_batch",
    "run_identity",
    "run_task",
    "run_unit",
    "write_reports",
]
