"""A grid over several processes (and hosts) with JAX's own multi-process runtime.

Every process of a group runs the same program: ``jax.distributed.initialize`` joins them
(on CPU with gloo collectives), the grid's 1-D mesh spans every process's devices, and each
process trains the points whose slots its devices hold. Nothing is communicated inside a
training program (the grid axis is ``vmap``-ed); the processes meet only to gather a chunk's
metrics and a batch's test results, at checkpoints (orbax writes each process's shards of the
stacked state into the shared run folder) and in the checks below. Process 0 alone writes
every other file of the run folder.

Before JAX's runtime starts, ``rendezvous`` checks over plain TCP, on the coordinator's
port, that every process is there: JAX's own client aborts the process with a stack trace
when one is missing, and a missing process should be one line naming it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import socket
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax._src.clusters import ClusterEnv  # the cluster detection jax.distributed uses itself
from jax.experimental import multihost_utils

from jaxcsdac.config import ConfigError, RunError

WRITER = 0  # the process that writes the run folder


@dataclasses.dataclass(frozen=True)
class Membership:
    """Where this process sits in its group: the coordinator's ``host:port``, the number of
    processes and this one's id (0 .. num_processes - 1)."""

    coordinator: str
    num_processes: int
    process_id: int

    @property
    def host_port(self) -> tuple[str, int]:
        return parse_address(self.coordinator)


def parse_address(address: str) -> tuple[str, int]:
    """'host:port' -> (host, port); a readable error otherwise."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"grid.coordinator: expected HOST:PORT with a port in 1..65535, got "
                          f"{address!r}")
    return host.strip("[]"), int(port)


def cluster_membership(coordinator: str, process_id: int, timeout_s: int) -> Membership:
    """The group a cluster launcher started this process in (SLURM, Open MPI, ...), as
    ``jax.distributed.initialize`` detects it when called without arguments (and its
    ``JAX_COORDINATOR_ADDRESS`` and ``JAX_COORDINATOR_PORT``); an explicit ``coordinator``
    or ``process_id`` (>= 0) wins over the detected one."""
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS", "")
    if coordinator:
        parse_address(coordinator)
    address, count, pid, _ = ClusterEnv.auto_detect_unset_distributed_params(
        coordinator or None, None, process_id if process_id >= 0 else None, None, None,
        timeout_s)
    if address is None or count is None or pid is None:
        raise ConfigError("grid.processes=0: no cluster launcher's environment found "
                          "(SLURM, Open MPI, ...); give grid.processes=N, "
                          "grid.process_id=I and grid.coordinator=HOST:PORT instead")
    if not 0 <= pid < count:
        raise ConfigError(f"grid.process_id: {pid} is not in 0..{count - 1}")
    return Membership(address, int(count), int(pid))


# --- before JAX starts: is everyone there? ---
def _send(conn: socket.socket, obj: Any) -> None:
    conn.sendall((json.dumps(obj) + "\n").encode())


def _receive(conn: socket.socket, deadline: float) -> Any:
    data = b""
    while not data.endswith(b"\n"):
        conn.settimeout(max(deadline - time.monotonic(), 0.01))
        chunk = conn.recv(4096)
        if not chunk:
            raise ConnectionError("closed")
        data += chunk
    return json.loads(data)


def rendezvous(group: Membership, timeout_s: float) -> None:
    """Returns once all ``group.num_processes`` processes have called it with the same
    coordinator; raises ``ConfigError`` naming the missing processes (or a duplicated id)
    after ``timeout_s``. Process 0 listens on the coordinator's port (which JAX's own
    service takes over right after), every other process connects to it."""
    host, port = group.host_port
    deadline = time.monotonic() + timeout_s
    if group.process_id != 0:
        return _join(group, host, port, deadline, timeout_s)
    server = socket.create_server(("", port))
    peers: dict[int, socket.socket] = {}
    error = None
    try:
        while len(peers) < group.num_processes - 1:
            left = deadline - time.monotonic()
            if left <= 0:
                missing = [i for i in range(1, group.num_processes) if i not in peers]
                error = (f"grid.processes: {len(peers) + 1} of {group.num_processes} "
                         f"processes joined {group.coordinator} within {timeout_s:g} s; "
                         f"missing: process {', '.join(map(str, missing))}")
                break
            server.settimeout(left)
            try:
                conn, _ = server.accept()
                hello = _receive(conn, min(deadline, time.monotonic() + 10))
            except (TimeoutError, ConnectionError, OSError, json.JSONDecodeError):
                continue
            if not isinstance(hello, dict):
                conn.close()
                continue
            pid = hello.get("process_id")
            if hello.get("num_processes") != group.num_processes:
                _send(conn, {"error": f"grid.processes: {hello.get('num_processes')} here, "
                                      f"{group.num_processes} on process 0"})
                conn.close()
                continue
            if pid in peers or pid == 0:
                error = f"grid.process_id: two processes claim grid.process_id={pid}"
                _send(conn, {"error": error})
                conn.close()
                break
            peers[pid] = conn
        for conn in peers.values():
            with contextlib.suppress(OSError):
                _send(conn, {"error": error} if error else {"ok": True})
        for conn in peers.values():  # the peer closes first (its socket waits out TIME_WAIT)
            with contextlib.suppress(OSError, ConnectionError, TimeoutError,
                                     json.JSONDecodeError):
                _receive(conn, time.monotonic() + 5)
            conn.close()
    finally:
        server.close()
    if error:
        raise ConfigError(error)


def _join(group: Membership, host: str, port: int, deadline: float, timeout_s: float):
    hello = {"process_id": group.process_id, "num_processes": group.num_processes}
    while True:
        try:
            conn = socket.create_connection((host, port), timeout=5)
            _send(conn, hello)
            # process 0 answers once everyone is there, at the latest at its own deadline
            reply = _receive(conn, time.monotonic() + timeout_s + 30)
            conn.close()
            break
        except (ConnectionError, OSError, json.JSONDecodeError):
            if time.monotonic() > deadline:
                raise ConfigError(f"grid.coordinator: process 0 did not answer at "
                                  f"{group.coordinator} within {timeout_s:g} s") from None
            time.sleep(0.2)
    if "error" in reply:
        raise ConfigError(reply["error"])


def join(group: Membership, timeout_s: int) -> None:
    """Starts JAX's multi-process runtime for ``group`` (must run before JAX's backend
    starts): the rendezvous above, gloo for CPU collectives, then
    ``jax.distributed.initialize``."""
    rendezvous(group, timeout_s)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(group.coordinator, group.num_processes, group.process_id,
                               initialization_timeout=int(timeout_s))


class GroupBrokeOff(RunError):
    """Another process of the group stopped (killed, or failed) while this one waited."""


def _lost_peer(e: BaseException) -> bool:
    """A collective that failed because a peer is gone: a runtime error of JAX's, or gloo's
    (raised as a plain ValueError)."""
    return isinstance(e, jax.errors.JaxRuntimeError) or (
        isinstance(e, ValueError) and not isinstance(e, ConfigError) and "Gloo" in str(e))


@contextlib.contextmanager
def group_errors():
    """A collective's failure inside a group (a peer gone) as one line, ``GroupBrokeOff``."""
    try:
        yield
    except (jax.errors.JaxRuntimeError, ValueError) as e:
        if jax.process_count() == 1 or not _lost_peer(e):
            raise
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise GroupBrokeOff(f"grid process {jax.process_index()}: the group broke off, "
                            f"another process stopped ({first})") from None


