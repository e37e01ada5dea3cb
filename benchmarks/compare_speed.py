"""Wall time of ``vs-gym compare``: the default one-seed table and ``--seeds 20``, against a reference.

Runs, in one process and into fresh temporary directories (nothing resumed), with ``--jobs``
worker processes:

1. the default table (the paper's eight, FIXED and ORACLE; 2-5 points; noise 0 and 0.5 px;
   50 linked trajectories; one seed). Goal: under 5 s on the project's 2-core machine;
2. the same with 20 seeds (1,600 runs). Goal: under 60 s there.

The seeds of a cell run as one batched episode wherever the agent supports it
(:func:`agents.experiments.harness.supports_batch`); ``--single`` runs every seed alone, for
comparison. The reference, measured in the same run, is one 5-point ORACLE episode in this
process: every time is also given as a multiple of it, which is comparable across machines. The
machine's load average is printed too: above the core count the machine is shared and every time
is inflated.

Each table's CPU time (this process and its workers) is printed too: less sensitive to other
processes than the wall time. Each table is broken down into its parts: the runs (summed over
the worker processes, and that sum divided by the jobs), the start-up of the worker processes
(spawned, each importing the project), the reports written at the end (tables, JSON, figures),
and the rest (the imbalance of the last units between the workers, storing the records,
planning). A floor follows: the wall time the table would take if every agent cost what FIXED
costs (a fixed Jacobian and the control law, no estimation), from FIXED's runs in the same table;
the gap between it and the measured time is the estimators' own arithmetic.

Run: ``PYTHONPATH=. python benchmarks/compare_speed.py [--jobs 2] [--seeds 20] [--single]``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections import defaultdict

from agents.experiments import comparison, harness
from agents.experiments.comparison import CompareConfig, compare

#: Goals on the project's 2-core machine (s): the default one-seed table, and --seeds 20.
GOAL_ONE_SEED_S = 5.0
GOAL_SEEDS_S = 60.0
#: The agent that estimates nothing (a fixed Jacobian): its cost is the floor of every agent's.
FLOOR_AGENT = "FIXED"


def reference_episode_s(trajectories: int) -> float:
    """Wall time of one 5-point ORACLE episode in this process (s), best of three."""
    best = float("inf")
    for _ in range(3):
        started = time.perf_counter()
        env = harness.make_env(5, 0.5, n_trajectories=trajectories)
        harness.run_episode(env, harness.make_agent("ORACLE", env), seed=0)
        best = min(best, time.perf_counter() - started)
    return best


def worker_start_up_s(jobs: int) -> float:
    """Wall time (s) for ``jobs`` spawned worker processes to import the project and answer, as a comparison's pool."""
    import concurrent.futures
    import multiprocessing

    started = time.perf_counter()
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        list(pool.map(comparison.plan_units, [[]] * jobs))
    return time.perf_counter() - started


