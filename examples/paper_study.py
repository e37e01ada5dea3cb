"""The study of docs/results.md: the paper's comparison under both noise protocols, 5 seeds.

Runs ``vs-gym compare`` (every agent, 2-5 points, 0 and 0.5 px) twice: under the paper's
protocol (the added noise on the servoing measurements only; references taught with the
detection error alone) and under noisy teaching (the added noise on the taught references too,
v0.1's protocol). Then checks each of the paper's conclusions with **paired** differences: for
a seed, every agent sees the same trajectories, references and noise, so the difference of two
agents' indices on that seed is free of the trajectory-to-trajectory spread, and its mean over
the seeds gets a Student-t 95% interval.

The generated tables go into ``docs/results.md`` between ``<!-- BEGIN name -->`` and
``<!-- END name -->`` markers, leaving the prose around them alone, so the study is
regenerated, not retyped::

    python examples/paper_study.py --seeds 5 --out results/study --write docs/results.md

Runs are kept in ``--out`` as they finish (a rerun resumes); 2 x 400 runs.
"""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

import numpy as np

from agents.experiments import compare
from agents.experiments.report import confidence_interval, format_table, rank_agreement

#: Protocols of the study: name -> whether the added noise is on the taught references too.
PROTOCOLS = {"paper": False, "noisy-teaching": True}

#: Paired comparisons that test the paper's conclusions (first minus second; negative: the
#: first is better on that index).
PAIRS = (
    ("FUNDMAT", "10+REL"),
    ("FUNDMAT", "RLS"),
    ("FUNDMAT", "KALMAN"),
    ("FUNDMAT", "ORACLE"),
    ("RLS", "ORACLE"),
    ("KALMAN", "ORACLE"),
    ("FIXED", "RLS"),
    ("FIXED", "ORACLE"),
)

POINTS = (2, 3, 4, 5)
NOISE = (0.0, 0.5)


def by_cell(records: list[dict], index: str) -> dict[tuple, dict[int, float]]:
    """``(agent, points, noise) -> {seed: value}`` over the runs that completed."""
    cells: dict[tuple, dict[int, float]] = {}
    for record in records:
        if str(record["completed"]).lower() != "true":
            continue
        key = (record["agent"], int(record["points"]), float(record["noise"]))
        cells.setdefault(key, {})[int(record["seed"])] = float(record[index])
    return cells


def paired_difference(first: dict[int, float], second: dict[int, float]) -> tuple[float, float, int, int]:
    """Mean paired difference, its 95% half width, wins of ``first`` (lower), and pairs."""
    seeds = sorted(set(first) & set(second))
    differences = np.array([first[seed] - second[seed] for seed in seeds])
    mean, half_width = confidence_interval(differences)
    return mean, half_width, int((differences < 0).sum()), len(seeds)


def format_difference(mean: float, half_width: float, wins: int, pairs: int) -> str:
    if pairs == 0 or not math.isfinite(mean):
        return "-"
    interval = f" ± {half_width:.2g}" if math.isfinite(half_width) else ""
    return f"{mean:+.3g}{interval} ({wins}/{pairs})"


def pairs_table(records: list[dict], index: str) -> str:
    """Markdown: each pair's paired difference of ``index`` per column, with wins of the first."""
    cells = by_cell(records, index)
    columns = [(points, noise) for noise in NOISE for points in POINTS]
    header = ["first − second"] + [f"{p} pts {'0.5px' if n else 'no noise'}" for p, n in columns]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for first, second in PAIRS:
        row = [f"{first} − {second}"]
        for points, noise in columns:
            a, b = cells.get((first, points, noise), {}), cells.get((second, points, noise), {})
            row.append(format_difference(*paired_difference(a, b)))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def failures_table(records: list[dict]) -> str:
    """Markdown: failed runs per agent without and with noise (out of how many)."""
    agents = list(dict.fromkeys(record["agent"] for record in records))
    lines = ["| agent | failed, no noise | failed, 0.5 px |", "| --- | --- | --- |"]
    for agent in agents:
        counts = []
        for noise in NOISE:
            runs = [r for r in records if r["agent"] == agent and float(r["noise"]) == noise]
            counts.append(f"{sum(int(r['failures']) > 0 for r in runs)}/{len(runs)}")
        lines.append(f"| {agent} | " + " | ".join(counts) + " |")
    return "\n".join(lines)


