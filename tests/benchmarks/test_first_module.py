"""The first module's benchmark: both variants timed on the same programs, the table's
ratio column relative to the paper's first module. No wall-clock number is asserted."""

from __future__ import annotations

import json

import pytest

from benchmarks import first_module


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_first_module_benchmark_writes_both_variants(tmp_path, capsys):
    assert first_module.main(["num_envs=4", "rounds=1", "min_s=0", f"out={tmp_path}"]) == 0
    with open(tmp_path / "first_module.json") as f:
        report = json.load(f)
    rows = report["rows"]
    assert [(r["variant"], r["program"]) for r in rows] == [
        (v, p) for v, _ in first_module.VARIANTS for p in ("training iteration", "rollout")]
    assert all(r["env_steps_per_s"] > 0 and r["calls"] >= 1 for r in rows)
    md = (tmp_path / "first_module.md").read_text()
    assert md.count("| 1.00 |") >= 2  # the paper's variant against itself
    assert "benchmarks.first_module num_envs=4" in md


def test_first_module_rejects_an_unknown_key():
    with pytest.raises(SystemExit, match="unknown key 'batch'"):
        first_module.main(["batch=3"])
