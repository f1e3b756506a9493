"""The grid speed-up benchmark on a tiny config: both device counts run, the second call of
every program hits the compile cache, and the report has its fields (no time asserted)."""

import json

import pytest

from benchmarks.grid_speedup import main


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_grid_speedup_tiny(tmp_path):
    argv = ["points=2", "iterations=1", "repeats=1", "devices=[1,2]", "num_envs=8",
            "unroll_length=8", "num_minibatches=2", "update_epochs=1", "hidden=[8,8]"]
    assert main(argv, results_dir=str(tmp_path)) == 0
    report = json.loads((tmp_path / "grid_speedup.json").read_text())
    one, two = report["results"]
    assert (one["devices"], two["devices"]) == (1, 2)
    assert one["vmapped_cache_size"] == 1 and one["sequential_cache_size"] == 1
    assert two["vmapped_cache_size"] == 1
    for k in ("vmapped_s", "sequential_s", "vmapped_over_sequential", "grid_compile_s"):
        assert one[k] > 0, k
    md = (tmp_path / "grid_speedup.md").read_text()
    assert "points vmapped | 2 |" in md and "one after another" in md
