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
from scipy import stats

from agents.experiments.paper_table import ALGORITHMS, paper_value
from vs_gym.metrics import INDEX_NAMES

__all__ = ["INDEX_NAMES", "CellStats", "aggregate", "format_table", "rank_agreement"]


@dataclass(frozen=True)
class CellStats:
    """One index of one agent at one point count and noise level, over the seeds.

    Attributes
    ----------
    index, agent : str
    points : int
    noise : float
        Added noise (px).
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
    noise: float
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
    half_width = stats.t.ppf(0.975, values.size - 1) * values.std(ddof=1) / math.sqrt(values.size)
    return mean, float(half_width)


def aggregate(records: list[dict]) -> dict[tuple, CellStats]:
    """Cell statistics keyed by ``(index, agent, points, noise)``, in the records' order."""
    groups: dict[tuple, list[dict]] = {}
    for record in records:
        groups.setdefault((record["agent"], int(record["points"]), float(record["noise"])), []).append(record)
    cells = {}
    for index_name in INDEX_NAMES:
        for (agent, points, noise), runs in groups.items():
            completed = [run for run in runs if _is_true(run["completed"])]
            mean, ci95 = confidence_interval([float(run[index_name]) for run in completed])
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


def display_name(agent: str) -> str:
    """Short name of an agent for tables: for ``SB3:PATH``, the run's name.

    That is the file stem of ``PATH``, or its directory's name when the file is the generic
    ``model.zip`` that ``vs-gym train`` writes (``SB3:runs/sac_30min/model.zip`` -> ``SB3:sac_30min``).
    """
    if not agent.startswith("SB3:"):
        return agent
    parts = [part for part in agent[4:].replace("\\", "/").split("/") if part]
    if not parts:
        return agent
    stem = parts[-1][:-4] if parts[-1].endswith(".zip") else parts[-1]
    if stem == "model" and len(parts) > 1:
        stem = parts[-2]
    return "SB3:" + stem


def column_title(points: int, noise: float) -> str:
    """``"5 pts"`` without added noise, ``"5 pts 0.5px"`` with."""
    return f"{points} pts" if noise == 0 else f"{points} pts {noise:g}px"


def _columns(records, config) -> tuple[list[str], list[tuple[int, float]]]:
    if config is not None:
        agents = list(config.agents)
        points, noises = list(config.points), list(config.noise)
    else:
        agents = list(dict.fromkeys(record["agent"] for record in records))
        points = sorted({int(record["points"]) for record in records})
        noises = sorted({float(record["noise"]) for record in records})
    return agents, [(p, noise) for noise in noises for p in points]


def table_rows(records: list[dict], config=None, paper: bool = False) -> tuple[list[str], list[list[str]]]:
    """Header and rows of Table 1's layout: index x agent rows, (noise, points) columns.

    With ``paper``, each of the paper's algorithms gets a second row, ``(paper)``, with the
    paper's values.
    """
    agents, columns = _columns(records, config)
    cells = aggregate(records)
    header = ["index", "algorithm"] + [column_title(p, noise) for p, noise in columns]
    rows = []
    for index_name in INDEX_NAMES:
        for agent in agents:
            row = [index_name.replace("index_", ""), display_name(agent)]
            rows.append(row + [format_cell(cells.get((index_name, agent, p, noise))) for p, noise in columns])
            if paper and agent in ALGORITHMS:
                values = [paper_value(index_name, agent, p, noise) for p, noise in columns]
                if any(value is not None for value in values):
                    rows.append(["", "  (paper)"] + [format_number(value) for value in values])
    return header, rows


def rank_agreement(records: list[dict], index_name: str, points: int, noise: float) -> float:
    """Spearman rank correlation between our and the paper's values over the paper's algorithms.

    Only algorithms with a completed run and a paper value in the cell count; NaN with fewer
    than three. 1 means the same ordering, -1 the reverse.
    """
    cells = aggregate(records)
    pairs = [
        (cell.mean, cell.paper)
        for (name, agent, p, n), cell in cells.items()
        if name == index_name and p == points and n == noise and agent in ALGORITHMS
        if cell.paper is not None and math.isfinite(cell.mean)
    ]
    if len(pairs) < 3:
        return math.nan
    ours, theirs = zip(*pairs, strict=True)
    if len(set(ours)) < 2 or len(set(theirs)) < 2:
        return math.nan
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


def format_table(records: list[dict], config=None, paper: bool = False, markdown: bool = False) -> str:
    """Table 1's layout as text (aligned columns) or Markdown, followed by the failures.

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
    """
    header, rows = table_rows(records, config, paper)
    seeds = sorted({int(record["seed"]) for record in records})
    law = records[0]["law"] if records else "?"
    trajectories = records[0]["trajectories"] if records else "?"
    title = (
        f"Indices ({law} law, {trajectories} trajectories, {len(seeds)} seed(s)"
        + (": mean ± 95% CI" if len(seeds) > 1 else "")
        + "). Index 0 px; index 1 joint-space length/1000/trajectory (mm, deg mixed); index 2 joint-space error."
        + " F: runs that failed (listed below); a cell's mean is over the runs that tracked every reference."
    )
    parts = [title, "", _render(header, rows, markdown)]
    if paper:
        _, columns = _columns(records, config)
        agreement = []
        for index_name in INDEX_NAMES:
            values = [rank_agreement(records, index_name, p, noise) for p, noise in columns]
            agreement.append(
                f"{index_name}: "
                + ", ".join(
                    f"{column_title(p, n)} {format_number(v)}" for (p, n), v in zip(columns, values, strict=True)
                )
            )
        parts += ["", "Rank agreement with the paper (Spearman, over the paper's algorithms):", *agreement]
    failed = [record for record in records if int(record["failures"])]
    parts += ["", f"Failures: {len(failed)} of {len(records)} runs."]
    for record in failed:
        parts.append(
            f"- {display_name(record['agent'])}, {record['points']} pts, noise {float(record['noise']):g} px, "
            f"seed {record['seed']}: {record['failure_reason']}"
        )
    return "\n".join(parts)
