"""What a run leaves on disk: metrics.jsonl (one JSON object per iteration) and
TensorBoard events. On resume the JSONL is cut back to the restored iteration, so that
a resumed run's file equals an uninterrupted run's."""

from __future__ import annotations

import json
import math
import os
import platform

import numpy as np
from tensorboardX import SummaryWriter

from jaxcsdac.train.run_folder import RunFolder


def host_cpu() -> str:
    """The CPU's model name (/proc/cpuinfo), else what ``platform`` knows: XLA's CPU code
    depends on the instruction set, so a run's numbers belong to its CPU (docs/design.md)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def to_python(value):
    """A JSON-safe scalar (NaN and inf become null)."""
    v = np.asarray(value).item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def metrics_rows(stacked: dict) -> list[dict]:
    """Stacked per-iteration metrics (arrays of shape (T,)) -> T JSON-safe rows."""
    arrays = {k: np.asarray(v) for k, v in stacked.items()}
    n = len(next(iter(arrays.values())))
    return [{k: to_python(a[i]) for k, a in arrays.items()} for i in range(n)]


class MetricsLog:
    def __init__(self, run_dir: str, tensorboard: bool = True):
        folder = RunFolder(run_dir)
        self.path = folder.metrics
        self.writer = SummaryWriter(folder.tensorboard) if tensorboard else None

    def truncate(self, last_iteration: int) -> None:
        """Keeps the rows with iteration <= last_iteration (after a restore)."""
        if not os.path.exists(self.path):
            return
        keep = []
        with open(self.path) as f:
            for line in f:
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    break  # a line cut by a kill: everything after it is gone too
                if row.get("iteration", 0) <= last_iteration:
                    keep.append(line if line.endswith("\n") else line + "\n")
        with open(self.path + ".tmp", "w") as f:
            f.writelines(keep)
        os.replace(self.path + ".tmp", self.path)

    def write(self, rows: list[dict], extra: dict | None = None) -> None:
        with open(self.path, "a") as f:
            for row in rows:
                row = {**row, **(extra or {})}
                f.write(json.dumps(row) + "\n")
                if self.writer is not None:
                    step = int(row["env_steps"])
                    for k, v in row.items():
                        if isinstance(v, (int, float)) and k not in ("iteration", "env_steps"):
                            self.writer.add_scalar(k, v, step)
            f.flush()
            os.fsync(f.fileno())
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def read_metrics(run_dir: str) -> list[dict]:
    with open(RunFolder(run_dir).metrics) as f:
        return [json.loads(line) for line in f if line.strip()]
