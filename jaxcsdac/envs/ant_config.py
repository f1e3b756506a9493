"""The Ant plant's configuration, apart from the plant: validating an Ant key (or naming one
in a cart-pole error) needs no MuJoCo, so that the cart-pole path never imports MuJoCo or
MJX. The plant is ``jaxcsdac.envs.ant``."""

from __future__ import annotations

import dataclasses

from jaxcsdac.config import check_fields, param

SOLVERS = ("newton", "cg")  # MuJoCo's solvers the config offers (``ant._SOLVERS`` maps them)
PHYSICS = ("mjx", "native")


@dataclasses.dataclass(frozen=True)
class AntConfig:
    ctrl_cost_weight: float = param(0.5, ge=0.0)
    # Brax's Ant defaults to use_contact_forces=False, in which case its contact cost is 0
    # whatever this weight; we keep that (the weight is validated but unused).
    contact_cost_weight: float = param(5e-4, ge=0.0)
    healthy_reward: float = param(1.0, ge=0.0)
    # the torso's healthy height range [min, max] (m)
    healthy_z_min: float = param(0.2, relation=("<", "healthy_z_max"))
    healthy_z_max: float = 1.0
    # Brax's option: false never terminates and pays the healthy reward only while healthy
    terminate_when_unhealthy: bool = True
    reset_noise_scale: float = param(0.1, ge=0.0)
    n_frames: int = param(5, ge=1)  # physics steps per control step
    solver: str = param("newton", choices=SOLVERS)  # "newton" (Brax's mjx) or "cg"
    iterations: int = param(1, ge=1)  # constraint solver iterations (Brax mjx: 1)
    ls_iterations: int = param(4, ge=1)  # line-search iterations (Brax mjx: 4)
    speed_limit: float = param(2.3, gt=0.0)  # C = max(|v| - speed_limit, 0)
    # a displaced start (the UUB recovery test): torso x-velocity ~ U[low, high] x the limit
    displaced_low: float = param(1.2, gt=1.0, relation=("<=", "displaced_high"))
    displaced_high: float = 1.8
    # "mjx": MJX inside the XLA program; "native": MuJoCo's C engine through a callback
    physics: str = param("mjx", choices=PHYSICS)
    native_threads: int = param(0, ge=0)  # host threads of the native engine (0: all cores)

    def __post_init__(self):
        check_fields(self)  # the types, the ranges and relations declared above
