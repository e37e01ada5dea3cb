"""The leaderboard of the robustness suite: scenario x agent, ranked per scenario.

``vs-gym benchmark`` runs :data:`DEFAULT_AGENTS` on every scenario of
:mod:`agents.experiments.scenarios` (5 points, 5 seeds by default) through
:func:`agents.experiments.comparison.compare` (so it resumes from ``--out`` and shows its
progress like ``compare``) and writes ``leaderboard.md`` and the chart ``fig_leaderboard``.

Per scenario and agent: Index 2 and Index 0 (means over the runs that completed, 95% Student-t
intervals over the seeds, :func:`agents.experiments.report.confidence_interval`), the median
relative Jacobian error, the failed runs, and a rank. The rank orders the agents by Index 2;
an agent with a failed run ranks after every agent without one (a failure is worse than any
score). ``=`` marks the agents whose Index 2 mean lies within the 95% interval of the best
non-privileged agent's: "best or within the interval of the best". Privileged agents (marked
``*``) are ranked with the others but never count as the best (they are bounds, not
controllers).

Learned agents (``SB3:RUN``, plain or residual) join it like any other agent
(``vs-gym benchmark --agents DEFAULT,SB3:RUN``; :func:`benchmark` in Python), under two rules
of honest scoring. (1) **No scoring seed the run has seen**: :func:`check_learned_seeds`
refuses, before any run, a scoring seed on which the run trained or evaluated during training
(its recorded or derived seeds, :func:`agents.sb3_agent.run_provenance`). Refused rather than
flagged: a leaderboard ranks, and a flagged row would still take its rank on episodes it may
have memorised; the check costs nothing and runs before any work, and the remedy (other
``--seeds``) is one option away. A run whose seeds are unknown cannot be checked: it is
scored with a warning, and its footnote says so. A leaderboard drawn from a comparison that
did not go through the check (``vs-gym compare --scenario all``) flags such rows in their
footnote instead. (2) **Provenance next to every learned row**: each learned row carries a
footnote (``[^L1]``) with the training and evaluation seeds, the wall-clock budget, the steps
and wall time it took, and the machine, "unknown" where the run did not record it
(:func:`provenance_note`). A learned policy cannot run a scenario whose stage it was not
trained for (``wide-workspace``: other joint ranges) or another point count: those cells are
skipped with one line each, as in ``vs-gym compare``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

from agents.experiments import harness, report
from agents.experiments.scenarios import get_scenario
from agents.sb3_agent import UNKNOWN

__all__ = [
    "DEFAULT_AGENTS",
    "DEFAULT_ENTRY",
    "Leaderboard",
    "LeaderboardRow",
    "benchmark",
    "check_learned_seeds",
    "expand_agents",
    "format_leaderboard",
    "leaderboard_chart",
    "leaderboard_rows",
    "provenance_note",
]

#: The leaderboard's agents: the paper's eight, the constant-Jacobian baseline, the newer
#: estimators of issue 9, the suite's winner, and the two privileged bounds (the true Jacobian
#: with the paper's law, and with the law that reads the next reference in advance).
DEFAULT_AGENTS = (
    "3LAST",
    "3+REL",
    "10LASTW",
    "10+REL",
    "FUNDMAT",
    "BROYDEN",
    "RLS",
    "KALMAN",
    "FIXED",
    "10+REL-R",
    "10+REL-HUBER",
    "FUNDMAT-HUBER",
    "RANSAC",
    "MCKF",
    "KALMAN-RGF",
    "ORACLE",
    "ORACLE(law=feedforward)",
)


#: An agent-list entry that stands for :data:`DEFAULT_AGENTS` (``--agents DEFAULT,SB3:RUN``).
DEFAULT_ENTRY = "DEFAULT"

#: The benchmark's settings (``vs-gym benchmark``): every scenario, 5 points, 10 trajectories, 5 seeds.
BENCHMARK_SETTINGS = {"scenarios": "all", "points": (5,), "trajectories": 10, "seeds": 5}


def expand_agents(agents) -> tuple[str, ...]:
    """The agent list with each :data:`DEFAULT_ENTRY` replaced by :data:`DEFAULT_AGENTS` (a comma string or a list)."""
    from vs_gym.validation import split_list

    entries = split_list(agents, "agents") if isinstance(agents, str) else list(agents)
    expanded = []
    for entry in entries:
        expanded.extend(DEFAULT_AGENTS if str(entry).strip() == DEFAULT_ENTRY else [entry])
    return tuple(expanded)


def _provenance(spec: str) -> dict:
    from agents.sb3_agent import run_provenance

    return run_provenance(harness.describe_sb3(spec))


def seen_seeds(spec: str, seeds) -> dict[str, list[int]]:
    """The scoring ``seeds`` a learned agent's run trained on (``"training"``) or evaluated on (``"evaluation"``)."""
    provenance = _provenance(spec)
    scoring = {int(seed) for seed in seeds}
    return {
        kind: sorted(scoring & set(provenance[f"{kind}_seeds"] or ()))
        for kind in ("training", "evaluation")
        if scoring & set(provenance[f"{kind}_seeds"] or ())
    }


