"""The run folder: every file a run or a grid writes, named in one place.

A single run holds ``config.yaml``, ``metrics.jsonl``, ``tensorboard/``, ``checkpoints/``,
``eval.json``, ``timing.json`` and ``figures/``. A grid adds ``grid.yaml``,
``grid_points.jsonl`` (one evaluated row per point, appended as batches finish),
``grid.csv``, ``pareto.csv`` and ``batches/NNNN/`` (each batch a run folder of its own for
metrics and checkpoints).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
from typing import Any

import yaml

from jaxcsdac.config import ConfigError
from jaxcsdac.train.config import TrainConfig

# Keys that steer a run but do not change its numbers (free to differ on resume).
RUN_KEYS = ("run_dir", "resume", "progress", "eval_episodes", "checkpoint_every",
            "keep_checkpoints")
# Keys older run folders may hold, with the value that means "off": dropped on reading.
RETIRED_KEYS = {"inject_nan_at": -1}


def _without_retired(flat: dict, where: str) -> dict:
    for k, off in RETIRED_KEYS.items():
        if k in flat and flat[k] != off:
            raise ConfigError(f"{where}: key {k!r} is no longer supported (set to "
                              f"{flat[k]!r} there)")
    return {k: v for k, v in flat.items() if k not in RETIRED_KEYS}


@dataclasses.dataclass(frozen=True)
class RunFolder:
    path: str

    # --- the file names ---
    def _at(self, name: str) -> str:
        return os.path.join(self.path, name)

    @property
    def config(self) -> str:
        return self._at("config.yaml")

    @property
    def metrics(self) -> str:
        return self._at("metrics.jsonl")

    @property
    def tensorboard(self) -> str:
        return self._at("tensorboard")

    @property
    def checkpoints(self) -> str:
        return self._at("checkpoints")

    @property
    def eval(self) -> str:
        return self._at("eval.json")

    @property
    def timing(self) -> str:
        return self._at("timing.json")

    @property
    def grid_config(self) -> str:
        return self._at("grid.yaml")

    @property
    def grid_points(self) -> str:
        return self._at("grid_points.jsonl")

    @property
    def grid_csv(self) -> str:
        return self._at("grid.csv")

    @property
    def pareto_csv(self) -> str:
        return self._at("pareto.csv")

    def figures(self) -> str:
        """The figures/ folder, created."""
        os.makedirs(self._at("figures"), exist_ok=True)
        return self._at("figures")

    def figure(self, name: str, create: bool = True) -> str:
        """figures/NAME, the folder created unless ``create`` is false (to read)."""
        return os.path.join(self.figures() if create else self._at("figures"), name)

    def batch(self, index: int) -> RunFolder:
        """The folder of grid batch ``index`` (its metrics and checkpoints)."""
        return RunFolder(os.path.join(self.path, "batches", f"{index:04d}"))

    # --- reading and writing ---
    def has_checkpoints(self) -> bool:
        return os.path.isdir(self.checkpoints) and any(
            n.isdigit() for n in os.listdir(self.checkpoints))

    def write_json(self, path: str, obj: Any) -> None:
        """Writes ``obj`` to ``path`` (one of this folder's names) atomically."""
        with open(path + ".tmp", "w") as f:
            json.dump(obj, f, indent=1)
        os.replace(path + ".tmp", path)

    def read_json(self, path: str) -> Any:
        with open(path) as f:
            return json.load(f)

    def write_yaml(self, path: str, obj: Any) -> None:
        with open(path + ".tmp", "w") as f:
            yaml.safe_dump(obj, f, sort_keys=True)
        os.replace(path + ".tmp", path)

    def read_yaml(self, path: str) -> Any:
        with open(path) as f:
            return yaml.safe_load(f)

    def read_point_rows(self) -> list[dict]:
        """The evaluated grid points so far (a line cut by a kill ends the list: that batch
        is trained again)."""
        if not os.path.exists(self.grid_points):
            return []
        out = []
        with open(self.grid_points) as f:
            for line in f:
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    break
        return out

    def append_point_rows(self, rows: list[dict]) -> None:
        with open(self.grid_points, "a") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
            f.flush()
            os.fsync(f.fileno())

    # --- the config a run was trained with ---
    def prepare(self, cfg: TrainConfig) -> None:
        """Checks, before anything compiles, that the folder is writable, and that it holds
        the run being resumed (``resume=true``) or no run at all."""
        try:
            os.makedirs(self.path, exist_ok=True)
            probe = self._at(".write-test")
            with open(probe, "w") as f:
                f.write("ok")
            os.remove(probe)
        except OSError as e:
            raise ConfigError(f"run_dir: cannot write to {self.path!r} ({e.strerror})") from None
        if cfg.resume:
            if not os.path.exists(self.config):
                raise ConfigError(f"resume: {self.path!r} holds no config.yaml to resume from")
            before = _without_retired(self.read_yaml(self.config), self.config)
            now = cfg.to_flat()
            diff = sorted(k for k in set(before) | set(now)
                          if k not in RUN_KEYS and before.get(k) != now.get(k))
            if diff:
                k = diff[0]
                raise ConfigError(f"resume: {k} differs from the run being resumed "
                                  f"({before.get(k)!r} there, {now.get(k)!r} now)")
        elif self.has_checkpoints():
            raise ConfigError(f"run_dir: {self.path!r} already holds a run; pass resume=true "
                              "to continue it or choose another run_dir")

    def save_config(self, cfg: TrainConfig) -> None:
        self.write_yaml(self.config, {**cfg.to_flat(), "run_dir": self.path})

    def load_config(self) -> TrainConfig:
        """The validated TrainConfig this folder's run was trained with."""
        if not os.path.exists(self.config):
            raise ConfigError(f"run_dir: {self.path!r} holds no config.yaml (not a run folder)")
        try:
            flat = self.read_yaml(self.config)
        except yaml.YAMLError as e:
            raise ConfigError(f"run_dir: {self.config} is not valid YAML "
                              f"({e.__class__.__name__})") from None
        if not isinstance(flat, dict):
            raise ConfigError(f"run_dir: {self.config} does not hold a config mapping")
        flat = _without_retired(flat, self.config)
        return TrainConfig.from_flat({k: v for k, v in flat.items() if k != "resume"})


def default_run_dir(cfg: TrainConfig) -> str:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return os.path.join("runs", f"{cfg.env}-{stamp}")


def prepare_run_folder(cfg: TrainConfig) -> RunFolder:
    """The folder ``cfg.run_dir`` names (or a new, dated one), checked by ``prepare``."""
    folder = RunFolder(cfg.run_dir or default_run_dir(cfg))
    folder.prepare(cfg)
    return folder
