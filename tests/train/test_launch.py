"""The local launcher of ``grid.processes=N`` (``jaxcsdac.train.launch``): each member's
command line and environment, and a member's failure as one line from the launcher. The
launcher training a grid, and a member killed mid-grid then resumed: tests/test_sweep.py."""

import os
import subprocess
import sys

import pytest

from jaxcsdac.train import launch


def test_member_argv_sets_the_members_own_keys():
    argv = ["env=cartpole", "grid.seeds=2", "grid.processes=2", "run_dir=mine",
            "grid.devices=4"]
    assert launch.member_argv(argv, 1, "127.0.0.1:5", "/abs/run", 1) == [
        "env=cartpole", "grid.seeds=2", "grid.processes=2", "run_dir=/abs/run",
        "grid.process_id=1", "grid.coordinator=127.0.0.1:5", "grid.devices=1"]


def test_member_env_drops_the_host_device_count():
    env = launch.member_env({"XLA_FLAGS": "--a=1 --xla_force_host_platform_device_count=2 --b",
                             "PATH": "/bin"})
    assert env == {"XLA_FLAGS": "--a=1 --b", "PATH": "/bin"}


def test_describe():
    assert launch._describe(-9) == "was killed by SIGKILL"
    assert launch._describe(1) == "exited with code 1"


def test_free_port_is_free():
    import socket

    socket.create_server(("127.0.0.1", launch.free_port())).close()


@pytest.mark.timeout(300)
def test_a_member_error_is_one_line_from_the_launcher(tmp_path):
    """A folder that already holds a grid: both members refuse it (process 0 checks, the
    other hears it), and the launcher returns their one line once."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "grid.yaml").write_text("seeds: 2\n")
    out = subprocess.run([sys.executable, "-m", "jaxcsdac.train", "env=cartpole",
                          "total_env_steps=8192", f"run_dir={run}", "grid.seeds=2",
                          "grid.processes=2"], capture_output=True, text=True, timeout=250,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    errors = [line for line in out.stderr.splitlines() if line.startswith("error")]
    assert out.returncode == 2, out.stderr
    assert len(errors) == 1 and "already holds a grid; pass resume=true" in errors[0], errors
    assert "Traceback" not in out.stderr


def test_core_sets_share_the_cores_out():
    assert launch.core_sets(2, [0, 1]) == [{0}, {1}]
    assert launch.core_sets(2, [0, 1, 2, 5]) == [{0, 2}, {1, 5}]
    assert launch.core_sets(3, [0, 1]) == [None, None, None]  # fewer cores: all shared