def check_learned_seeds(agents, seeds) -> list[str]:
    """Refuse scoring seeds a learned agent has seen; one note per learned agent whose seeds are unknown.

    Parameters
    ----------
    agents : iterable of str
        Agent specs; the learned ones (``SB3:RUN``) are checked.
    seeds : iterable of int
        The scoring seeds.

    Returns
    -------
    list of str
        One line per learned agent whose training or evaluation seeds its run does not
        record (and that cannot be derived): not checked, scored anyway.

    Raises
    ------
    ValueError
        Naming the agent, the seeds it trained or evaluated on among the scoring seeds, and
        the remedy, if any learned agent has seen a scoring seed.
    """
    notes = []
    for spec in agents:
        if not harness.is_sb3_spec(spec):
            continue
        seen = seen_seeds(spec, seeds)
        if seen:
            where = "; ".join(f"{kind} on {', '.join(map(str, values))}" for kind, values in seen.items())
            raise ValueError(
                f"seeds: {spec} has seen scoring seed(s) ({where}): a leaderboard scores learned agents only on "
                f"seeds never used in their training or evaluation during training; choose other --seeds "
                f"(its run used {_seen_text(_provenance(spec))})"
            )
        provenance = _provenance(spec)
        unknown = [kind for kind in ("training", "evaluation") if provenance[f"{kind}_seeds"] is None]
        if unknown:
            notes.append(
                f"{spec}: its {' and '.join(unknown)} seeds are {UNKNOWN}: not checked against the scoring seeds"
            )
    return notes


def _seeds_text(values) -> str:
    if values is None:
        return UNKNOWN
    if not values:
        return "none"
    values = sorted(values)
    if len(values) > 2 and values == list(range(values[0], values[-1] + 1)):
        return f"{values[0]}-{values[-1]}"
    return ", ".join(map(str, values))


def _seen_text(provenance: dict) -> str:
    return (
        f"training seeds {_seeds_text(provenance['training_seeds'])}, "
        f"evaluation seeds {_seeds_text(provenance['evaluation_seeds'])}"
    )


def _number(value, unit: str = "", digits: int = 0) -> str:
    if value is None:
        return UNKNOWN
    return f"{float(value):,.{digits}f}{unit}"


