"""Environments: plants, the OFDMA downlink and the fused ICPS env.

``make_env(name, **config)`` is the one entry: ``name`` is ``"cartpole"`` or ``"ant"``, and
``config`` holds flat keys of ``ICPSConfig``, ``NetworkConfig`` and the plant's config.
"""

from __future__ import annotations

from typing import Any

from jaxcsdac.config import ConfigError, split_overrides
from jaxcsdac.envs.ant_config import AntConfig
from jaxcsdac.envs.cartpole import CartPole, CartPoleConfig
from jaxcsdac.envs.icps import (
    ICPSAction,
    ICPSConfig,
    ICPSEnv,
    ICPSObs,
    ICPSState,
    StepInfo,
    Weights,
)
from jaxcsdac.envs.ofdma import NetworkConfig, fbl_rate, shannon_rate

ENV_NAMES = ("cartpole", "ant")


def plant_config_class(name: str) -> type:
    if name == "cartpole":
        return CartPoleConfig
    if name == "ant":
        return AntConfig
    raise ConfigError(f"env: unknown env {name!r}; choose one of {', '.join(ENV_NAMES)}")


def env_configs(name: str, **config: Any) -> tuple[ICPSConfig, NetworkConfig, Any]:
    """Validates flat env overrides into (ICPSConfig, NetworkConfig, plant config)."""
    plant_cls = plant_config_class(name)
    groups = split_overrides(
        config, {"icps": ICPSConfig, "network": NetworkConfig, "plant": plant_cls}, "env config"
    )
    try:
        return (ICPSConfig(**groups["icps"]), NetworkConfig(**groups["network"]),
                plant_cls(**groups["plant"]))
    except TypeError as e:  # a dataclass rejecting its arguments
        raise ConfigError(str(e)) from None


def make_env(name: str, **config: Any) -> ICPSEnv:
    """Builds the ICPS env ``name`` with flat config overrides; validates before tracing."""
    icps_cfg, net_cfg, plant_cfg = env_configs(name, **config)
    if name == "cartpole":
        plant = CartPole(cfg=plant_cfg)
    else:
        # lazy: MuJoCo and MJX (slow to import) stay off the cart-pole path
        from jaxcsdac.envs.ant import make_ant

        plant = make_ant(plant_cfg)
    return ICPSEnv(plant=plant, network=net_cfg, cfg=icps_cfg)


__all__ = [
    "ENV_NAMES", "ICPSAction", "env_configs", "ICPSConfig", "ICPSEnv", "ICPSObs", "ICPSState",
    "NetworkConfig", "StepInfo", "Weights", "fbl_rate", "make_env",
    "plant_config_class", "shannon_rate",
]
