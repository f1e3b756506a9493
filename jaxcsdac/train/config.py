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
    Spec,
    check_fields,
    field_names,
    param,
    register_specs,
    split_overrides,
)
from jaxcsdac.envs import ENV_NAMES, env_configs, plant_config_class
from jaxcsdac.envs.icps import ICPSConfig, Weights
from jaxcsdac.envs.ofdma import NetworkConfig

_BATCH = "num_envs * unroll_length"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Every field's allowed values sit beside its default (``param``): ``check_fields``
    enforces them and the table of keys in docs/config.md shows them."""

    env: str = param("cartpole", choices=ENV_NAMES)
    seed: int = param(0, ge=0)
    total_env_steps: int = param(1_000_000, ge=1, relation=(">=", _BATCH))
    num_envs: int = param(64, ge=1)
    unroll_length: int = param(64, ge=1)
    update_epochs: int = param(4, ge=1)
    num_minibatches: int = param(4, ge=1, relation=("divides", _BATCH))
    learning_rate: float = param(3e-4, gt=0.0)
    anneal_lr: bool = True  # linear decay to 0 over the run (PPO's usual schedule)
    max_grad_norm: float = param(0.5, gt=0.0)
    gamma: float = param(0.99, ge=0.0, le=1.0)
    # the first module's discount: its actions barely move its future
    gamma_first: float = param(0.5, ge=0.0, le=1.0)
    gae_lambda: float = param(0.95, ge=0.0, le=1.0)
    # "gae": lambda-returns; "td": R + gamma V(s'), the paper's
    value_target: str = param("gae", choices=("gae", "td"))
    normalize_obs: bool = True
    reward_scale_base: float = param(0.05, gt=0.0)  # keeps V^0 near O(1): Adam moves it ~lr/step
    reward_scale_first: float = param(0.1, gt=0.0)
    # mu1..mu3: the reward weights, passed to train() as traced hparams (vmappable)
    mu1: float = param(0.2, ge=0.0)
    mu2: float = param(100.0, ge=0.0)
    mu3: float = param(1.0, ge=0.0)
    # a curriculum on mu1: the base module's training reward prices an update at 0 until
    # mu1_ramp_start of the run, then linearly more, to mu1 at mu1_ramp_end (both 0: mu1
    # throughout). With the trigger's warm start, a price on its forced sends teaches an
    # untrained plant to end its episodes (measured on Ant at mu1 = 1: episodes of 18 steps)
    mu1_ramp_start: float = param(0.0, ge=0.0, lt=1.0)
    mu1_ramp_end: float = param(0.0, ge=0.0, le=1.0, relation=(">=", "mu1_ramp_start"))
    # run management (not part of the jitted program)
    run_dir: str | None = None
    resume: bool = False
    log_every: int = param(10, ge=1)  # iterations per jitted chunk
    checkpoint_every: int = param(1, ge=1)  # chunks between checkpoints
    keep_checkpoints: int = param(3, ge=1)
    eval_episodes: int = param(50, ge=1)
    progress: bool = True
    agent: AgentConfig = AgentConfig()
    env_config: tuple[tuple[str, Any], ...] = ()  # flat make_env overrides

    def __post_init__(self):
        check_fields(self)  # types, the ranges above, then the relations between fields
        validate_agent(self.agent)
        env_configs(self.env, **self.env_kwargs)

    @property
    def weights(self) -> Weights:
        """mu1..mu3 as the env's traced ``Weights`` (the trainer owns them; the env has none)."""
        return Weights.create(self.mu1, self.mu2, self.mu3)

    @property
    def steps_per_iteration(self) -> int:
        return self.num_envs * self.unroll_length

    @property
    def num_iterations(self) -> int:
        return self.total_env_steps // self.steps_per_iteration

    @property
    def chunk_length(self) -> int:
        """Iterations per compiled chunk (``log_every``, at most the run): every chunk of a
        run, a shorter last one included, is one call of this program."""
        return min(self.log_every, self.num_iterations)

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
        other_envs = {k: f"a key of env={e}, not of env={env}"
                      for e in ENV_NAMES if e != env for k in field_names(plant_config_class(e))}
        groups = split_overrides(
            values,
            {"train": train_keys, "agent": AgentConfig, "icps": ICPSConfig,
             "network": NetworkConfig, "plant": plant_config_class(env)},
            "config", elsewhere=other_envs,
        )
        agent_kw = groups["agent"]
        for name in ("hidden", "power_hidden"):
            if name in agent_kw:
                hidden = agent_kw[name]
                if not isinstance(hidden, (list, tuple)) or not hidden:
                    raise ConfigError(f"{name}: expected a list of layer widths, got "
                                      f"{hidden!r}")
                agent_kw[name] = tuple(hidden)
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