def degradation_table(records: list[dict]) -> str:
    """Markdown: Index 2 with noise over Index 2 without, per agent and point count (means over seeds)."""
    cells = by_cell(records, "index_2")
    agents = list(dict.fromkeys(record["agent"] for record in records))
    lines = ["| agent | " + " | ".join(f"{p} pts" for p in POINTS) + " |", "|" + " --- |" * (len(POINTS) + 1)]
    for agent in agents:
        row = []
        for points in POINTS:
            clean, noisy = cells.get((agent, points, 0.0), {}), cells.get((agent, points, 0.5), {})
            ratio = np.mean(list(noisy.values())) / np.mean(list(clean.values())) if clean and noisy else math.nan
            row.append(f"{ratio:.3g}" if math.isfinite(ratio) else "-")
        lines.append(f"| {agent} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def rank_table(records: list[dict]) -> str:
    """Markdown: Spearman rank correlation with the paper's Table 1, per index and column."""
    header = ["index"] + [f"{p} pts {'0.5px' if n else 'no noise'}" for n in NOISE for p in POINTS]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for index in ("index_0", "index_1", "index_2"):
        values = [rank_agreement(records, index, p, n) for n in NOISE for p in POINTS]
        lines.append(f"| {index} | " + " | ".join(f"{v:.2f}" if math.isfinite(v) else "-" for v in values) + " |")
    return "\n".join(lines)


def sections(records: list[dict], config, protocol: str) -> dict[str, str]:
    """The generated blocks of one protocol, by marker name."""
    return {
        f"table-{protocol}": format_table(records, config, paper=True, markdown=True),
        f"pairs-index_2-{protocol}": pairs_table(records, "index_2"),
        f"pairs-index_0-{protocol}": pairs_table(records, "index_0"),
        f"failures-{protocol}": failures_table(records),
        f"degradation-{protocol}": degradation_table(records),
        f"ranks-{protocol}": rank_table(records),
    }


def write_sections(document: Path, blocks: dict[str, str]) -> list[str]:
    """Replace each marked block of ``document`` by its new text; returns the names not found."""
    text = document.read_text()
    missing = []
    for name, block in blocks.items():
        pattern = re.compile(rf"(<!-- BEGIN {re.escape(name)} -->\n).*?(<!-- END {re.escape(name)} -->)", re.S)
        if not pattern.search(text):
            missing.append(name)
            continue
        text = pattern.sub(lambda match, block=block: match.group(1) + block.rstrip("\n") + "\n" + match.group(2), text)
    document.write_text(text)
    return missing


def main(argv=None) -> dict[str, str]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 (default %(default)s)")
    parser.add_argument("--trajectories", type=int, default=50, help="linked trajectories per run (default 50)")
    parser.add_argument("--out", default="results/study", help="where the runs are kept (default %(default)s)")
    parser.add_argument("--jobs", type=int, default=None, help="worker processes (default: every core)")
    parser.add_argument("--write", default=None, help="markdown file whose marked blocks are regenerated")
    args = parser.parse_args(argv)
    blocks: dict[str, str] = {}
    for protocol, teach_noise in PROTOCOLS.items():
        records = compare(
            seeds=args.seeds,
            trajectories=args.trajectories,
            teach_noise=teach_noise,
            out=Path(args.out) / protocol,
            jobs=args.jobs,
            quiet=False,
        )
        from agents.experiments.comparison import CompareConfig

        config = CompareConfig(seeds=args.seeds, trajectories=args.trajectories, teach_noise=teach_noise)
        blocks.update(sections(records, config, protocol))
    if args.write:
        missing = write_sections(Path(args.write), blocks)
        if missing:
            print(f"no markers in {args.write} for: {', '.join(missing)}")
    else:
        for name, block in blocks.items():
            print(f"\n## {name}\n\n{block}")
    return blocks


if __name__ == "__main__":
    main()
