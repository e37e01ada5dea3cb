"""The Ray backend of ``compare``: the records of the process pool, streamed into the same store.

One local Ray instance (started by ``compare`` itself, two CPUs) runs a small comparison whose
output directory already holds part of it, as an interrupted process-pool run leaves it: Ray
computes only the missing runs, and every record matches, field for field except the timing
columns (floats to 1e-9), the records the process pool computes for the whole comparison. Skipped without Ray
(the ``ray`` extra).
"""

from __future__ import annotations

import json

import pytest
from test_sweep_batch import assert_same_records

from agents.experiments import cli
from agents.experiments.comparison import CompareConfig, check_backend, compare

SMALL = {"agents": ("ORACLE", "RLS", "10LASTW"), "points": (3,), "noise": ("0", "0.5"), "trajectories": 2}


def test_ray_backend_gives_the_records_of_the_process_pool_and_resumes(tmp_path):
    pytest.importorskip("ray")
    config = CompareConfig(**SMALL, seeds=2)
    expected = compare(config, jobs=2)  # the process pool, no store
    out = tmp_path / "runs"
    compare(CompareConfig(**SMALL, seeds=(0,)), out=out, jobs=1, figures=False)  # a first part, stored
    records = compare(config, out=out, jobs=2, backend="ray", figures=False)
    assert len(records) == len(expected) == 12
    # Seed 0 ran alone, seed 1 in its batch; the records agree but for the last bits of the
    # Jacobian error (a batched estimator sums in another order).
    assert_same_records(records, expected)
    summary = json.loads((out / "comparison.json").read_text())
    assert summary["timing"]["runs_computed"] == 6  # seed 1 only: seed 0 was in the store
    lines = (out / "runs.jsonl").read_text().splitlines()
    assert len(lines) == 12


def test_backend_and_address_are_checked():
    with pytest.raises(ValueError, match="backend"):
        check_backend("dask")
    with pytest.raises(ValueError, match="address is for backend 'ray'"):
        check_backend("process", "auto")
    with pytest.raises(SystemExit):
        cli.main(["compare", "--agents", "RLS", "--points", "3", "--address", "auto"])


def test_an_address_where_no_cluster_answers_is_one_error_before_any_run(tmp_path, capsys):
    """Ray would retry such an address for minutes; the comparison says at once that nothing answers there."""
    pytest.importorskip("ray")
    import socket

    with socket.socket() as listener:  # a port of this host that is surely closed: bound, then released
        listener.bind(("127.0.0.1", 0))
        port = listener.getsockname()[1]
    settings = {"agents": ["FIXED"], "points": [2], "trajectories": 1}
    for address in (f"127.0.0.1:{port}", f"ray://127.0.0.1:{port}"):
        with pytest.raises(ConnectionError, match=f"nothing answers at 127.0.0.1:{port}"):
            compare(out=tmp_path / "out", backend="ray", address=address, figures=False, **settings)
    assert not (tmp_path / "out" / "runs.jsonl").exists() or not (tmp_path / "out" / "runs.jsonl").read_text()
    arguments = ["compare", "--agents", "FIXED", "--points", "2", "--trajectories", "1", "--quiet", "--no-figures"]
    assert cli.main([*arguments, "--backend", "ray", "--address", f"127.0.0.1:{port}"]) == 1
    assert f"vs-gym compare: address '127.0.0.1:{port}': nothing answers" in capsys.readouterr().err
