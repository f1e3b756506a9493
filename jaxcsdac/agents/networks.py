"""The networks of CSDAC (flax.linen), each a small MLP: the paper's seven, and V^L1.

Base module:  pi_H0 (beta | s^0) 2 logits; pi_L0 (u | s^0, beta) Gaussian mean, state-free
              log-std; V^0 (s^0); the Lyapunov critic Gamma_C(s^0, beta, u) >= 0 (ReLU out),
              or Gamma_C(s^0) >= 0 as the cost critic of the contraction form.
First module: pi_H1 (A | s^1) (J, N+1) logits; pi_L1 (P | s^1, A) Gaussian over the (J,)
              unit power levels (mapped to dBm between floor and cap by the env's
              ``power_from_unit``); V^1 (s^1). s^1 here includes beta[k] (the cascade).
              pi_L1 is either one MLP over (s^1, A) (``joint``, the paper's) or one MLP
              shared by the sub-carriers over each one's own features (``subcarrier``),
              with V^L1, a per-sub-carrier baseline of the same shape, beside it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    out_scale: float = 1.0
    out_bias: float = 0.0

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.tanh(nn.Dense(h, kernel_init=nn.initializers.orthogonal(jnp.sqrt(2.0)))(x))
        return nn.Dense(
            self.out,
            kernel_init=nn.initializers.orthogonal(self.out_scale),
            bias_init=nn.initializers.constant(self.out_bias),
        )(x)


class GaussianHead(nn.Module):
    """A Gaussian whose mean is squashed into [low, high] (the action range), log-std a free
    parameter. Samples are clipped to the range by the env, but the mean stays inside it:
    an unbounded mean drifts past the bounds and turns the controller bang-bang."""

    hidden: Sequence[int]
    size: int
    low: float = -1.0
    high: float = 1.0
    init_mean: float = 0.0
    init_log_std: float = 0.0

    @nn.compact
    def __call__(self, x):
        frac = (self.init_mean - self.low) / (self.high - self.low)
        bias = math.log(frac / (1.0 - frac))
        raw = MLP(self.hidden, self.size, out_scale=0.01, out_bias=bias)(x)
        mean = self.low + (self.high - self.low) * nn.sigmoid(raw)
        log_std = self.param(
            "log_std", nn.initializers.constant(self.init_log_std), (self.size,)
        )
        return mean, jnp.broadcast_to(log_std, mean.shape)


class LyapunovCritic(nn.Module):
    """Gamma_C(s, beta, u): a ReLU output keeps it >= 0 (the paper's construction).

    ``state_only``: Gamma_C(s), the cost critic of the contraction form, with a softplus
    output: still >= 0, but without ReLU's dead zone, which would stop the gradient on the
    states of zero cost (most of them) and leave the critic stuck at 0."""

    hidden: Sequence[int]
    state_only: bool = False

    @nn.compact
    def __call__(self, obs, beta=None, u=None):
        if self.state_only:
            return nn.softplus(MLP(self.hidden, 1)(obs)[..., 0])
        x = jnp.concatenate([obs, jnp.asarray(beta, obs.dtype)[..., None], u], axis=-1)
        return nn.relu(MLP(self.hidden, 1)(x)[..., 0])


class SubcarrierPolicy(nn.Module):
    """pi_H1: J independent categoricals over N+1 choices (user n, or unassigned)."""

    hidden: Sequence[int]
    num_subcarriers: int
    num_users: int

    @nn.compact
    def __call__(self, obs):
        j, n = self.num_subcarriers, self.num_users
        logits = MLP(self.hidden, j * (n + 1), out_scale=0.01)(obs)
        return logits.reshape(obs.shape[:-1] + (j, n + 1))


class SubcarrierPowerPolicy(nn.Module):
    """pi_L1 per sub-carrier: one MLP, shared by the J sub-carriers, maps sub-carrier j's
    features x_j (its user, that user's channel gain, beta) to its mean unit power level;
    a log-std per user (URLLC and eMBB users need spreads of their own).

    A user's power need is a function of its own gain only (no interference between
    sub-carriers, SPEC section 4), so the shared map learns one threshold curve that every
    sub-carrier reuses, instead of a gather from a one-hot inside a joint MLP.

    With ``inversion_slope`` > 0 the MLP's output is read as a target SNR level and the
    mean is that level less ``inversion_slope`` x the gain feature (channel inversion): the
    minimum power of a rate is the rate's SNR over the gain, so a user's need is then one
    constant, the same at every distance, instead of a line the MLP must find.
    x: (..., J, D), the gain feature at x[..., -2]; assign: (..., J) -> mean (..., J),
    in [0, 1] without inversion, log_std (..., J)."""

    hidden: Sequence[int]
    num_users: int
    init_mean: float = 0.6
    init_log_std: float = -3.0
    inversion_slope: float = 0.0

    @nn.compact
    def __call__(self, x, assign):
        bias = math.log(self.init_mean / (1.0 - self.init_mean))
        raw = MLP(self.hidden, 1, out_scale=0.01, out_bias=bias)(x)[..., 0]
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std),
                             (self.num_users + 1,))
        mean = nn.sigmoid(raw)
        if self.inversion_slope:  # a Python branch: without inversion the program is unchanged
            mean = mean - self.inversion_slope * x[..., -2]
        return mean, log_std[assign]


class SubcarrierValue(nn.Module):
    """V^L1: the expected per-sub-carrier reward of sub-carrier j given x_j, the baseline
    of pi_L1's per-sub-carrier advantage. x: (..., J, D) -> (..., J)."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, x):
        return MLP(self.hidden, 1)(x)[..., 0]


@dataclasses.dataclass(frozen=True)
class NetworkSizes:
    """What the agent knows of the env: sizes only (docs/design.md). The first-module obs
    is laid out as (s^N[k-1] (N,), onehot A[k-1] (J*(N+1),), channel features): the last
    ``channel_features`` entries are one per user (N), one per (user, sub-carrier) pair
    (N*J, user-major), or none."""

    base_obs: int
    control: int
    first_obs: int  # the env's first-module obs, without beta
    num_users: int
    num_subcarriers: int
    channel_features: int = 0
    num_urllc: int = 1  # users 0..num_urllc-1 are URLLC (the actuator gateways)
    # the unit power level's change that keeps the SNR when the gain feature rises by one
    # (the env's ``inversion_slope``; a scale, not a size, but what channel inversion needs)
    inversion_slope: float = 0.0

    def __post_init__(self):
        if not 0 <= self.num_urllc <= self.num_users:
            raise ValueError(f"num_urllc: {self.num_urllc} is not in [0, {self.num_users}]")
        n, j = self.num_users, self.num_subcarriers
        if self.channel_features not in (0, n, n * j):
            raise ValueError(f"channel_features: {self.channel_features} is none of 0, N = "
                             f"{n} or N*J = {n * j}")
        if self.first_obs != n + j * (n + 1) + self.channel_features:
            raise ValueError(f"first_obs: {self.first_obs} is not N + J*(N+1) + channel "
                             f"features = {n + j * (n + 1) + self.channel_features}")

    @property
    def subcarrier_features(self) -> int:
        """D of x_j: onehot user (N+1), that user's gain on j, beta."""
        return self.num_users + 3


class CSDACNetworks:
    """Holds the flax modules and initializes their parameters as one dict (V^L1's only
    where pi_L1 learns from per-sub-carrier advantages)."""

    def __init__(self, sizes: NetworkSizes, hidden: Sequence[int], power_init: float,
                 u_log_std: float, power_log_std: float, cost_critic: bool = False,
                 power_policy: str = "subcarrier", power_baseline: bool = True,
                 power_hidden: Sequence[int] = (32, 32), power_inversion: bool = False,
                 trigger_candidate: bool = False):
        self.sizes = sizes
        self.trigger_inputs = sizes.base_obs + (sizes.control if trigger_candidate else 0)
        hidden = tuple(hidden)
        j, n = sizes.num_subcarriers, sizes.num_users
        self.base_policy = MLP(hidden, 2, out_scale=0.01)  # pi_H0 logits
        self.control_policy = GaussianHead(hidden, sizes.control, init_log_std=u_log_std)
        self.base_value = MLP(hidden, 1)
        self.lyapunov_critic = LyapunovCritic(hidden, state_only=cost_critic)
        self.subcarrier_policy = SubcarrierPolicy(hidden, j, n)
        self.power_policy_kind = power_policy
        if power_policy == "subcarrier":
            slope = sizes.inversion_slope if power_inversion else 0.0
            self.power_policy = SubcarrierPowerPolicy(tuple(power_hidden), n, power_init,
                                                      power_log_std, inversion_slope=slope)
        else:
            self.power_policy = GaussianHead(hidden, j, low=0.0, high=1.0,
                                             init_mean=power_init, init_log_std=power_log_std)
        self.first_value = MLP(hidden, 1)
        self.power_value = SubcarrierValue(tuple(power_hidden)) if power_baseline else None

    def init(self, key: jax.Array) -> dict:
        s = self.sizes
        j, n = s.num_subcarriers, s.num_users
        k = jax.random.split(key, 7)
        o0 = jnp.zeros((s.base_obs,))
        o1 = jnp.zeros((s.first_obs + 1,))
        x = jnp.zeros((j, s.subcarrier_features))
        if self.power_policy_kind == "subcarrier":
            power = self.power_policy.init(k[5], x, jnp.zeros((j,), jnp.int32))
        else:
            power = self.power_policy.init(k[5], jnp.zeros((s.first_obs + 1 + j * (n + 1),)))
        params = {
            "pi_h0": self.base_policy.init(k[0], jnp.zeros((self.trigger_inputs,))),
            "pi_l0": self.control_policy.init(k[1], jnp.zeros((s.base_obs + 1,))),
            "v0": self.base_value.init(k[2], o0),
            "gamma_c": self.lyapunov_critic.init(k[3], o0, jnp.float32(0), jnp.zeros(s.control)),
            "pi_h1": self.subcarrier_policy.init(k[4], o1),
            "pi_l1": power,
            "v1": self.first_value.init(k[6], o1),
        }
        if self.power_value is not None:
            params["v_l1"] = self.power_value.init(jax.random.fold_in(key, 7), x)
        return params
