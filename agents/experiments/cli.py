"""The ``vs-gym`` command line: ``compare`` (the paper's Table 1), ``benchmark`` (the leaderboard), ``demo``, ``train``.

::

    vs-gym compare --out results --paper          # the paper's experiment, all cores
    vs-gym compare --agents FUNDMAT,RLS,ORACLE --points 5 --seeds 5 --out results
    vs-gym compare --agents "BROYDEN(alpha=0.2),RLS(forgetting_factor=0.98),KALMAN" \\
                   --noise "0.5,contaminated(p=0.02,outlier=5)" --teach-noise
    vs-gym compare --agents RLS,SB3:runs/ppo --points 5 --out results
    vs-gym compare --scenario outliers-2pct,latency --agents FUNDMAT,KALMAN-RGF --seeds 5
    vs-gym benchmark --seeds 5 --out bench        # every scenario: the leaderboard
    vs-gym compare --seeds 20 --backend ray --out results             # a local Ray instance
    vs-gym compare --seeds 100 --backend ray --address auto --out results  # on a Ray cluster
    vs-gym demo                                   # a quick look: 5 points, 5 trajectories
    vs-gym train --help                           # Stable-Baselines3 training (needs the rl extra)

``train`` is imported only when asked for, so ``compare`` works without Stable-Baselines3.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shlex
import signal
import sys
import time
import warnings
from pathlib import Path

from agents.experiments import leaderboard
from agents.experiments.comparison import (
    BACKENDS,
    CompareConfig,
    WorkerError,
    check_backend,
    check_output_directory,
    compare,
)
from agents.experiments.report import TABLE_GROUPS, format_table
from agents.laws import LAWS
from vs_gym.imaging import FEATURE_MODES
from vs_gym.validation import check_integer, split_list

#: Settings of ``vs-gym demo``: a comparison small enough to finish in seconds.
DEMO_SETTINGS = {"points": "5", "trajectories": 5, "seeds": "1"}
#: Settings of ``vs-gym benchmark``: every scenario, 5 points, 5 seeds (the leaderboard's, as options).
BENCHMARK_SETTINGS = {
    "points": ",".join(map(str, leaderboard.BENCHMARK_SETTINGS["points"])),
    "trajectories": leaderboard.BENCHMARK_SETTINGS["trajectories"],
    "seeds": str(leaderboard.BENCHMARK_SETTINGS["seeds"]),
    "scenario": leaderboard.BENCHMARK_SETTINGS["scenarios"],
}


def version() -> str:
    """The installed vs-gym version (the package's metadata, else ``vs_gym.__version__``)."""
    from importlib import metadata

    try:
        return metadata.version("vs-gym")
    except metadata.PackageNotFoundError:
        import vs_gym

        return vs_gym.__version__


def parse_seeds(text: str) -> tuple[int, ...]:
    """``--seeds``: a count ``N`` (seeds 0..N-1) or a comma-separated list (``"3,7"``; ``"7,"`` is seed 7 alone)."""
    from agents.experiments.comparison import parse_seeds as parse

    return parse(text)


def _noise_help(default: str) -> str:
    try:
        from vs_gym.noise import available_noise

        names = ", ".join(available_noise())
    except ImportError:  # before the noise registry
        names = "gaussian"
    return (
        "comma-separated added noise models: a number is Gaussian noise of that std in px, or a spec "
        f"NAME(key=value,...) of {names}, e.g. contaminated(p=0.02,outlier=5) (default {default})"
    )


def add_compare_arguments(
    parser: argparse.ArgumentParser,
    defaults: dict | None = None,
    default_agents: str = "the paper's eight, FIXED and ORACLE",
) -> None:
    """The options of ``compare`` (and ``demo`` and ``benchmark``, with other defaults).

    ``default_agents`` says, in the help, which agents run without ``--agents``.
    """
    defaults = {"points": None, "noise": None, "trajectories": 50, "seeds": "1", "scenario": None, **(defaults or {})}
    parser.add_argument(
        "--agents",
        default=None,
        help="comma-separated agent specs: registered names with options, e.g. "
        "BROYDEN(alpha=0.2),RLS(forgetting_factor=0.98), or SB3:PATH of a saved policy; "
        f"default: {default_agents}",
    )
    parser.add_argument(
        "--points",
        default=defaults["points"],
        help="comma-separated dot counts, 2..5 (default 2,3,4,5; 5 with --scenario)"
        if defaults["points"] is None
        else "comma-separated dot counts, 2..5 (default %(default)s)",
    )
    if defaults["scenario"] is None:
        # (benchmark runs scenarios, which set the noise and the protocol: it has neither option)
        parser.add_argument(
            "--noise",
            default=defaults["noise"],
            help=_noise_help(
                "%(default)s" if defaults["noise"] is not None else "0,0.5; with --scenario, the scenario's"
            ),
        )
    add_scenario_argument(parser, defaults["scenario"])
    if defaults["scenario"] is None:
        parser.add_argument(
            "--teach-noise",
            action="store_true",
            help="put the added noise on the taught references too (v0.1's protocol); default: the paper's "
            "protocol, the references carry the detection error only",
        )
    parser.add_argument(
        "--trajectories",
        type=int,
        default=defaults["trajectories"],
        help="linked trajectories per run, >= 1 (default %(default)s)",
    )
    parser.add_argument(
        "--seeds",
        default=defaults["seeds"],
        help="number of seeds N (seeds 0..N-1) or a comma-separated list, e.g. 3,7 (default %(default)s)",
    )
    parser.add_argument(
        "--law",
        default="predictive",
        help=f"control-law spec of the classical agents, one of {', '.join(LAWS)} with options, e.g. "
        "filtered(window=10); feedforward is privileged (default %(default)s)",
    )
    parser.add_argument(
        "--feature-mode", default="projected", choices=FEATURE_MODES, help="image features (default %(default)s)"
    )
    parser.add_argument(
        "--index",
        default="paper,jacobian",
        help=f"row groups of the printed table, comma-separated among {', '.join(TABLE_GROUPS)}: paper is "
        "Indices 0, 1, 2 (Table 1), 0m Index 0 on the measured features, jacobian the estimate against the "
        "true Jacobian (default %(default)s)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="worker processes; 1 runs in-process (default: every core); with --backend ray the CPUs of the "
        "local Ray instance, or the most runs in flight on a cluster",
    )
    parser.add_argument(
        "--backend",
        default="process",
        choices=BACKENDS,
        help="where runs go: process, a pool of processes on this machine; ray, Ray tasks (needs the ray "
        "extra: pip install 'vs-gym[ray]') on a local Ray instance, or on the cluster of --address "
        "(default %(default)s)",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="with --backend ray, the Ray cluster: auto (the cluster this machine is a node of), HEAD:6379, or "
        "ray://HEAD:10001 (Ray Client, from outside the cluster). Set it up with ray start --head on one "
        "node and ray start --address=HEAD:6379 on the others, the same vs-gym installed on each; records "
        "stream back into --out here (default: start a local Ray instance)",
    )
    parser.add_argument(
        "--out",
        default=None,
        help="output directory: runs are kept there as they finish and skipped on a rerun; checked before any run",
    )
    parser.add_argument("--paper", action="store_true", help="show the paper's Table 1 values beside ours")
    parser.add_argument("--no-figures", action="store_true", help="with --out, write the tables but no figures")
    parser.add_argument(
        "--quiet", action="store_true", help="no progress (default: a bar on a terminal, a line every 5 s otherwise)"
    )
    parser.add_argument(
        "--import",
        dest="imports",
        action="append",
        default=[],
        metavar="MODULE",
        help="import MODULE first (for agents it registers), found in the working directory too; repeatable",
    )

    # A bad option is told with the usage of the command it was given to (run_compare's parser).
    parser.set_defaults(command_parser=parser)


def add_scenario_argument(parser: argparse.ArgumentParser, default: str | None = None) -> None:
    """``--scenario``: named scenarios of :mod:`agents.experiments.scenarios`."""
    from agents.experiments.scenarios import available_scenarios

    parser.add_argument(
        "--scenario",
        default=default,
        help=f"comma-separated scenarios (or all) among {', '.join(available_scenarios())}: each sets the noise, "
        "the protocol and env options of its runs"
        + (" (default %(default)s)" if default else " (not with --noise or --teach-noise)"),
    )


def config_from_arguments(args: argparse.Namespace) -> CompareConfig:
    """The :class:`CompareConfig` of parsed ``compare`` arguments (ValueError if invalid).

    The list options are handed over as written: :class:`CompareConfig` parses them, so the
    command line and the Python API give them one meaning.
    """
    if args.imports and os.getcwd() not in sys.path and "" not in sys.path:
        # The console script's sys.path starts at its own directory: look where the user is too.
        sys.path.insert(0, os.getcwd())
    scenario = getattr(args, "scenario", None)
    noise, teach_noise = getattr(args, "noise", None), getattr(args, "teach_noise", False)  # (benchmark has neither)
    if scenario is not None and (noise is not None or teach_noise):
        raise ValueError("--scenario sets the noise and the protocol of its runs: do not pass --noise or --teach-noise")
    settings = {
        "points": args.points if args.points is not None else ("5" if scenario is not None else "2,3,4,5"),
        "noise": noise if noise is not None else "0,0.5",
        "seeds": args.seeds,
        "trajectories": args.trajectories,
        "law": args.law,
        "feature_mode": args.feature_mode,
        "teach_noise": teach_noise,
        "imports": tuple(args.imports),
    }
    if scenario is not None:
        settings["scenarios"] = scenario
    if args.agents is not None:
        # The leaderboard's list may name its default agents as DEFAULT (--agents DEFAULT,SB3:RUN).
        settings["agents"] = leaderboard.expand_agents(args.agents) if args.command == "benchmark" else args.agents
    elif args.command == "benchmark":
        settings["agents"] = leaderboard.DEFAULT_AGENTS
    return CompareConfig(**settings)


def _terminate_as_interrupt(signum, frame):
    # SIGTERM (a scheduler, ``kill``) ends a comparison as Ctrl-C does: finished runs kept, clean exit.
    raise KeyboardInterrupt


def _one_line_warnings(message, category, filename, lineno, file=None, line=None):
    print(f"vs-gym compare: {message}", file=sys.stderr if file is None else file)


def run_compare(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """``vs-gym compare``: check everything, run, print the table, say where the files are."""
    warnings.showwarning = _one_line_warnings
    try:
        config = config_from_arguments(args)
        if args.command == "benchmark":  # learned agents: never on a seed they have seen (refused)
            for note in leaderboard.check_learned_seeds(config.agents, config.seeds):
                warnings.warn(note, UserWarning, stacklevel=1)
        groups = split_list(args.index, "--index")
        format_table([], groups=groups)  # checks the groups
        if args.jobs is not None:
            check_integer("--jobs", args.jobs, low=1)
        check_backend(args.backend, args.address)
        if args.out is not None:
            check_output_directory(args.out)
    except ValueError as error:
        parser.error(str(error))
    started = time.perf_counter()
    try:  # only the main thread may set a handler (cli.main called from a thread: no handler)
        previous_handler = signal.signal(signal.SIGTERM, _terminate_as_interrupt)
    except ValueError:
        previous_handler = None
    try:
        records = compare(
            config,
            out=args.out,
            jobs=args.jobs,
            quiet=args.quiet,
            figures=not args.no_figures,
            backend=args.backend,
            address=args.address,
        )
    except KeyboardInterrupt:
        where = f"; the finished runs are kept in {args.out}, rerun the same command to continue" if args.out else ""
        print(f"\ninterrupted{where}", file=sys.stderr)
        return 130
    except (WorkerError, ConnectionError) as error:
        print(f"\nvs-gym compare: {error}", file=sys.stderr)
        return 1
    finally:
        if previous_handler is not None:
            signal.signal(signal.SIGTERM, previous_handler)
    elapsed = time.perf_counter() - started
    if args.command == "benchmark":
        print(leaderboard.format_leaderboard(records, config, command=getattr(args, "command_line", None)))
    else:
        print(_tables(records, config, args, groups))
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
        leaderboard_file = ", leaderboard.md" if len(config.scenarios) > 1 else ""  # (one per scenario table)
        figures = "" if args.no_figures else ", fig_*.png and fig_*.svg"
        print(
            f"results in {args.out}: runs.csv, runs.jsonl, table.md{leaderboard_file}, comparison.json{figures}",
            file=sys.stderr,
        )
    return 0


def _tables(records, config, args, groups) -> str:
    """The printed result: the table, per scenario for several, then their leaderboard."""
    if len(config.scenarios) <= 1:
        return format_table(records, config, paper=args.paper, groups=groups)
    from agents.experiments.leaderboard import format_leaderboard

    tables = []
    for part in config.scenario_configs():
        mine = [record for record in records if record.get("scenario") == part.scenario]
        tables.append(f"Scenario {part.scenario}\n" + format_table(mine, part, paper=args.paper, groups=groups))
    return "\n\n".join(tables) + "\n\n" + format_leaderboard(records, config)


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
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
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
    add_compare_arguments(
        commands.add_parser(
            "benchmark",
            help="the robustness suite: every scenario, the leaderboard (5 points, 5 seeds)",
            description="Run the leaderboard's agents on every scenario of agents.experiments.scenarios and "
            "print the leaderboard (scenario x agent: Index 2, Index 0, Jacobian error, failures, rank); with "
            "--out also leaderboard.md, table.md and fig_leaderboard.png/.svg there, resumable. Default agents: "
            "the paper's eight, FIXED, the newer estimators, the winner KALMAN-RGF, ORACLE and "
            "ORACLE(law=feedforward) (privileged bounds); DEFAULT in --agents stands for them "
            "(--agents DEFAULT,SB3:RUN adds a learned agent). A learned agent is refused on a seed its run "
            "trained or evaluated on; its rows carry its training seeds, budget and machine.",
        ),
        BENCHMARK_SETTINGS,
        default_agents="the leaderboard's (DEFAULT, above)",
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
    args.command_line = "vs-gym " + " ".join(shlex.quote(part) for part in argv)
    if args.command == "train":
        return int(_training_module().main(args) or 0)
    return run_compare(args, args.command_parser)


if __name__ == "__main__":
    sys.exit(main())
