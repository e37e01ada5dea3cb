"""Statistics and tables of a comparison: per-cell means with 95% confidence intervals.

A cell is one index of one agent at one point count and noise level. Its value is the mean over
the seeds of the runs that **completed** (tracked every reference): the indices of a run cut
short are not comparable with full runs. Failed runs are never dropped silently: every cell
shows how many of its runs failed, and the text report lists each failure and its reason.
The confidence interval is Student's t: ``mean +- t(0.975, n - 1) s / sqrt(n)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents.experiments.paper_table import ALGORITHMS
from agents.experiments.paper_table import paper_value as _paper_value
from vs_gym.metrics import INDEX_NAMES
from vs_gym.validation import check_choice

__all__ = [
    "CHART_INDICES",
    "INDEX_NAMES",
    "JACOBIAN_INDICES",
    "CellStats",
    "aggregate",
    "display_names",
    "format_table",
    "rank_agreement",
]

#: Measures of the Jacobian estimate itself (:func:`agents.experiments.harness.run_episode`).
JACOBIAN_INDICES = ("jacobian_error_median", "jacobian_error_p95", "move_condition_median")

#: Every statistic a cell is computed for: the paper's indices, the measured-feature Index 0, the
#: Jacobian measures.
CELL_INDICES = INDEX_NAMES + ("index_0_measured",) + JACOBIAN_INDICES

#: The indices charted by :func:`agents.experiments.comparison.write_reports`.
CHART_INDICES = INDEX_NAMES + ("jacobian_error_median",)

#: Row labels of the statistics in tables.
ROW_LABELS = {
    "index_0": "0",
    "index_1": "1",
    "index_2": "2",
    "index_0_measured": "0m",
    "jacobian_error_median": "J err med",
    "jacobian_error_p95": "J err p95",
    "move_condition_median": "move cond",
}

#: Mark of a privileged agent (one that reads ground truth) in every table and chart.
PRIVILEGED_MARK = "*"
PRIVILEGED_NOTE = "* privileged: reads the simulator's ground truth (an upper bound, not a controller of the real rig)."


def noise_level(noise) -> float | None:
    """The Gaussian standard deviation (px) of a noise spec, or None for another model."""
    try:
        return float(noise)
    except (TypeError, ValueError):
        return None


def paper_value(index_name: str, agent: str, points: int, noise) -> float | None:
    """:func:`agents.experiments.paper_table.paper_value` for a noise spec (None for non-Gaussian)."""
    level = noise_level(noise)
    return None if level is None else _paper_value(index_name, agent, points, level)


@dataclass(frozen=True)
class CellStats:
    """One index of one agent at one point count and noise level, over the seeds.

    Attributes
    ----------
    index, agent : str
        The statistic (an index of :data:`CELL_INDICES`) and the agent spec.
    points : int
    noise : str
        The added noise model's spec (``"0"``, ``"0.5"`` px Gaussian, ``"contaminated(...)"``).
    mean : float
        Mean over the completed runs (NaN if none completed).
    ci95 : float
        Half width of the 95% Student-t confidence interval of the mean (NaN below 2 runs).
    n_runs, n_completed, n_failed : int
        Runs in the cell, runs that tracked every reference, runs that failed (a failed run may
        still have completed, for example with runaway steps; its indices then count).
    paper : float or None
        The paper's Table 1 value, where it has one.
    """

    index: str
    agent: str
    points: int
    noise: str
    mean: float
    ci95: float
    n_runs: int
    n_completed: int
    n_failed: int
    paper: float | None


def confidence_interval(values) -> tuple[float, float]:
    """Mean and half width of the 95% Student-t confidence interval (NaN half width below 2 values)."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return math.nan, math.nan
    mean = float(values.mean())
    if values.size < 2:
        return mean, math.nan
    from scipy import stats  # imported when needed: workers of a comparison never need it (start-up time)

    half_width = stats.t.ppf(0.975, values.size - 1) * values.std(ddof=1) / math.sqrt(values.size)
    return mean, float(half_width)


