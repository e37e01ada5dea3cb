"""The examples run and do what their docstrings say."""

from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_quickstart_tracks_every_reference(capsys):
    quickstart = runpy.run_path(str(EXAMPLES / "quickstart.py"))
    summary = quickstart["main"](seed=3)
    # 50 trajectories of 30 references, every one tracked, to within a few px and mm of the
    # references (the proportional law with the true Jacobian lags one reference step).
    assert summary["tracking_steps"] == 50 * 30
    assert np.isfinite(list(summary.values())).all()
    assert summary["rms_feature_error_px"] < 10.0 and summary["index_2"] < 5.0
    assert "index_0" in capsys.readouterr().out


def test_outlier_robustness_runs_every_agent_on_paired_seeds(capsys):
    example = runpy.run_path(str(EXAMPLES / "outlier_robustness.py"))
    results = example["main"](seeds=(0,), trajectories=2)
    assert set(results) == set(example["AGENTS"])
    for name in ("10+REL", "FUNDMAT", "RLS", "KALMAN", "ORACLE"):
        assert np.isfinite(results[name]["index_2"]) and results[name]["failures"] == 0
    assert "noise-free index 0" in capsys.readouterr().out


def test_sensitivity_sweep_writes_its_charts_and_weight_zero_is_10_rel(tmp_path):
    example = runpy.run_path(str(EXAMPLES / "sensitivity.py"))
    results = example["sweep"]("FUNDMAT", seeds=2, trajectories=1, out=None, jobs=1, noise=0.5)
    assert set(results) == set(example["SWEEPS"]["FUNDMAT"][1])
    # Weight 0 leaves the epipolar rows out, so FUNDMAT is 10+REL: an independent run must agree.
    from agents.experiments import compare

    reference = compare(agents=["10+REL"], points=[5], noise=[0.5], seeds=2, trajectories=1, jobs=1)
    assert results[0.0][0] == pytest.approx(np.mean([record["index_2"] for record in reference]), rel=1e-12)
    paths = example["chart"]("FUNDMAT", results, tmp_path / "sensitivity_FUNDMAT", 0.5)
    assert [path.suffix for path in paths] == [".png", ".svg"] and all(path.stat().st_size > 0 for path in paths)


def test_paper_study_paired_differences_match_scipys_paired_t_interval(tmp_path):
    from scipy import stats

    study = runpy.run_path(str(EXAMPLES / "paper_study.py"))
    rng = np.random.default_rng(7)
    first = dict(enumerate(rng.normal(1.0, 0.2, 6)))
    second = {seed: value + rng.normal(0.1, 0.05) for seed, value in first.items()}
    second[99] = 5.0  # a seed only one agent has is not a pair
    mean, half_width, wins, pairs = study["paired_difference"](first, second)
    interval = stats.ttest_rel(list(first.values()), [second[s] for s in first]).confidence_interval(0.95)
    assert pairs == 6 and wins == sum(first[s] < second[s] for s in first)
    assert mean == pytest.approx((interval.low + interval.high) / 2) and half_width == pytest.approx(
        (interval.high - interval.low) / 2
    )
    document = tmp_path / "results.md"
    document.write_text("prose\n<!-- BEGIN a -->\nold\n<!-- END a -->\nmore prose\n")
    assert study["write_sections"](document, {"a": "| new |", "b": "x"}) == ["b"]
    assert document.read_text() == "prose\n<!-- BEGIN a -->\n| new |\n<!-- END a -->\nmore prose\n"


def test_vector_batch_gives_each_env_the_run_of_a_single_env(capsys):
    import gymnasium as gym

    import agents
    import vs_gym  # noqa: F401

    example = runpy.run_path(str(EXAMPLES / "vector_batch.py"))
    result = example["main"](n_envs=3, agent_name="KALMAN", noise_std=0.5, n_trajectories=1, seed=7)
    assert "env steps/s" in capsys.readouterr().out
    # The second implementation: each env run alone, seeded as the example seeds env i, with a single agent.
    for index in range(3):
        env = gym.make("vs_gym/StereoTracking-v0", noise_std=0.5, n_trajectories=1)
        agent = agents.make("KALMAN", env=env)
        observation, _ = env.reset(seed=7 + index)
        errors, done = [], False
        while not done:
            action, _ = agent.predict(observation)
            observation, reward, terminated, truncated, _ = env.step(action)
            errors.append(-reward)
            done = terminated or truncated
        assert result["steps"][index] == len(errors)
        assert abs(result["mean_error_px"][index] - np.mean(errors)) < 1e-9
