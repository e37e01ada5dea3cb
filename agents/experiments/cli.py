"""The ``vs-gym`` command line: ``compare`` (the paper's Table 1), ``demo`` and ``train``.

::

    vs-gym compare --out results --paper          # the paper's experiment, all cores
    vs-gym compare --agents FUNDMAT,RLS,ORACLE --points 5 --seeds 5 --out results
    vs-gym compare --agents RLS,SB3:models/ppo.zip --out results
    vs-gym demo                                   # a quick look: 5 points, 5 trajectories
    vs-gym train --help                           # Stable-Baselines3 training (needs the rl extra)

``train`` is imported only when asked for, so ``compare`` works without Stable-Baselines3.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path

from agents.experiments.comparison import CompareConfig, compare
from agents.experiments.report import format_table
from agents.laws import LAWS
from vs_gym.imaging import FEATURE_MODES

#: Settings of ``vs-gym demo``: a comparison small enough to finish in seconds.
DEMO_SETTINGS = {"points": "5", "noise": "0,0.5", "trajectories": 5, "seeds": "1"}


def parse_list(text: str, convert, name: str) -> tuple:
    """A comma-separated list, each entry converted; ValueError naming the option if one fails."""
    entries = [entry.strip() for entry in text.split(",") if entry.strip()]
    if not entries:
        raise ValueError(f"--{name} needs at least one value, got {text!r}")
    try:
        return tuple(convert(entry) for entry in entries)
    except ValueError:
        raise ValueError(
            f"--{name} must be a comma-separated list of {convert.__name__} values, got {text!r}"
        ) from None


def parse_seeds(text: str) -> tuple[int, ...]:
    """``--seeds``: a count ``N`` (seeds 0..N-1) or a comma-separated list (``"3,7"``; ``"7,"`` is seed 7 alone)."""
    if "," in text:
        return parse_list(text, int, "seeds")
    try:
        count = int(text)
    except ValueError:
        raise ValueError(
            f"--seeds must be a number of seeds or a comma-separated list of seeds, got {text!r}"
        ) from None
    if count < 1:
        raise ValueError(f"--seeds as a number of seeds must be >= 1, got {count}")
    return tuple(range(count))


def add_compare_arguments(parser: argparse.ArgumentParser, defaults: dict | None = None) -> None:
    """The options of ``compare`` (and ``demo``, with other defaults)."""
    defaults = {"points": "2,3,4,5", "noise": "0,0.5", "trajectories": 50, "seeds": "1", **(defaults or {})}
    parser.add_argument(
        "--agents",
        default=None,
        help="comma-separated agent names (registered, or SB3:PATH of a saved policy); default: every registered one",
    )
    parser.add_argument(
        "--points", default=defaults["points"], help="comma-separated dot counts, 2..5 (default %(default)s)"
    )
    parser.add_argument(
        "--noise", default=defaults["noise"], help="comma-separated added noise std in px (default %(default)s)"
    )
    parser.add_argument(
        "--trajectories",
        type=int,
        default=defaults["trajectories"],
        help="linked trajectories per run (default %(default)s)",
    )
    parser.add_argument(
        "--seeds",
        default=defaults["seeds"],
        help="number of seeds N (seeds 0..N-1) or a comma-separated list, e.g. 3,7 (default %(default)s)",
    )
    parser.add_argument("--law", default="predictive", choices=LAWS, help="control law (default %(default)s)")
    parser.add_argument(
        "--feature-mode", default="projected", choices=FEATURE_MODES, help="image features (default %(default)s)"
    )
    parser.add_argument(
        "--jobs", type=int, default=None, help="worker processes; 1 runs in-process (default: every core)"
    )
    parser.add_argument(
        "--out", default=None, help="output directory: runs are kept there as they finish and skipped on a rerun"
    )
    parser.add_argument("--paper", action="store_true", help="show the paper's Table 1 values beside ours")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--import",
        dest="imports",
        action="append",
        default=[],
        metavar="MODULE",
        help="import MODULE first (for agents it registers); repeatable",
    )


def config_from_arguments(args: argparse.Namespace) -> CompareConfig:
    """The :class:`CompareConfig` of parsed ``compare`` arguments (ValueError if invalid)."""
    settings = {
        "points": parse_list(args.points, int, "points"),
        "noise": parse_list(args.noise, float, "noise"),
        "seeds": parse_seeds(args.seeds),
        "trajectories": args.trajectories,
        "law": args.law,
        "feature_mode": args.feature_mode,
        "imports": tuple(args.imports),
    }
    if args.agents is not None:
        settings["agents"] = parse_list(args.agents, str, "agents")
    return CompareConfig(**settings)


def run_compare(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """``vs-gym compare``: run, print the table, say where the files are."""
    try:
        config = config_from_arguments(args)
        if args.jobs is not None and args.jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    except (ValueError, ImportError) as error:
        parser.error(str(error))
    started = time.perf_counter()
    try:
        records = compare(config, out=args.out, jobs=args.jobs, quiet=args.quiet)
    except KeyboardInterrupt:
        where = f"; the finished runs are kept in {args.out}, rerun the same command to continue" if args.out else ""
        print(f"\ninterrupted{where}", file=sys.stderr)
        return 130
    elapsed = time.perf_counter() - started
    print(format_table(records, config, paper=args.paper))
    predict = sum(record["predict_time_s"] for record in records)
    env = sum(record["env_time_s"] for record in records)
    runs = f"{len(records)} runs"
    if args.out:
        summary = json.loads((Path(args.out) / "comparison.json").read_text())
        computed = summary["timing"]["runs_computed"]
        runs += f" ({computed} computed now, {len(records) - computed} resumed from --out)"
    print(
        f"\n{runs} in {elapsed:.1f} s wall time "
        f"(in the runs: {predict:.1f} s agents, {env:.1f} s environment; summed over processes)",
        file=sys.stderr,
    )
    if args.out:
        print(f"results in {args.out}: runs.csv, runs.jsonl, table.md, comparison.json, fig_*.png", file=sys.stderr)
    return 0


def _training_module():
    """``agents.experiments.training``, imported on demand (it needs Stable-Baselines3)."""
    try:
        # import_module, not ``from ... import``, so that a module blocked in sys.modules is
        # reported even after another part of the process imported it.
        training = importlib.import_module("agents.experiments.training")
    except ModuleNotFoundError as error:
        if error.name == "agents.experiments.training":
            raise SystemExit(
                "vs-gym train: agents/experiments/training.py is not available in this installation"
            ) from None
        raise SystemExit(
            f"vs-gym train needs the RL extra (missing module {error.name!r}): pip install 'vs-gym[rl]'"
        ) from None
    return training


def build_parser(with_training: bool = False) -> argparse.ArgumentParser:
    """The ``vs-gym`` parser; the ``train`` options are added only ``with_training`` (imports SB3)."""
    parser = argparse.ArgumentParser(prog="vs-gym", description="Uncalibrated stereo visual servoing: experiments.")
    commands = parser.add_subparsers(dest="command", required=True)
    add_compare_arguments(
        commands.add_parser(
            "compare",
            help="the paper's comparison (Table 1, Figs. 2-4)",
            description=__doc__,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
    )
    add_compare_arguments(
        commands.add_parser("demo", help="a quick comparison: 5 points, 5 trajectories, one seed"), DEMO_SETTINGS
    )
    train = commands.add_parser("train", help="train a Stable-Baselines3 policy (needs the rl extra)")
    if with_training:
        _training_module().add_arguments(train)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``vs-gym`` console script; returns the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    with_training = bool(argv) and argv[0] == "train"
    parser = build_parser(with_training)
    args = parser.parse_args(argv)
    if args.command == "train":
        return int(_training_module().main(args) or 0)
    return run_compare(args, parser)


if __name__ == "__main__":
    sys.exit(main())
