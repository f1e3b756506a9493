"""The grid across processes (``jaxcsdac.train.processes``): the rendezvous that names a
missing process, the shared helpers in their one-process form, a cluster launcher's
environment, and two real processes that disagree on the config or miss a member (one line
each, before anything compiles). Two processes training a grid, the same points as one, a
kill and a resume: tests/test_sweep.py (slow)."""

import os
import socket
import subprocess
import sys
import threading

import jax
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from support import TINY

from jaxcsdac.config import ConfigError
from jaxcsdac.train import processes
from jaxcsdac.train.launch import free_port, member_env
from jaxcsdac.train.processes import Membership


def rendezvous_all(n: int, ids: list[int], timeout: float) -> dict:
    """Each id's ``rendezvous`` in a thread of its own: {id: None or its error line}."""
    address = f"127.0.0.1:{free_port()}"
    out = {}

    def one(i):
        try:
            processes.rendezvous(Membership(address, n, i), timeout)
            out[i] = None
        except ConfigError as e:
            out[i] = str(e)

    threads = [threading.Thread(target=one, args=(i,)) for i in ids]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout + 60)
    return out


def test_rendezvous_returns_once_every_process_is_there():
    assert rendezvous_all(3, [2, 0, 1], 30) == {0: None, 1: None, 2: None}


def test_a_missing_process_is_named_on_every_one_present():
    out = rendezvous_all(3, [0, 2], 1.5)
    assert "2 of 3 processes joined" in out[0] and out[0].endswith("missing: process 1")
    assert out[2] == out[0]


def test_no_process_0_is_one_line():
    out = rendezvous_all(2, [1], 1)
    assert out[1].startswith("grid.coordinator: process 0 did not answer at 127.0.0.1:")


def test_two_processes_with_one_id_are_refused():
    out = rendezvous_all(3, [0, 1, 1], 20)
    assert "two processes claim grid.process_id=1" in out[0]
    assert [v for v in out.values() if v is None] == []


def test_the_port_is_free_for_jax_after_the_rendezvous():
    address = f"127.0.0.1:{free_port()}"
    t = threading.Thread(target=processes.rendezvous, args=(Membership(address, 2, 1), 30))
    t.start()
    processes.rendezvous(Membership(address, 2, 0), 30)
    t.join()
    port = int(address.rsplit(":", 1)[1])
    socket.create_server(("", port)).close()  # what JAX's service does next


@pytest.mark.parametrize("text, ok", [("h:1", ("h", 1)), ("10.0.0.2:8476", ("10.0.0.2", 8476)),
                                      ("[::1]:9", ("::1", 9)), ("h", None), (":80", None),
                                      ("h:0", None), ("h:x", None), ("h:65536", None)])
def test_parse_address(text, ok):
    if ok is None:
        with pytest.raises(ConfigError, match="HOST:PORT"):
            processes.parse_address(text)
    else:
        assert processes.parse_address(text) == ok


def test_first_difference_names_the_process_and_key():
    a = {"mu2": 100.0, "seed": 0}
    assert processes.first_difference([a, dict(a), dict(a)]) is None
    assert processes.first_difference([a, dict(a), {**a, "mu2": 10.0}]) == (2, "mu2")
    assert processes.first_difference([a, {"seed": 0}]) == (1, "mu2")


def test_helpers_in_one_process():
    assert processes.is_writer() and processes.allgather_json({"a": [1]}) == [{"a": [1]}]
    assert processes.on_writer(lambda: [1, 2]) == [1, 2]

    def bad():
        raise ConfigError("run_dir: taken")

    with pytest.raises(ConfigError, match="run_dir: taken"):
        processes.on_writer(bad)
    processes.check_same("config", {"a": 1})
    processes.barrier("nothing to wait for")
    sharding = NamedSharding(Mesh(np.array(jax.devices()[:1]), ("grid",)), PartitionSpec("grid"))
    x = processes.global_array(np.arange(4.0), sharding)
    assert x.sharding == sharding
    np.testing.assert_array_equal(processes.gather({"x": x})["x"], np.arange(4.0))
    assert processes.first_local(x)[3] == 3.0


def test_a_slurm_job_is_detected(monkeypatch):
    for k in list(os.environ):
        if k.startswith(("SLURM_", "OMPI_", "PMI_", "JAX_COORDINATOR")):
            monkeypatch.delenv(k)
    with pytest.raises(ConfigError, match="no cluster launcher's environment"):
        processes.cluster_membership("", -1, 5)
    monkeypatch.setenv("SLURM_JOB_ID", "4097")
    monkeypatch.setenv("SLURM_STEP_NODELIST", "node[003-004]")
    monkeypatch.setenv("SLURM_NTASKS", "4")
    monkeypatch.setenv("SLURM_PROCID", "2")
    monkeypatch.setenv("SLURM_LOCALID", "0")
    # JAX's port for job 4097: 4097 mod 4096 + 61440
    assert processes.cluster_membership("", -1, 5) == Membership("node003:61441", 4, 2)
    assert processes.cluster_membership("head:1234", -1, 5).coordinator == "head:1234"
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "head:99")
    assert processes.cluster_membership("", -1, 5).coordinator == "head:99"


def members(tmp_path, extra: list[list[str]], timeout_s: int = 60):
    """Starts one member per ``extra`` (its own keys) of a TINY grid; their (codes, stderr)."""
    address = f"127.0.0.1:{free_port()}"
    base = [f"{k}={v}" for k, v in TINY.items() if k != "hidden"] + [
        "hidden=[16,16]", f"run_dir={tmp_path / 'run'}", "grid.seeds=2", "grid.devices=1",
        f"grid.processes={len(extra)}", f"grid.coordinator={address}",
        f"grid.join_timeout_s={timeout_s}"]
    procs = [subprocess.Popen([sys.executable, "-m", "jaxcsdac.train", *base,
                               f"grid.process_id={i}", *keys], env=member_env(dict(os.environ)),
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for i, keys in enumerate(extra)]
    out = [p.communicate(timeout=timeout_s + 120) for p in procs]
    return [p.returncode for p in procs], [err for _, err in out]


def error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("error")]


@pytest.mark.timeout(300)
def test_processes_that_disagree_on_the_config_stop_with_one_line(tmp_path):
    codes, errs = members(tmp_path, [[], ["mu2=10.0"]])
    assert codes == [2, 2], errs
    for err in errs:
        assert error_lines(err) == ["error: grid.processes: process 1's config differs from "
                                    "process 0's at mu2 (10.0 there, 100.0 on process 0)"], err
        assert "Traceback" not in err
    assert not (tmp_path / "run").exists()  # checked before process 0 writes anything


@pytest.mark.timeout(300)
def test_a_missing_process_stops_the_others_with_one_line(tmp_path):
    address = f"127.0.0.1:{free_port()}"
    out = subprocess.run([sys.executable, "-m", "jaxcsdac.train", "env=cartpole",
                          f"run_dir={tmp_path / 'run'}", "grid.seeds=2", "grid.processes=3",
                          "grid.process_id=0", f"grid.coordinator={address}",
                          "grid.join_timeout_s=2"], env=member_env(dict(os.environ)),
                         capture_output=True, text=True, timeout=200)
    assert out.returncode == 2, out.stderr
    assert error_lines(out.stderr) == [
        f"error: grid.processes: 1 of 3 processes joined {address} within 2 s; missing: "
        "process 1, 2"], out.stderr
