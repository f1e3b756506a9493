"""Baselines of SPEC §9 that are not CSDAC: the model-based disjoint design for cart-pole
(LQR + Luo's event trigger + minimum-power allocation), and unconstrained RL: Brax's SAC
on the env's Brax interface (``sac``)."""

from jaxcsdac.baselines.allocation import Allocation, AllocationConfig, allocate
from jaxcsdac.baselines.etc import ETCConfig, etc_trigger
from jaxcsdac.baselines.lqr import LQRConfig, linearize, lqr_gain
from jaxcsdac.baselines.model_based import (
    ETCEnv,
    ETCState,
    model_based_gain,
    model_based_policy,
    run_model_based_episodes,
)
from jaxcsdac.baselines.sac import SACConfig, evaluate_sac, sac_policy, train_sac

__all__ = [
    "Allocation", "AllocationConfig", "ETCConfig", "ETCEnv", "ETCState", "LQRConfig",
    "SACConfig", "allocate", "etc_trigger", "evaluate_sac", "linearize",
    "lqr_gain", "model_based_gain", "model_based_policy", "run_model_based_episodes",
    "sac_policy", "train_sac",
]