def aggregate(records: list[dict]) -> dict[tuple, CellStats]:
    """Cell statistics keyed by ``(index, agent, points, noise)``, in the records' order."""
    groups: dict[tuple, list[dict]] = {}
    for record in records:
        groups.setdefault((record["agent"], int(record["points"]), str(record["noise"])), []).append(record)
    cells = {}
    for index_name in CELL_INDICES:
        for (agent, points, noise), runs in groups.items():
            completed = [run for run in runs if _is_true(run["completed"])]
            values = [_number(run.get(index_name)) for run in completed]
            mean, ci95 = confidence_interval([value for value in values if math.isfinite(value)])
            cells[(index_name, agent, points, noise)] = CellStats(
                index_name,
                agent,
                points,
                noise,
                mean,
                ci95,
                len(runs),
                len(completed),
                sum(int(run["failures"]) > 0 for run in runs),
                paper_value(index_name, agent, points, noise),
            )
    return cells


def _number(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):  # "" in a CSV row, None
        return math.nan


def _is_true(value) -> bool:
    return value is True or str(value).lower() == "true"


def format_number(value: float | None) -> str:
    """Three significant figures, like the paper's table; "-" for none."""
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:.3g}"


def format_cell(cell: CellStats | None) -> str:
    """``mean±ci``; `` F`` (one run) or `` Fk/n`` when runs failed; ``FAILED k/n`` if none completed."""
    if cell is None:
        return "?"
    if cell.n_completed == 0:
        return f"FAILED {cell.n_failed}/{cell.n_runs}"
    text = format_number(cell.mean)
    if math.isfinite(cell.ci95):
        text += f"±{cell.ci95:.2g}"
    if cell.n_failed:
        text += " F" if cell.n_runs == 1 else f" F{cell.n_failed}/{cell.n_runs}"
    return text


def display_name(agent: str, parents: int = 0) -> str:
    """Short name of an agent for tables: for ``SB3:PATH``, the run's name.

    That is the file stem of ``PATH``, or its directory's name when the file is the generic
    ``model.zip`` that ``vs-gym train`` writes (``SB3:runs/sac_30min/model.zip`` -> ``SB3:sac_30min``);
    with ``parents``, that many enclosing directories too (``SB3:a/sac_30min``). A run's best
    checkpoint ``RUN/best`` is named with its run (``SB3:sac_30min/best``).
    """
    if not agent.startswith("SB3:"):
        return agent
    parts = [part for part in agent[4:].replace("\\", "/").split("/") if part]
    if not parts:
        return agent
    if parts[-1].endswith(".zip"):
        parts[-1] = parts[-1][:-4]
        if parts[-1] == "model" and len(parts) > 1:
            parts.pop()
    if parts[-1] == "best" and len(parts) > 1:  # vs-gym train's best checkpoint: named by its run
        parents = max(parents, 1)
    return "SB3:" + "/".join(parts[-1 - parents :])


def display_names(agents, privileged=None, law: str = "predictive") -> dict[str, str]:
    """Distinct table labels of agent specs: the spec as written, a saved policy by its run's name.

    Two runs with the same folder name get their parent folders added until the labels differ
    (``SB3:a/ppo``, ``SB3:b/ppo``); privileged agents get :data:`PRIVILEGED_MARK` (``ORACLE*``).

    Parameters
    ----------
    agents : iterable of str
        Agent specs.
    privileged : callable, optional
        ``privileged(spec) -> bool``; default :func:`agents.experiments.harness.is_privileged`
        under ``law``.
    law : str
        The control law the agents ran with (a privileged law makes every classical agent so).
    """
    if privileged is None:
        from agents.experiments.harness import is_privileged

        def privileged(spec):
            return is_privileged(spec, law)

    agents = list(dict.fromkeys(agents))
    labels = {agent: display_name(agent) for agent in agents}
    for parents in range(1, 64):
        clashing = [a for a in agents if [labels[b] for b in agents].count(labels[a]) > 1]
        if not clashing:
            break
        for agent in clashing:
            labels[agent] = display_name(agent, parents)
    for agent in agents:
        if labels[agent] == display_name(agent, 63) and [labels[b] for b in agents].count(labels[agent]) > 1:
            labels[agent] = agent  # identical run names all the way up: the path as written
    return {
        agent: label + (PRIVILEGED_MARK if _safe_privileged(privileged, agent) else "")
        for agent, label in labels.items()
    }


def _safe_privileged(privileged, agent) -> bool:
    try:
        return bool(privileged(agent))
    except ValueError:  # an agent no longer registered (records read back from a file)
        return False