def provenance_note(spec: str, seeds=()) -> str:
    """One line of provenance for a learned agent's leaderboard row.

    Training and evaluation seeds (recorded, or derived from an older run's configuration, see
    :func:`agents.sb3_agent.run_provenance`), the wall-clock budget, the env steps and wall time
    it took, the machine (CPU, cores, torch threads, load average during training); "unknown"
    for what the run does not record. With the scoring ``seeds``, says whether the run saw any
    of them (a flag: :func:`check_learned_seeds` refuses them up front).
    """
    provenance = _provenance(spec)
    description = harness.describe_sb3(spec)
    residual = description.get("residual")
    kind = description["algo"].upper() + (f", residual on {residual['base']} (scale {residual.get('scale')}"
                                          + (f", penalty {residual['penalty']} px" if residual.get("penalty") else "")
                                          + ")" if residual else ", plain")  # fmt: skip
    parts = [f"{report.display_name(spec)} ({kind})"]
    seeds_part = f"trained on seeds {_seeds_text(provenance['training_seeds'])}, evaluated during training on "
    seeds_part += _seeds_text(provenance["evaluation_seeds"])
    if provenance["seeds_source"] == "derived":
        seeds_part += " (derived from the run's seed, n_envs and eval_seed: recorded before seeds were)"
    parts.append(seeds_part)
    limit = provenance["time_limit_minutes"]
    budget = f"budget {_number(limit, ' min', 0)}" if limit is not None else "budget: no time limit recorded"
    budget += (
        f"; trained {_number(provenance['trained_timesteps'])} env steps in "
        f"{_number(provenance['elapsed_seconds'], ' s')} ({_number(provenance['env_steps_per_second'], ' steps/s', 1)})"
    )
    if provenance["checkpoint_timesteps"] is not None:
        budget += f"; this is its best checkpoint, at {_number(provenance['checkpoint_timesteps'])} steps"
    if provenance["interrupted"]:
        budget += "; interrupted"
    parts.append(budget)
    parts.append(_machine_text(provenance))
    if seeds:
        seen = seen_seeds(spec, seeds)
        if seen:
            where = "; ".join(f"{kind} on {', '.join(map(str, values))}" for kind, values in seen.items())
            parts.append(f"**WARNING: scored on seeds it has seen ({where}): not an honest score**")
        elif provenance["training_seeds"] is None or provenance["evaluation_seeds"] is None:
            parts.append("scoring seeds not checked (its seeds are unknown)")
        else:
            parts.append("no scoring seed seen in training or evaluation")
    return "; ".join(parts)


def _machine_text(provenance: dict) -> str:
    machine = provenance["machine"] or {}
    threads = machine.get("torch_threads", provenance["torch_threads"])
    if not machine:
        text = f"machine {UNKNOWN}"
    else:
        cores = machine.get("usable_cores") or machine.get("logical_cores")
        text = f"machine {machine.get('cpu_model') or UNKNOWN}, {cores if cores is not None else UNKNOWN} cores"
    text += f", torch threads {threads if threads is not None else UNKNOWN}"
    load = provenance["load_average"] or {}
    if load.get("mean_1min") is not None:
        text += (
            f", load average (1 min) {load['min_1min']:.1f}-{load['max_1min']:.1f}, mean {load['mean_1min']:.1f}, "
            "during training"
        )
    else:
        text += f", load average {UNKNOWN}"
    return text


@dataclass(frozen=True)
class LeaderboardRow:
    """One agent in one scenario: its statistics and its rank there."""

    scenario: str
    agent: str
    label: str
    privileged: bool
    index_2: report.CellStats
    index_0: report.CellStats
    jacobian_error: report.CellStats
    rank: int
    tied_with_best: bool


def leaderboard_rows(records: list[dict], config) -> list[LeaderboardRow]:
    """The rows of the leaderboard of a multi-scenario comparison's records, scenario by scenario."""
    rows = []
    points = max(config.points)
    for part in config.scenario_configs():
        scenario = part.scenario
        mine = [record for record in records if str(record.get("scenario", "")) == scenario]
        cells = report.aggregate([record for record in mine if int(record["points"]) == points])
        labels = report.display_names(part.agents, law=part.law)
        noise = part.noise[0]

        def cell(index_name, agent, cells=cells, noise=noise):
            return cells.get((index_name, agent, points, noise))

        entries = [agent for agent in part.agents if cell("index_2", agent) is not None]

        def order(agent, cell=cell):
            stats = cell("index_2", agent)
            score = stats.mean if stats.n_completed and math.isfinite(stats.mean) else math.inf
            return (stats.n_failed > 0, score)

        ranked = sorted(entries, key=order)
        controllers = [agent for agent in ranked if not labels[agent].endswith(report.PRIVILEGED_MARK)]
        best = cell("index_2", controllers[0]) if controllers else None
        for rank, agent in enumerate(ranked, 1):
            stats = cell("index_2", agent)
            privileged = labels[agent].endswith(report.PRIVILEGED_MARK)
            tied = (
                not privileged
                and best is not None
                and stats.n_failed == 0
                and best.n_failed == 0
                and math.isfinite(stats.mean)
                and stats.mean <= best.mean + (best.ci95 if math.isfinite(best.ci95) else 0.0)
            )
            rows.append(
                LeaderboardRow(
                    scenario,
                    agent,
                    labels[agent],
                    privileged,
                    stats,
                    cell("index_0", agent),
                    cell("jacobian_error_median", agent),
                    rank,
                    tied,
                )
            )
    return rows


