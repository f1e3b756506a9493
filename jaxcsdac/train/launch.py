"""``grid.processes=N`` on one machine: the grid command started N times on localhost, as
the members 0..N-1 of one group (``jaxcsdac.train.processes``), so that the multi-process
path runs, and is tested, without a cluster.

Process 0's output is the command's; the others' stderr is kept, and shown only if one of
them fails. Each member runs on its own share of the cores (``core_sets``). When any member
fails or is killed, the rest are stopped at once, and the command says so in one line; the
run folder keeps every finished batch and checkpoint for ``resume=true``.
"""

from __future__ import annotations

import collections
import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence

# the member's own keys, set here for each process
MEMBER_KEYS = ("run_dir", "grid.process_id", "grid.coordinator", "grid.devices")
STOP_GRACE_S = 10.0


def free_port() -> int:
    """A TCP port free on localhost now (the coordinator's)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def member_argv(argv: Sequence[str], process_id: int, coordinator: str, run_dir: str,
                devices: int) -> list[str]:
    """The command line of member ``process_id``: the launcher's own, with the member's
    keys set (any the user gave are replaced)."""
    kept = [a for a in argv if a.split("=", 1)[0] not in MEMBER_KEYS]
    return [*kept, f"run_dir={run_dir}", f"grid.process_id={process_id}",
            f"grid.coordinator={coordinator}", f"grid.devices={devices}"]


def core_sets(num_processes: int, cores: Sequence[int]) -> list[set[int] | None]:
    """The cores each member may run on: disjoint shares of this process's ``cores`` (core
    j to member j mod N) when there are at least as many as members, else None (all shared).
    On this 2-core CPU pinned members trained 1.01x and 1.27x as fast as members sharing
    both cores, in two runs of benchmarks/grid_processes.py; pinned, N members do not run N
    thread pools sized to every core."""
    cores = sorted(cores)
    if len(cores) < num_processes:
        return [None] * num_processes
    return [{c for j, c in enumerate(cores) if j % num_processes == i}
            for i in range(num_processes)]


def member_env(environ: dict[str, str]) -> dict[str, str]:
    """The members' environment: XLA_FLAGS without a host device count (``grid.devices``
    sets each member's)."""
    flags = " ".join(f for f in environ.get("XLA_FLAGS", "").split()
                     if "host_platform_device_count" not in f)
    return {**environ, "XLA_FLAGS": flags}


def _keep_tail(stream, tail: collections.deque) -> None:
    for line in iter(stream.readline, ""):
        tail.append(line.rstrip("\n"))
    stream.close()


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + STOP_GRACE_S
    for p in procs:
        try:
            p.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _describe(code: int) -> str:
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


def launch_local(argv: Sequence[str], num_processes: int, run_dir: str, devices: int) -> int:
    """Runs the grid command ``argv`` as ``num_processes`` members on localhost, each with
    ``devices`` host devices; returns the command's exit code (0 when every member
    finished, else the first failing member's: 2 for a configuration error, 1 otherwise)."""
    coordinator = f"127.0.0.1:{free_port()}"
    env = member_env(dict(os.environ))
    procs: list[subprocess.Popen] = []
    tails: list[collections.deque] = []
    previous = signal.signal(signal.SIGTERM, _terminated)
    try:
        shares = core_sets(num_processes, os.sched_getaffinity(0))
        for i in range(num_processes):
            cmd = [sys.executable, "-m", "jaxcsdac.train",
                   *member_argv(argv, i, coordinator, run_dir, devices)]
            quiet = i > 0  # one table and one progress bar: process 0's
            pin = None if shares[i] is None else (lambda m=shares[i]: os.sched_setaffinity(0, m))
            procs.append(subprocess.Popen(cmd, env=env, text=True, preexec_fn=pin,
                                          stdout=subprocess.DEVNULL if quiet else None,
                                          stderr=subprocess.PIPE if quiet else None))
            tails.append(collections.deque(maxlen=40))
        readers = [threading.Thread(target=_keep_tail, args=(p.stderr, tail), daemon=True)
                   for p, tail in zip(procs[1:], tails[1:], strict=True)]
        for r in readers:  # after every fork
            r.start()
        while True:
            codes = [p.poll() for p in procs]
            failed = [i for i, c in enumerate(codes) if c not in (None, 0)]
            if failed:  # one killed by a signal first: its peers fail after it
                first = min(failed, key=lambda i: (codes[i] >= 0, i))
                if codes[first] == 2:  # a configuration error: process 0 says it too
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        procs[0].wait(STOP_GRACE_S)
                    if procs[0].returncode == 2:
                        first = 0
                _stop(procs)
                if first > 0:  # its stderr read to the end
                    readers[first - 1].join(STOP_GRACE_S)
                return _report(procs, tails, first, run_dir)
            if all(c == 0 for c in codes):
                return 0
            time.sleep(0.2)
    finally:
        _stop(procs)
        signal.signal(signal.SIGTERM, previous)


def _terminated(signum, frame):
    raise SystemExit(128 + signum)  # the finally above stops the members


def _report(procs: list[subprocess.Popen], tails: list[collections.deque], first: int,
            run_dir: str) -> int:
    """The launcher's line for the first failing member (the others stopped)."""
    code = procs[first].returncode
    own = [line for line in tails[first] if line.startswith("error: ")]
    if code == 2:  # every member says the same line: process 0's is on stderr already
        if first > 0 and own:
            print(own[-1], file=sys.stderr)
        return 2
    why = f": {own[-1][len('error: '):]}" if own else ""
    print(f"error: grid process {first} of {len(procs)} {_describe(code)}{why}; the others "
          f"were stopped; resume with resume=true run_dir={run_dir}", file=sys.stderr)
    return 1


__all__ = ["core_sets", "free_port", "launch_local", "member_argv", "member_env"]
