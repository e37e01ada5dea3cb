"""How sensitive are the estimators to their one tuning parameter? One chart per parameter.

Sweeps, under the default protocol (the paper's: added noise on the servoing measurements
only), BROYDEN's step ``alpha``, RLS's forgetting factor, KALMAN's state noise (``process_noise``,
the variance added to each Jacobian entry per move) and FUNDMAT's epipolar weight, at 5 points
with 0.5 px of added noise, over 5 seeds. Every value of a parameter is one agent spec
(``"RLS(forgetting_factor=0.98)"``), so the runs go through ``vs-gym compare`` and are paired: the
same seeds give every variant the same trajectories, references and noise. One chart per
parameter: Index 2 (mean joint-space error per reference) against the parameter with 95%
Student-t intervals, the default marked.

These are scoring seeds (0-4), so the charts show robustness, not a tuning: the defaults were
chosen on seeds 1000 and up by ``benchmarks/tune_defaults.py`` (``docs/tuning.md``).

Run: ``python examples/sensitivity.py --out results/sensitivity`` (100 runs; a rerun
resumes from ``--out``). Writes ``sensitivity_<AGENT>.png`` and ``.svg`` there.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from agents.experiments import compare
from agents.experiments.plots import new_figure, save_figure
from agents.experiments.report import confidence_interval

#: agent -> (parameter, values swept, the default, log axis?)
SWEEPS = {
    "BROYDEN": ("alpha", (0.05, 0.1, 0.2, 0.5, 1.0), 1.0, True),
    "RLS": ("forgetting_factor", (0.8, 0.9, 0.95, 0.98, 0.995), 0.9, False),
    "KALMAN": ("process_noise", (1e-6, 1e-5, 4e-5, 1e-4, 1e-3), 4e-5, True),
    # Weight 0 leaves the epipolar rows out: FUNDMAT is then exactly 10+REL.
    "FUNDMAT": ("epipolar_weight", (0.0, 1.0, 3.0, 10.0, 30.0), 3.0, False),
}


def spec(agent: str, parameter: str, value: float) -> str:
    """The agent spec of one swept value, e.g. ``RLS(forgetting_factor=0.98)``."""
    return f"{agent}({parameter}={value!r})"


def sweep(agent: str, seeds: int, trajectories: int, out: Path | None, jobs: int | None, noise: float):
    """Index 2 mean and 95% half width per swept value of ``agent``'s parameter."""
    parameter, values, _, _ = SWEEPS[agent]
    specs = [spec(agent, parameter, value) for value in values]
    records = compare(
        agents=specs,
        points=[5],
        noise=[noise],
        seeds=seeds,
        trajectories=trajectories,
        out=None if out is None else out / agent,
        jobs=jobs,
        quiet=False,
        figures=False,
    )
    results = {}
    for value, agent_spec in zip(values, specs, strict=True):
        runs = [r for r in records if r["agent"] == agent_spec and str(r["completed"]).lower() == "true"]
        failed = sum(int(r["failures"]) > 0 for r in records if r["agent"] == agent_spec)
        results[value] = (*confidence_interval([float(r["index_2"]) for r in runs]), failed)
    return results


def chart(agent: str, results: dict, stem: Path, noise: float) -> list[Path]:
    """One chart: Index 2 against the parameter, 95% intervals, the default marked."""
    parameter, _, default, logarithmic = SWEEPS[agent]
    figure = new_figure(5.0, 3.4)
    axes = figure.add_axes((0.15, 0.17, 0.8, 0.72))
    values = sorted(results)
    means = [results[value][0] for value in values]
    errors = [results[value][1] for value in values]
    axes.errorbar(values, means, yerr=errors, marker="o", capsize=4, color="tab:blue")
    for value in values:
        if results[value][2]:
            axes.annotate(f"{results[value][2]} failed", (value, results[value][0]), fontsize=7, color="tab:red")
    axes.axvline(default, color="grey", linestyle="--", linewidth=1)
    axes.text(default, axes.get_ylim()[1], " default", va="top", fontsize=8, color="grey")
    if logarithmic:
        axes.set_xscale("log")
    axes.set_xlabel(parameter)
    axes.set_ylabel("Index 2 (mm, deg)")
    axes.set_title(f"{agent}: 5 points, {noise:g} px, 95% intervals over seeds", fontsize=9)
    return save_figure(figure, stem)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 (default %(default)s)")
    parser.add_argument("--trajectories", type=int, default=50, help="linked trajectories per run (default 50)")
    parser.add_argument("--noise", type=float, default=0.5, help="added Gaussian noise, px (default 0.5)")
    parser.add_argument("--agents", default=",".join(SWEEPS), help="which sweeps (default: all)")
    parser.add_argument("--out", default="results/sensitivity", help="runs and charts (default %(default)s)")
    parser.add_argument("--jobs", type=int, default=None, help="worker processes (default: every core)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    everything = {}
    for agent in args.agents.split(","):
        if agent not in SWEEPS:
            parser.error(f"--agents: {agent!r} has no sweep; choose among {', '.join(SWEEPS)}")
        results = sweep(agent, args.seeds, args.trajectories, out, args.jobs, args.noise)
        chart(agent, results, out / f"sensitivity_{agent}", args.noise)
        parameter = SWEEPS[agent][0]
        print(f"\n{agent}: Index 2 at 5 points, {args.noise:g} px, by {parameter}")
        for value, (mean, half_width, failed) in sorted(results.items()):
            failures = f"  ({failed} failed)" if failed else ""
            print(f"  {parameter} = {value:<8g} {mean:.3f} ± {half_width:.3f}{failures}")
        everything[agent] = results
    return everything


if __name__ == "__main__":
    main()
