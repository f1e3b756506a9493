"""A grid run folder: its files, a kill and a resume that loses and repeats no point, and the
same grid sharded over two host devices (a fresh process), or trained by two processes
(grid.processes=2), giving the same points; one of the two processes killed mid-grid, then
resumed, loses and repeats no point."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from support import TINY, Killed, environ_without_xla_flag, kill_after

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
    with open(os.path.join(out["run_dir"], "timing.json")) as f:
        assert json.load(f)["cpu"]  # a grid's wall time belongs to its CPU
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
    env = environ_without_xla_flag("host_platform_device_count")
    res = subprocess.run([sys.executable, "-m", "jaxcsdac.train", *args], env=env,
                         capture_output=True, text=True, timeout=800)
    assert res.returncode == 0, res.stderr[-2000:]
    with open(os.path.join(two, "timing.json")) as f:
        assert json.load(f)["devices"] == 2
    for a, b in zip(point_rows(out["run_dir"]), point_rows(two), strict=True):
        assert (a["mu1"], a["seed"]) == (b["mu1"], b["seed"])
        for k in ("updates", "mean_power_w", "control_return", "episode_length"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-6, err_msg=k)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_grid_trained_on_two_host_devices_resumes_and_loads_on_one(tmp_path):
    """3 seeds on 2 host devices train as one batch of 4 slots (the last point repeated);
    resumed in this 1-device process the grid keeps that layout, so its timing.json and
    every point's checkpoint still load (they were refused as unreadable before)."""
    from jaxcsdac.train.grid import load_grid_point

    run_dir = str(tmp_path / "two")
    args = [f"{k}={json.dumps(v) if isinstance(v, list) else v}" for k, v in TINY.items()]
    res = subprocess.run([sys.executable, "-m", "jaxcsdac.train", *args, f"run_dir={run_dir}",
                          "grid.seeds=3", "grid.devices=2"],
                         env=environ_without_xla_flag("host_platform_device_count"),
                         capture_output=True, text=True, timeout=800)
    assert res.returncode == 0, res.stderr[-2000:]
    before = point_rows(run_dir)
    grid_run(resolve_config(dict(TINY, run_dir=run_dir, resume=True)),
             GridConfig.from_flat({"seeds": 3}))
    with open(os.path.join(run_dir, "timing.json")) as f:
        assert json.load(f)["batch_size"] == 4
    assert point_rows(run_dir) == before
    _, ts, step = load_grid_point(run_dir, 2)
    assert step > 0 and int(ts.iteration) == step


# --- the same grid as 2 processes on this machine (grid.processes=2) ---
def grid_command(run_dir, **train):
    args = [f"{k}={json.dumps(v) if isinstance(v, list) else v}"
            for k, v in {**TINY, **train}.items()]
    return [sys.executable, "-m", "jaxcsdac.train", *args, f"run_dir={run_dir}",
            "grid.mu1=[0.1,1.0]", "grid.seeds=2", "grid.batch_size=2", "grid.processes=2"]


@pytest.fixture(scope="module")
def two_process_grid(tmp_path_factory):
    run_dir = str(tmp_path_factory.mktemp("grid") / "two-processes")
    res = subprocess.run(grid_command(run_dir), capture_output=True, text=True, timeout=800)
    assert res.returncode == 0, res.stderr[-3000:]
    return run_dir, res


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_two_processes_give_the_same_points(one_device_grid, two_process_grid):
    out, _ = one_device_grid
    two, res = two_process_grid
    with open(os.path.join(two, "timing.json")) as f:
        timing = json.load(f)
    assert (timing["processes"], timing["devices"]) == (2, 2)
    assert res.stdout.count("Pareto-optimal") == 1  # one table: process 0's
    rows = point_rows(two)
    assert [r["point"] for r in rows] == [0, 1, 2, 3]  # every point once
    for a, b in zip(point_rows(out["run_dir"]), rows, strict=True):
        assert (a["mu1"], a["seed"]) == (b["mu1"], b["seed"])
        for k in ("updates", "mean_power_w", "control_return", "episode_length"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-6, err_msg=k)
    # the checkpoints both processes wrote, read back by this one process
    from jaxcsdac.train.grid import load_grid_point
    _, ts, step = load_grid_point(two, 3)
    assert step == 4 and int(ts.iteration) == 4


def member_pid(launcher: subprocess.Popen, process_id: int) -> int:
    """The pid of the launcher's member ``process_id`` (from /proc)."""
    task = f"/proc/{launcher.pid}/task"
    for tid in os.listdir(task):
        with open(f"{task}/{tid}/children") as f:
            for pid in f.read().split():
                with open(f"/proc/{pid}/cmdline") as c:
                    if f"grid.process_id={process_id}" in c.read().split("\0"):
                        return int(pid)
    raise LookupError(process_id)


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_a_killed_process_then_resume_loses_and_repeats_no_point(two_process_grid, tmp_path):
    two, _ = two_process_grid
    run_dir = str(tmp_path / "killed")
    # a checkpoint after every iteration, so that the kill falls inside the second batch
    cmd = grid_command(run_dir, log_every=1)
    launcher = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True)
    mid_batch = os.path.join(run_dir, "batches", "0001", "checkpoints", "1")
    while not os.path.isdir(mid_batch):
        assert launcher.poll() is None, launcher.stderr.read()[-3000:]
        time.sleep(0.02)
    os.kill(member_pid(launcher, 1), signal.SIGKILL)
    _, err = launcher.communicate(timeout=300)
    errors = [line for line in err.splitlines() if line.startswith("error: grid process 1")]
    assert launcher.returncode == 1 and errors, err[-3000:]
    assert errors[-1].startswith("error: grid process 1 of 2 was killed by SIGKILL; the others "
                                 "were stopped; resume with resume=true")
    assert [r["point"] for r in point_rows(run_dir)] == [0, 1]  # the first batch only
    res = subprocess.run([*cmd, "resume=true"], capture_output=True, text=True, timeout=800)
    assert res.returncode == 0, res.stderr[-3000:]
    # the second batch restored from its checkpoint across both processes; chunking never
    # changes the numbers, so the rows equal the uninterrupted run's exactly
    assert point_rows(run_dir) == point_rows(two)
