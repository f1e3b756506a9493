"""The grid-across-processes benchmark on a tiny config: every layout runs through the real
grid command, the group's layouts put 2 devices in the mesh, and the report has its fields
(no time asserted)."""

import json

import pytest

from benchmarks.grid_processes import layouts, main


def test_layouts():
    assert layouts(2) == [(1, 1, False), (1, 2, False), (2, 1, True), (2, 1, False)]


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_grid_processes_tiny(tmp_path):
    argv = ["points=2", "iterations=3", "num_envs=8", "unroll_length=8",
            "num_minibatches=2", "update_epochs=1", "hidden=[8,8]"]
    assert main(argv, results_dir=str(tmp_path)) == 0
    report = json.loads((tmp_path / "grid_processes.json").read_text())
    rows = report["results"]
    assert [(r["processes"], r["devices"]) for r in rows] == [(1, 1), (1, 2), (2, 2), (2, 2)]
    for r in rows:
        assert r["steady_steps_per_s"] > 0 and r["chunks_timed"] == 2 and r["first_chunk_s"] > 0
    md = (tmp_path / "grid_processes.md").read_text()
    assert "each on its own core (the launcher)" in md and "sharing the cores" in md