def noise_title(noise) -> str:
    """``"no added noise"``, ``"noise 0.5 px"`` (Gaussian) or ``"noise <spec>"``."""
    level = noise_level(noise)
    if level == 0:
        return "no added noise"
    return f"noise {level:g} px" if level is not None else f"noise {noise}"


def column_title(points: int, noise) -> str:
    """``"5 pts"`` without added noise, ``"5 pts 0.5px"`` with Gaussian noise, else the model's spec."""
    level = noise_level(noise)
    if level == 0:
        return f"{points} pts"
    return f"{points} pts {level:g}px" if level is not None else f"{points} pts {noise}"


def _noise_order(noise: str):
    level = noise_level(noise)
    return (0, level, "") if level is not None else (1, 0.0, str(noise))


def _columns(records, config) -> tuple[list[str], list[tuple[int, str]]]:
    if config is not None:
        agents = list(config.agents)
        points, noises = list(config.points), list(config.noise)
    else:
        agents = list(dict.fromkeys(record["agent"] for record in records))
        points = sorted({int(record["points"]) for record in records})
        noises = sorted({str(record["noise"]) for record in records}, key=_noise_order)
    return agents, [(p, noise) for noise in noises for p in points]


def table_rows(
    records: list[dict], config=None, paper: bool = False, indices=INDEX_NAMES
) -> tuple[list[str], list[list[str]]]:
    """Header and rows of Table 1's layout: index x agent rows, (noise, points) columns.

    With ``paper``, each of the paper's algorithms gets a second row, ``(paper)``, with the
    paper's values. ``indices`` are the row groups, any of :data:`CELL_INDICES`.
    """
    agents, columns = _columns(records, config)
    labels = display_names(agents, law=_law(records, config))
    cells = aggregate(records)
    header = ["index", "algorithm"] + [column_title(p, noise) for p, noise in columns]
    rows = []
    for index_name in indices:
        for agent in agents:
            row = [ROW_LABELS.get(index_name, index_name), labels[agent]]
            rows.append(row + [format_cell(cells.get((index_name, agent, p, noise))) for p, noise in columns])
            if paper and agent in ALGORITHMS:
                values = [paper_value(index_name, agent, p, noise) for p, noise in columns]
                if any(value is not None for value in values):
                    rows.append(["", "  (paper)"] + [format_number(value) for value in values])
    return header, rows


def rank_agreement(records: list[dict], index_name: str, points: int, noise, cells: dict | None = None) -> float:
    """Spearman rank correlation between our and the paper's values over the paper's algorithms.

    Only algorithms with a completed run and a paper value in the cell count; NaN with fewer
    than three. 1 means the same ordering, -1 the reverse. ``cells``, if given, is
    :func:`aggregate` of ``records`` (computed once for a whole table).
    """
    cells = aggregate(records) if cells is None else cells
    pairs = [
        (cell.mean, cell.paper)
        for (name, agent, p, n), cell in cells.items()
        if name == index_name and p == points and noise_level(n) == noise_level(noise) and agent in ALGORITHMS
        if cell.paper is not None and math.isfinite(cell.mean)
    ]
    if len(pairs) < 3:
        return math.nan
    ours, theirs = zip(*pairs, strict=True)
    if len(set(ours)) < 2 or len(set(theirs)) < 2:
        return math.nan
    from scipy import stats

    return float(stats.spearmanr(ours, theirs).statistic)


def _render(header: list[str], rows: list[list[str]], markdown: bool) -> str:
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
        lines += ["| " + " | ".join(row) + " |" for row in rows]
        return "\n".join(lines)
    widths = [max(len(line[i]) for line in [header, *rows]) for i in range(len(header))]

    def line(cells):
        return "  ".join(
            cell.ljust(width) if i < 2 else cell.rjust(width)
            for i, (cell, width) in enumerate(zip(cells, widths, strict=True))
        )

    rule = "-" * len(line(header))
    lines = [line(header), rule]
    group = None
    for row in rows:
        if row[0] and row[0] != group:
            if group is not None:
                lines.append(rule)
            group = row[0]
        lines.append(line(row))
    return "\n".join(lines)


#: The row groups ``format_table`` can show: the paper's indices, the measured-feature Index 0,
#: the Jacobian section.
TABLE_GROUPS = {
    "0": ("index_0",),
    "1": ("index_1",),
    "2": ("index_2",),
    "0m": ("index_0_measured",),
    "paper": INDEX_NAMES,
    "jacobian": JACOBIAN_INDICES,
}