def cpu_time_s() -> float:
    """CPU time (s) of this process and of its finished worker processes (user + system)."""
    import resource

    usages = (resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return sum(usage.ru_utime + usage.ru_stime for usage in usages)


def timed_compare(config: CompareConfig, jobs: int) -> tuple[float, float, list[dict], float]:
    """Wall time (s) of ``compare(config)`` into a fresh directory, of its reports (s), its records, its CPU time (s).

    The CPU time, of this process and the comparison's workers, is less sensitive than the wall
    time to other processes sharing the machine.
    """
    original, reports = comparison.write_reports, []

    def timed_reports(*args, **kwargs):
        started = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            reports.append(time.perf_counter() - started)

    comparison.write_reports = timed_reports
    try:
        with tempfile.TemporaryDirectory() as out:
            started, cpu = time.perf_counter(), cpu_time_s()
            records = compare(config, out=out, jobs=jobs, quiet=True, figures=True)
            return time.perf_counter() - started, sum(reports), records, cpu_time_s() - cpu
    finally:
        comparison.write_reports = original


def load_text() -> str:
    if not hasattr(os, "getloadavg"):
        return "unknown"
    return ", ".join(f"{value:.1f}" for value in os.getloadavg())


def report(
    title: str,
    elapsed: float,
    records: list[dict],
    reference: float,
    goal: float,
    jobs: int,
    reports_s: float,
    start_up_s: float,
    cpu_s: float,
) -> None:
    verdict = "meets" if elapsed <= goal else "misses"
    print(
        f"{title}: {len(records)} runs in {elapsed:.1f} s wall ({elapsed / reference:.0f} reference episodes), "
        f"{cpu_s:.1f} s CPU; goal {goal:.0f} s with 2 jobs: {verdict} it (load now {load_text()})"
    )
    per_agent = defaultdict(lambda: [0.0, 0.0, 0.0])
    for record in records:
        totals = per_agent[record["agent"]]
        totals[0] += record["wall_time_s"]
        totals[1] += record["predict_time_s"]
        totals[2] += record["env_time_s"]
    summed = sum(totals[0] for totals in per_agent.values())
    rest = elapsed - summed / jobs - start_up_s - reports_s
    print(
        f"  parts (s): runs {summed:.1f} summed over processes, {summed / jobs:.1f} per job; worker start-up "
        f"~{start_up_s:.1f}; reports {reports_s:.1f}; the rest (imbalance, storing, planning) ~{rest:.1f}"
    )
    print(f"  {'agent':10s} {'batched':>7s} {'runs s':>8s} {'predict s':>10s} {'env s':>8s} {'x ref':>7s}")
    for agent, (wall, predict, env) in sorted(per_agent.items(), key=lambda item: -item[1][0]):
        batched = "yes" if comparison.BATCHED_SWEEPS and harness.supports_batch(agent) else "no"
        print(f"  {agent:10s} {batched:>7s} {wall:8.2f} {predict:10.2f} {env:8.2f} {wall / reference:7.1f}")
    if FLOOR_AGENT in per_agent:
        # What the table would take if each agent cost what FIXED costs (which estimates nothing:
        # a fixed Jacobian and the law): the env, the harness, the law, the workers and the reports.
        floor = per_agent[FLOOR_AGENT][0] * len(per_agent) / jobs + start_up_s + reports_s + max(rest, 0.0)
        print(
            f"  floor: {floor:.1f} s wall if every agent cost what {FLOOR_AGENT} costs ({FLOOR_AGENT}'s runs "
            f"{per_agent[FLOOR_AGENT][0]:.2f} s x {len(per_agent)} agents / {jobs} jobs, plus the start-up, "
            f"reports and rest above); the agents' own arithmetic is the other {elapsed - floor:.1f} s"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--trajectories", type=int, default=50)
    parser.add_argument("--seeds", type=int, default=20, help="seeds of the second table (default 20)")
    parser.add_argument("--single", action="store_true", help="run every seed alone (no batched episodes)")
    parser.add_argument("--default-only", action="store_true", help="time the default one-seed table only")
    args = parser.parse_args()
    comparison.BATCHED_SWEEPS = not args.single
    reference = reference_episode_s(args.trajectories)
    start_up = worker_start_up_s(args.jobs)
    one_seed = CompareConfig(trajectories=args.trajectories)
    print(
        f"machine: {os.cpu_count()} cores, load average {load_text()} (1, 5, 15 min); jobs {args.jobs}; "
        f"{args.trajectories} trajectories; agents {', '.join(one_seed.agents)}; batched sweeps "
        f"{'on' if comparison.BATCHED_SWEEPS else 'off'} (vector env "
        f"{'yes' if harness.vector_env_available() else 'no'}, batched agents "
        f"{'yes' if harness.batched_agents_available() else 'no'})"
    )
    print(
        f"reference: one 5-point ORACLE episode in-process {reference:.3f} s; "
        f"{args.jobs} worker processes start in {start_up:.2f} s"
    )
    elapsed, reports, records, cpu = timed_compare(one_seed, args.jobs)
    report("default table (1 seed)", elapsed, records, reference, GOAL_ONE_SEED_S, args.jobs, reports, start_up, cpu)
    if args.default_only:
        return
    many = CompareConfig(trajectories=args.trajectories, seeds=args.seeds)
    elapsed, reports, records, cpu = timed_compare(many, args.jobs)
    report(f"--seeds {args.seeds}", elapsed, records, reference, GOAL_SEEDS_S, args.jobs, reports, start_up, cpu)


if __name__ == "__main__":
    main()