# AgentConfig (jaxcsdac/agents/csdac.py) carries no specs of its own: they live here.
register_specs(AgentConfig, {
    "hidden": Spec(ge=1),
    "clip_eps": Spec(gt=0.0),
    "entropy_coef": Spec(ge=0.0),
    "trigger_entropy_coef": Spec(ge=0.0),
    "value_loss": Spec(choices=("abs", "squared")),
    "alpha3": Spec(ge=0.0),
    "rho": Spec(ge=0.0),
    "lyapunov_form": Spec(choices=("contraction", "paper")),
    "power_policy": Spec(choices=("subcarrier", "joint")),
    "power_advantage": Spec(choices=("subcarrier", "shared")),
    "power_db_cost": Spec(ge=0.0),
    "power_hidden": Spec(ge=1),
    "power_std_lr_scale": Spec(gt=0.0),
    "power_std_floor": Spec(ge=0.0, lt=1.0),
    "lyapunov_gradient": Spec(choices=("advantage", "reparam")),
    "lyapunov_horizon": Spec(ge=1),
    "lyapunov_target": Spec(choices=("cost", "discounted")),
    "lyapunov_discount": Spec(ge=0.0, le=1.0),
    "terminal_cost": Spec(choices=("repeat", "zero")),
    "lambda_init": Spec(gt=0.0, relation=("<=", "lambda_max")),
    "lambda_lr": Spec(gt=0.0),
    "lambda_ki": Spec(ge=0.0),
    "lambda_kp": Spec(ge=0.0),
    "lambda_ema": Spec(gt=0.0, le=1.0),
    "lambda_min_samples": Spec(ge=1),
    "lambda_delay": Spec(ge=0.0, lt=1.0),
    "lambda_max": Spec(gt=0.0),
    "lambda_signal": Spec(choices=("contraction", "violation_rate")),
    "violation_budget": Spec(gt=0.0, lt=1.0),
    "power_init": Spec(gt=0.0, lt=1.0),
    "send_floor": Spec(ge=0.0, lt=1.0),
    "send_floor_start": Spec(ge=0.0, lt=1.0),
    "send_floor_decay": Spec(ge=0.0, le=1.0),
    "hold_floor": Spec(ge=0.0, lt=1.0),
    "held_input": Spec(choices=("sample", "mean")),
})


def validate_agent(cfg: AgentConfig) -> None:
    check_fields(cfg)
    if cfg.send_floor_start > 0.0 and cfg.send_floor_decay == 0.0:
        raise ConfigError(f"send_floor_decay: 0 leaves send_floor_start = {cfg.send_floor_start} "
                          "unused; set the fraction of the run over which the floor falls "
                          "to send_floor (0 < send_floor_decay <= 1)")
    if cfg.hold_floor > 0.0:
        top = max(cfg.send_floor, cfg.send_floor_start)
        if top + cfg.hold_floor >= 1.0:
            raise ConfigError(f"hold_floor: {cfg.hold_floor} with a send floor of {top} leaves "
                              "pi_H0 no share of the draw; the two floors must sum to less "
                              "than 1 (lower send_floor_start or hold_floor)")
    if cfg.power_inversion and cfg.power_policy != "subcarrier":
        raise ConfigError(f"power_inversion: needs power_policy=subcarrier (the per-sub-carrier "
                          f"pi_L1 reads each sub-carrier's gain), got power_policy="
                          f"{cfg.power_policy}")
    if cfg.lambda_signal != "contraction" and cfg.lyapunov_form != "contraction":
        raise ConfigError(f"lambda_signal: {cfg.lambda_signal!r} needs lyapunov_form="
                          f"contraction (the paper form steps lambda on Delta), got "
                          f"lyapunov_form={cfg.lyapunov_form}")
    if cfg.terminal_cost == "repeat" and cfg.lyapunov_discount >= 1.0:
        raise ConfigError("terminal_cost: 'repeat' needs lyapunov_discount < 1 (the terminal "
                          f"cost repeated forever sums to C / (1 - gamma)), got "
                          f"{cfg.lyapunov_discount}; set terminal_cost=zero or a discount < 1")
