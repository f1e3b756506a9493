"""A grid run folder: its files, a kill and a resume that loses and repeats no point, and the
same grid sharded over two host devices (a fresh process) giving the same points."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from support import TINY, Killed, kill_after

from jaxcsdac.config import ConfigError
from jaxcsdac.sweep import format_grid_table, grid_run
from jaxcsdac.train.grid import GridConfig
from jaxcsdac.train.run import resolve_config
from jaxcsdac.train.run_folder import RunFolder

GRID = dict(mu1=[0.1, 1.0], seeds=2, batch_size=2)  # 4 points in 2 batches


def point_rows(run_dir):
    return RunFolder(run_dir).read_point_rows()


@pytest.fixture(scope="module")
def one_device_grid(tmp_path_factory):
    """The grid trained once on one device, shared by the tests of this module."""
    run_dir = str(tmp_path_factory.mktemp("grid") / "one")
    grid = GridConfig.from_flat(GRID)
    return grid_run(resolve_config(dict(TINY, run_dir=run_dir)), grid), grid


def test_grid_run_files(one_device_grid):
    out, _ = one_device_grid
    one = point_rows(out["run_dir"])
    assert [r["point"] for r in one] == [0, 1, 2, 3]
    for name in ("grid.csv", "pareto.csv", "grid.yaml", "config.yaml", "timing.json",
                 "figures/pareto_front.png"):
        assert os.path.exists(os.path.join(out["run_dir"], name)), name
    assert len(out["grid"]) == 2 and all(r["seeds"] == 2 for r in out["grid"])
    assert all(r["recovery"]["episodes"] == 3 for r in one)
    table = format_grid_table(out["grid"], out["pareto"], out["run_dir"])
    assert len(table.splitlines()) == 2 + 2
    # every point audited: the downlink's front and, in the report's block, its table
    assert os.path.exists(os.path.join(out["run_dir"], "figures", "power_qos_front.png"))
    assert all(r["power_ratio"] > 0 and r["delivery_ratio"] is not None for r in one)
    from jaxcsdac.report import grid_markdown
    docs = os.path.join(os.path.dirname(out["run_dir"]), "docs")
    os.makedirs(docs, exist_ok=True)
    block = grid_markdown(out["run_dir"], os.path.join(docs, "page.md"), "g")
    assert "allocator, same steps (W)" in block and "g_power_qos_front.png" in block
    assert os.path.exists(os.path.join(docs, "g_power_qos_front.png"))


@pytest.mark.timeout(900)
def test_killed_grid_resumes_without_losing_or_repeating_a_point(one_device_grid, tmp_path):
    out, grid = one_device_grid
    # killed after 3 chunks: the first batch done, the second half-way
    part = dict(TINY, run_dir=str(tmp_path / "part"))
    with pytest.raises(Killed):
        grid_run(resolve_config(part), grid, progress_fn=kill_after(3))
    assert len(point_rows(part["run_dir"])) == 2
    with pytest.raises(ConfigError, match="resume=true"):
        grid_run(resolve_config(part), grid)
    grid_run(resolve_config({**part, "resume": True}), grid)
    assert point_rows(part["run_dir"]) == point_rows(out["run_dir"])


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_two_host_devices_give_the_same_points(one_device_grid, tmp_path):
    out, _ = one_device_grid
    two = str(tmp_path / "two")
    args = [f"{k}={json.dumps(v) if isinstance(v, list) else v}" for k, v in TINY.items()]
    args += [f"run_dir={two}", "grid.mu1=[0.1,1.0]", "grid.seeds=2", "grid.batch_size=2",
             "grid.devices=2"]
    # the session's XLA flags without a host device count (grid.devices sets it)
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                     if "host_platform_device_count" not in f)
    env = {**os.environ, "XLA_FLAGS": flags}
    res = subprocess.run([sys.executable, "-m", "jaxcsdac.train", *args], env=env,
                         capture_output=True, text=True, timeout=800)
    assert res.returncode == 0, res.stderr[-2000:]
    with open(os.path.join(two, "timing.json")) as f:
        assert json.load(f)["devices"] == 2
    for a, b in zip(point_rows(out["run_dir"]), point_rows(two), strict=True):
        assert (a["mu1"], a["seed"]) == (b["mu1"], b["seed"])
        for k in ("updates", "mean_power_w", "control_return", "episode_length"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-6, err_msg=k)