def _interval(cell: report.CellStats | None) -> str:
    if cell is None or cell.n_completed == 0:
        return "-"
    text = report.format_number(cell.mean)
    return text + (f" ± {cell.ci95:.2g}" if math.isfinite(cell.ci95) else "")


def format_leaderboard(records: list[dict], config, command: str | None = None) -> str:
    """The leaderboard as markdown: a rank matrix (agent x scenario), then one table per scenario."""
    rows = leaderboard_rows(records, config)
    scenarios = [part.scenario for part in config.scenario_configs()]
    seeds = len(config.seeds)
    learned = [agent for agent in config.agents if harness.is_sb3_spec(agent) and any(r.agent == agent for r in rows)]
    marks = {agent: f" [^L{number}]" for number, agent in enumerate(learned, 1)}
    lines = ["# Leaderboard of the robustness suite", ""]
    if command:
        lines += [f"Regenerate: `{command}`", ""]
    lines += [
        f"{max(config.points)} points, {config.trajectories} linked trajectories per run, {seeds} seed(s) "
        f"({', '.join(map(str, config.seeds))}); law of the agents without their own: {config.law}. "
        "Index 2 (joint-space error) and Index 0 (px) are means over the completed runs with 95% Student-t "
        "intervals over the seeds; J err is the median relative error of the Jacobian estimate; F counts failed "
        "runs. Rank by Index 2 per scenario (a failed run ranks last); `=` marks agents within the 95% interval "
        "of the best non-privileged agent.",
        "",
        "## Ranks (Index 2)",
        "",
    ]
    by_agent: dict[str, dict[str, LeaderboardRow]] = {}
    for row in rows:
        by_agent.setdefault(row.agent, {})[row.scenario] = row
    header = ["agent", *scenarios, "mean rank"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    order = sorted(by_agent, key=lambda agent: _mean_rank(by_agent[agent]))
    for agent in order:
        entries = by_agent[agent]
        label = next(iter(entries.values())).label + marks.get(agent, "")
        cells = []
        for scenario in scenarios:
            row = entries.get(scenario)
            cells.append("-" if row is None else f"{row.rank}{'=' if row.tied_with_best else ''}")
        lines.append("| " + " | ".join([label, *cells, f"{_mean_rank(entries):.1f}"]) + " |")
    lines.append("")
    for scenario in scenarios:
        lines += [f"## {scenario}: {get_scenario(scenario).description}", ""]
        lines += ["| rank | agent | Index 2 | Index 0 (px) | J err | F |", "|---|---|---|---|---|---|"]
        for row in (row for row in rows if row.scenario == scenario):
            failed = f"{row.index_2.n_failed}/{row.index_2.n_runs}" if row.index_2.n_failed else "0"
            lines.append(
                f"| {row.rank}{'=' if row.tied_with_best else ''} | {row.label}{marks.get(row.agent, '')} | "
                f"{_interval(row.index_2)} | "
                f"{_interval(row.index_0)} | {_interval(row.jacobian_error)} | {failed} |"
            )
        lines.append("")
    if learned:
        lines += [
            "## Learned agents: provenance",
            "",
            "Per learned agent: the seeds its run trained and evaluated on (`vs-gym benchmark` refuses them as "
            "scoring seeds), its wall-clock budget, the steps and time it took, and the machine, as the run "
            "records them (unknown where it does not), and whether it saw a scoring seed.",
            "",
        ]
        lines += [f"{marks[agent].strip()}: {provenance_note(agent, config.seeds)}" for agent in learned]
        lines.append("")
    lines.append(report.PRIVILEGED_NOTE)
    return "\n".join(lines) + "\n"


def _mean_rank(entries: dict) -> float:
    return sum(row.rank for row in entries.values()) / max(len(entries), 1)


def leaderboard_chart(records: list[dict], config):
    """Index 2 per scenario (a panel each, log scale), one marker per agent with its 95% interval.

    Returns a :class:`matplotlib.figure.Figure` (:func:`agents.experiments.plots.new_figure`).
    """
    from matplotlib.ticker import NullFormatter

    from agents.experiments import plots

    rows = leaderboard_rows(records, config)
    scenarios = [part.scenario for part in config.scenario_configs()]
    agents = list(config.agents)
    columns = min(len(scenarios), 4)
    lines = math.ceil(len(scenarios) / columns)
    figure = plots.new_figure(3.4 * columns, 0.22 * len(agents) * lines + 1.0 * lines + 0.4)
    for panel, scenario in enumerate(scenarios, 1):
        axes = figure.add_subplot(lines, columns, panel)
        mine = {row.agent: row for row in rows if row.scenario == scenario}
        for position, agent in enumerate(agents):
            row = mine.get(agent)
            if row is None or not math.isfinite(row.index_2.mean):
                continue
            error = row.index_2.ci95 if math.isfinite(row.index_2.ci95) else 0.0
            # Red: the best non-privileged agent and those within its interval; grey: the bounds.
            colour = "tab:red" if row.tied_with_best else ("0.5" if row.privileged else "tab:blue")
            axes.errorbar(
                [row.index_2.mean],
                [position],
                xerr=[[min(error, 0.999 * row.index_2.mean)], [error]],
                fmt="o",
                markersize=3,
                capsize=2,
                color=colour,
            )
            if row.index_2.n_failed:
                axes.annotate(
                    f"{row.index_2.n_failed}F",
                    (row.index_2.mean, position),
                    fontsize=6,
                    xytext=(4, -2),
                    textcoords="offset points",
                )
        axes.set_xscale("log")
        axes.xaxis.set_minor_formatter(NullFormatter())
        axes.set_ylim(len(agents) - 0.5, -0.5)
        first_column = (panel - 1) % columns == 0
        axes.set_yticks(range(len(agents)), [mine[a].label if a in mine else a for a in agents] if first_column else [])
        axes.tick_params(labelsize=6)
        axes.grid(axis="x", color="0.9")
        axes.set_title(scenario, fontsize=8)
        if panel > len(scenarios) - columns:
            axes.set_xlabel("Index 2 (log)", fontsize=7)
    figure.subplots_adjust(left=0.16, right=0.99, bottom=0.06, top=0.96, wspace=0.08, hspace=0.35)
    return figure


@dataclass(frozen=True)
class Leaderboard:
    """A benchmark's result: its records and configuration; :meth:`markdown` and :meth:`rows` lay them out."""

    records: list
    config: object

    def rows(self) -> list[LeaderboardRow]:
        """:func:`leaderboard_rows` of the records."""
        return leaderboard_rows(self.records, self.config)

    def markdown(self, command: str | None = None) -> str:
        """:func:`format_leaderboard` of the records (learned rows with their provenance footnotes)."""
        return format_leaderboard(self.records, self.config, command=command)


def benchmark(agents=DEFAULT_AGENTS, out=None, jobs: int | None = None, quiet: bool = True, figures: bool = True,
              **settings) -> Leaderboard:  # fmt: skip
    """The leaderboard in Python: ``vs-gym benchmark``'s runs (every scenario, 5 points, 10 trajectories, 5 seeds).

    Parameters
    ----------
    agents : str or iterable of str
        Agent specs; :data:`DEFAULT_ENTRY` (``"DEFAULT"``) stands for :data:`DEFAULT_AGENTS`, so
        ``["DEFAULT", "SB3:runs/residual"]`` adds a learned agent to the usual ones.
    out, jobs, quiet, figures
        As in :func:`agents.experiments.comparison.compare` (``out`` resumes: stored runs are not
        run again, so learned agents can be added to a finished leaderboard).
    **settings
        Other fields of :class:`agents.experiments.comparison.CompareConfig`, over
        :data:`BENCHMARK_SETTINGS` (``seeds``, ``trajectories``, ``scenarios``, ...).

    Returns
    -------
    Leaderboard

    Raises
    ------
    ValueError
        Before any run: an invalid setting, or a learned agent that trained or evaluated on a
        scoring seed (:func:`check_learned_seeds`). Learned agents whose seeds are unknown are
        scored with a ``UserWarning``.
    """
    from agents.experiments.comparison import CompareConfig, compare

    config = CompareConfig(**{**BENCHMARK_SETTINGS, **settings, "agents": expand_agents(agents)})
    for note in check_learned_seeds(config.agents, config.seeds):
        warnings.warn(note, UserWarning, stacklevel=2)
    records = compare(config, out=out, jobs=jobs, quiet=quiet, figures=figures)
    return Leaderboard(records, config)
