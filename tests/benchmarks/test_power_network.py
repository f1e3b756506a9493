"""The per-sub-carrier network benchmark: each size's training iteration timed in turn and
set against the first. No wall-clock number is asserted."""

from __future__ import annotations

import json

import pytest

from benchmarks import power_network


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_power_network_benchmark_times_each_size(tmp_path):
    argv = ["env=cartpole", "num_envs=4", "sizes=[[8,8],[4]]", "rounds=1", "min_s=0",
            f"out={tmp_path}"]
    assert power_network.main(argv) == 0
    report = json.loads((tmp_path / "power_network.json").read_text())
    assert [r["power_hidden"] for r in report["rows"]] == [[8, 8], [4]]
    assert report["rows"][0]["speedup_vs_first"] == 1.0
    assert all(r["env_steps_per_s"] > 0 for r in report["rows"])
    md = (tmp_path / "power_network.md").read_text()
    assert "benchmarks.power_network env=cartpole" in md and "| [4] |" in md


@pytest.mark.parametrize("argv, message", [
    (["batch=3"], "unknown key 'batch'"),
    (["physics=gpu"], "physics must be mjx or native"),
    (["sizes=[[16]]"], "at least two"),
    (["sizes=[[16],[0]]"], "at least two non-empty lists of widths >= 1"),
    (["sizes=[16,8]"], "list of lists"),
])
def test_power_network_rejects_bad_keys(argv, message):
    with pytest.raises(SystemExit, match=message):
        power_network.main(argv)