#: Default row groups: Table 1, then the Jacobian section.
DEFAULT_GROUPS = ("paper", "jacobian")


def _law(records, config) -> str:
    if config is not None:
        return config.law
    return str(records[0]["law"]) if records else "predictive"


def _protocol(records) -> str:
    teach = {_is_true(record.get("teach_noise", True)) for record in records}
    if teach == {False}:
        return "references taught without the added noise (the paper's protocol)"
    if teach == {True}:
        return "references taught with the added noise (teach_noise)"
    return "mixed teaching protocols"


def format_table(
    records: list[dict], config=None, paper: bool = False, markdown: bool = False, groups=DEFAULT_GROUPS
) -> str:
    """Table 1's layout as text (aligned columns) or Markdown, the Jacobian section, the failures.

    Parameters
    ----------
    records : list of dict
        Run records (:func:`agents.experiments.compare`).
    config : CompareConfig, optional
        Fixes the order of agents, points and noise levels; default from the records.
    paper : bool
        Add the paper's values under ours and the rank agreement per column.
    markdown : bool
        Markdown table instead of aligned text.
    groups : iterable of str
        Row groups, keys of :data:`TABLE_GROUPS`: ``"paper"`` (Indices 0, 1, 2, Table 1),
        ``"0"``, ``"1"``, ``"2"``, ``"0m"`` (Index 0 on the measured features), ``"jacobian"``
        (the estimate against the true Jacobian, a section after Table 1).
    """
    groups = list(dict.fromkeys(groups))
    for group in groups:
        check_choice("--index (table groups)", group, TABLE_GROUPS)
    index_rows = [name for group in groups if group != "jacobian" for name in TABLE_GROUPS[group]]
    seeds = sorted({int(record["seed"]) for record in records})
    law = records[0]["law"] if records else "?"
    trajectories = records[0]["trajectories"] if records else "?"
    interval = ": mean ± 95% CI" if len(seeds) > 1 else ""
    parts = []
    if index_rows:
        header, rows = table_rows(records, config, paper, indices=list(dict.fromkeys(index_rows)))
        title = (
            f"Indices ({law} law, {trajectories} trajectories, {len(seeds)} seed(s){interval}; "
            f"{_protocol(records)}). Index 0 px, on the features before the added noise (0m: on the measured "
            "features); index 1 joint-space length of the run/1000 (mm, deg mixed); index 2 joint-space error."
            " F: runs that failed (listed below); a cell's mean is over the runs that tracked every reference."
        )
        parts += [title, "", _render(header, rows, markdown)]
    if paper and index_rows:
        _, columns = _columns(records, config)
        cells = aggregate(records)
        agreement = []
        for index_name in [name for name in index_rows if name in INDEX_NAMES]:
            values = [rank_agreement(records, index_name, p, noise, cells) for p, noise in columns]
            agreement.append(
                f"{index_name}: "
                + ", ".join(
                    f"{column_title(p, n)} {format_number(v)}" for (p, n), v in zip(columns, values, strict=True)
                )
            )
        parts += ["", "Rank agreement with the paper (Spearman, over the paper's algorithms):", *agreement]
    if "jacobian" in groups:
        header, rows = table_rows(records, config, indices=JACOBIAN_INDICES)
        title = (
            f"The Jacobian estimate against the true Jacobian ({len(seeds)} seed(s){interval}). "
            "J err med / p95: median / 95th percentile over the steps after the exploration of "
            "||J_hat - J||_F / ||J||_F; move cond: median condition number of the moves the estimator used "
            "(- without a move set)."
        )
        parts += ["" if parts else None, title, "", _render(header, rows, markdown)]
        parts = [part for part in parts if part is not None]
    agents, _ = _columns(records, config)
    law = _law(records, config)
    if any(label.endswith(PRIVILEGED_MARK) for label in display_names(agents, law=law).values()):
        parts += ["", PRIVILEGED_NOTE]
    labels = display_names([record["agent"] for record in records], law=law)
    failed = [record for record in records if int(record["failures"])]
    parts += ["", f"Failures: {len(failed)} of {len(records)} runs."]
    for record in failed:
        parts.append(
            f"- {labels[record['agent']]}, {record['points']} pts, noise {record['noise']}, "
            f"seed {record['seed']}: {record['failure_reason']}"
        )
    return "\n".join(parts)
