"""Baselines of the paper's Section IV that are not CSDAC: the model-based disjoint design
for cart-pole (LQR + Luo's event trigger + minimum-power allocation), and unconstrained RL:
Brax's SAC on the env's Brax interface (``sac``)."""

from jaxcsdac.baselines.etc import ETCConfig, etc_trigger
from jaxcsdac.baselines.lqr import LQRConfig, linearize, lqr_gain
from jaxcsdac.baselines.model_based import (
    ETCEnv,
    ETCState,
    model_based_gain,
    model_based_policy,
    run_model_based_episodes,
)
from jaxcsdac.envs.allocation import Allocation, AllocationConfig, allocate

_SAC = ("SACConfig", "evaluate_sac", "sac_policy", "train_sac")


def __getattr__(name):
    # SAC imports brax (slow, and it prints a warning): only when asked for.
    if name in _SAC:
        from jaxcsdac.baselines import sac

        return getattr(sac, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "Allocation", "AllocationConfig", "ETCConfig", "ETCEnv", "ETCState", "LQRConfig",
    "SACConfig", "allocate", "etc_trigger", "evaluate_sac", "linearize",
    "lqr_gain", "model_based_gain", "model_based_policy", "run_model_based_episodes",
    "sac_policy", "train_sac",
]
