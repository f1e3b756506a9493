"""The last-chunk benchmark: both ways of running a shorter last chunk timed, and the chunk
program with and without its active count. No wall-clock number is asserted."""

from __future__ import annotations

import json

import pytest

from benchmarks import last_chunk


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_last_chunk_benchmark_times_both_ways(tmp_path):
    argv = ["env=cartpole", "num_envs=4", "length=2", "remainder=1", "rounds=1", "min_s=0",
            f"out={tmp_path}"]
    assert last_chunk.main(argv) == 0
    report = json.loads((tmp_path / "last_chunk.json").read_text())
    assert set(report["chunk"]) == {"plain scan", "counted loop"}
    assert all(r["env_steps_per_s"] > 0 for r in report["chunk"].values())
    assert set(report["last_chunk_s"]) == {"second program", "same program"}
    md = (tmp_path / "last_chunk.md").read_text()
    assert "benchmarks.last_chunk env=cartpole" in md and "| the last chunk, s" in md


@pytest.mark.parametrize("argv, message", [
    (["batch=3"], "unknown key 'batch'"),
    (["length=3", "remainder=3"], "remainder must be in 1..2"),
])
def test_last_chunk_rejects_bad_keys(argv, message):
    with pytest.raises(SystemExit, match=message):
        last_chunk.main(argv)
