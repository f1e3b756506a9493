"""The trainer's configuration: one frozen dataclass, validated at the edge.

Flat ``key=value`` overrides are sorted into the trainer's own keys, the agent's loss
hyperparameters (``AgentConfig``) and the env's keys (``make_env``'s config classes); an
unknown key, a wrong type or an out-of-range value raises ``ConfigError`` naming the key.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from jaxcsdac.agents.csdac import AgentConfig
from jaxcsdac.config import (
    ConfigError,
    check_fields,
    check_positive_int,
    check_range,
    field_names,
    split_overrides,
)
from jaxcsdac.envs import ENV_NAMES, env_configs, plant_config_class
from jaxcsdac.envs.icps import ICPSConfig
from jaxcsdac.envs.ofdma import NetworkConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    env: str = "cartpole"
    seed: int = 0
    total_env_steps: int = 1_000_000
    num_envs: int = 64
    unroll_length: int = 64
    update_epochs: int = 4
    num_minibatches: int = 4
    learning_rate: float = 3e-4
    anneal_lr: bool = True  # linear decay to 0 over the run (PPO's usual schedule)
    max_grad_norm: float = 0.5
    gamma: float = 0.99
    gamma_first: float = 0.5  # the first module's discount: its actions barely move its future
    gae_lambda: float = 0.95
    value_target: str = "gae"  # "gae": lambda-returns; "td": R + gamma V(s'), the paper's
    normalize_obs: bool = True
    reward_scale_base: float = 0.05  # keeps V^0 near O(1): Adam moves it ~lr per step
    reward_scale_first: float = 0.1
    # mu1..mu3: the reward weights, passed to train() as traced hparams (vmappable)
    mu1: float = 0.2
    mu2: float = 100.0
    mu3: float = 1.0
    # run management (not part of the jitted program)
    run_dir: str | None = None
    resume: bool = False
    log_every: int = 10  # iterations per jitted chunk
    checkpoint_every: int = 1  # chunks between checkpoints
    keep_checkpoints: int = 3
    eval_episodes: int = 50
    progress: bool = True
    inject_nan_at: int = -1  # testing: a NaN enters the base reward at this iteration (-1: off)
    agent: AgentConfig = AgentConfig()
    env_config: tuple[tuple[str, Any], ...] = ()  # flat make_env overrides

    def __post_init__(self):
        check_fields(self)
        if self.env not in ENV_NAMES:
            raise ConfigError(f"env: unknown env {self.env!r}; choose one of "
                              f"{', '.join(ENV_NAMES)}")
        check_range("seed", self.seed, 0)
        check_range("inject_nan_at", self.inject_nan_at, -1)
        for name in ("total_env_steps", "num_envs", "unroll_length", "update_epochs",
                     "num_minibatches", "log_every", "checkpoint_every", "keep_checkpoints",
                     "eval_episodes"):
            check_positive_int(name, getattr(self, name))
        for name in ("learning_rate", "max_grad_norm"):
            check_range(name, getattr(self, name), 0.0, low_open=True)
        for name in ("gamma", "gamma_first", "gae_lambda"):
            check_range(name, getattr(self, name), 0.0, 1.0)
        for name in ("reward_scale_base", "reward_scale_first"):
            check_range(name, getattr(self, name), 0.0, low_open=True)
        for name in ("mu1", "mu2", "mu3"):
            check_range(name, getattr(self, name), 0.0)
        if self.value_target not in ("gae", "td"):
            raise ConfigError(f"value_target: must be 'gae' or 'td', got {self.value_target!r}")
        batch = self.num_envs * self.unroll_length
        if batch % self.num_minibatches:
            raise ConfigError(
                f"num_minibatches: {self.num_minibatches} does not divide the batch "
                f"num_envs * unroll_length = {batch}"
            )
        if self.total_env_steps < batch:
            raise ConfigError(
                f"total_env_steps: {self.total_env_steps} is less than one iteration "
                f"(num_envs * unroll_length = {batch})"
            )
        validate_agent(self.agent)
        env_configs(self.env, **self.env_kwargs)

    @property
    def steps_per_iteration(self) -> int:
        return self.num_envs * self.unroll_length

    @property
    def num_iterations(self) -> int:
        return self.total_env_steps // self.steps_per_iteration

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return dict(self.env_config)

    @classmethod
    def from_flat(cls, values: dict[str, Any]) -> TrainConfig:
        """Builds a config from flat keys (the CLI's), validating every one."""
        values = dict(values)
        env = values.get("env", cls.env)
        if not isinstance(env, str) or env not in ENV_NAMES:
            raise ConfigError(f"env: unknown env {env!r}; choose one of {', '.join(ENV_NAMES)}")
        train_keys = field_names(cls) - {"agent", "env_config"}
        groups = split_overrides(
            values,
            {"train": train_keys, "agent": AgentConfig, "icps": ICPSConfig,
             "network": NetworkConfig, "plant": plant_config_class(env)},
            "config",
        )
        agent_kw = groups["agent"]
        if "hidden" in agent_kw:
            hidden = agent_kw["hidden"]
            if not isinstance(hidden, (list, tuple)) or not hidden:
                raise ConfigError(f"hidden: expected a list of layer widths, got {hidden!r}")
            agent_kw["hidden"] = tuple(hidden)
        env_kw = {**groups["icps"], **groups["network"], **groups["plant"]}
        try:
            agent = AgentConfig(**agent_kw)
            return cls(**groups["train"], agent=agent, env_config=tuple(sorted(env_kw.items())))
        except TypeError as e:
            raise ConfigError(str(e)) from None

    def to_flat(self) -> dict[str, Any]:
        """The inverse of ``from_flat`` (JSON-friendly)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if f.name not in ("agent", "env_config")}
        out.update({k: (list(v) if isinstance(v, tuple) else v)
                    for k, v in dataclasses.asdict(self.agent).items()})
        out.update(self.env_kwargs)
        return out


def validate_agent(cfg: AgentConfig) -> None:
    check_fields(cfg)
    for width in cfg.hidden:
        check_positive_int("hidden", width)
    for name in ("clip_eps", "lambda_lr", "lambda_max", "lambda_init"):
        check_range(name, getattr(cfg, name), 0.0, low_open=True)
    for name in ("entropy_coef", "alpha3", "rho"):
        check_range(name, getattr(cfg, name), 0.0)
    check_range("lyapunov_discount", cfg.lyapunov_discount, 0.0, 1.0)
    check_range("power_init", cfg.power_init, 0.0, 1.0, low_open=True, high_open=True)
    if cfg.lambda_init > cfg.lambda_max:
        raise ConfigError(f"lambda_init: must be <= lambda_max ({cfg.lambda_max}), "
                          f"got {cfg.lambda_init}")
    if cfg.value_loss not in ("abs", "squared"):
        raise ConfigError(f"value_loss: must be 'abs' or 'squared', got {cfg.value_loss!r}")
    if cfg.lyapunov_target not in ("cost", "discounted"):
        raise ConfigError(f"lyapunov_target: must be 'cost' or 'discounted', "
                          f"got {cfg.lyapunov_target!r}")