# --- inside a group: who writes, what is shared ---
def is_writer() -> bool:
    return jax.process_index() == WRITER


def allgather_json(obj: Any) -> list[Any]:
    """Every process's ``obj`` (JSON-able), in process order, on every process."""
    if jax.process_count() == 1:
        return [obj]
    data = np.frombuffer(json.dumps(obj, sort_keys=True).encode(), np.uint8)
    sizes = multihost_utils.process_allgather(np.array([data.size], np.int32))
    padded = np.zeros(int(sizes.max()), np.uint8)
    padded[: data.size] = data
    rows = multihost_utils.process_allgather(padded)
    return [json.loads(bytes(r[: int(n)]).decode()) for r, n in zip(rows, sizes.ravel(),
                                                                     strict=True)]


def on_writer(fn: Callable[[], Any]) -> Any:
    """Runs ``fn`` on process 0 alone and returns its (JSON-able) result on every process;
    a ``ConfigError`` there is raised on every process, with the same line."""
    result, error = None, None
    if is_writer():
        try:
            result = fn()
        except ConfigError as e:
            error = str(e)
    if jax.process_count() > 1:
        result, error = allgather_json([result, error])[WRITER]
    if error is not None:
        raise ConfigError(error)
    return result


def first_difference(every: list[dict]) -> tuple[int, str] | None:
    """(process, key) of the first mapping of ``every`` (one per process) that differs from
    process 0's, at its first differing key in sorted order; None if all agree."""
    for pid, other in enumerate(every):
        diff = sorted(k for k in set(every[WRITER]) | set(other)
                      if every[WRITER].get(k) != other.get(k))
        if diff:
            return pid, diff[0]
    return None


def check_same(name: str, flat: dict) -> None:
    """Raises on every process, with one line naming the first process and key that differ
    from process 0's, unless every process passes the same ``flat`` mapping."""
    every = allgather_json(flat)
    found = first_difference(every)
    if found is not None:
        pid, k = found
        raise ConfigError(f"grid.processes: process {pid}'s {name} differs from process "
                          f"0's at {k} ({every[pid].get(k)!r} there, "
                          f"{every[WRITER].get(k)!r} on process 0)")


def barrier(name: str) -> None:
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def gather(tree: Any) -> Any:
    """The whole of every (possibly multi-process) array of ``tree``, as numpy, on every
    process."""
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    return multihost_utils.process_allgather(tree, tiled=True)


def global_array(host: np.ndarray, sharding: jax.sharding.Sharding) -> jax.Array:
    """A (multi-process) array with ``sharding`` from the same whole ``host`` array given on
    every process: each process places only its own devices' slices."""
    host = np.asarray(host)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def first_local(x: jax.Array) -> np.ndarray:
    """This process's first shard of ``x`` (for a value every slot shares)."""
    return np.asarray(x.addressable_shards[0].data)


__all__ = ["GroupBrokeOff", "Membership", "allgather_json", "barrier", "check_same",
           "cluster_membership", "first_difference", "first_local", "gather", "global_array",
           "group_errors", "is_writer", "join", "on_writer", "parse_address", "rendezvous"]
