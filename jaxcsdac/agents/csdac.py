"""The CSDAC agent (Section III): acting in cascade and the losses of both modules.

Base module (DAC over beta and u): pi_H0 and pi_L0 are PPO actors on the same samples
(Lemmas 3-4, Theorem 2) with one critic V^0, and the stability term in both actors' losses:
- ``lyapunov_form=contraction`` (default): Gamma_C(s) >= 0 is a cost critic; both actors'
  surrogates use the Lagrangian advantage (A_r - lambda A^C) / (1 + lambda), lambda from a
  PI step on the contraction estimate e (``lyapunov.py``); ``lyapunov_gradient=reparam``
  keeps the paper's lambda * Delta through a' instead, with that lambda.
- ``lyapunov_form=paper``: lambda * Delta, Delta the decrease term of Theorem 1 computed with
  a' drawn from the current policies at s' (reparameterized u', expectation over beta'),
  lambda by dual ascent on Delta per minibatch (eqs. upsilon, stability, lambda).
First module (DAC over A and P): pi_H1 and pi_L1 are PPO actors with critic V^1. With
``power_advantage=subcarrier`` (default) pi_L1 learns instead from a per-sub-carrier
advantage: each sub-carrier's own reward (its user's weighted QoS, its power priced per dB;
``envs.ofdma.subcarrier_reward``) against V^L1, a per-sub-carrier baseline, one clipped
ratio per sub-carrier. ``shared`` is the paper's: R^1's GAE advantage for both actors.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from jaxcsdac.agents import lyapunov, ppo
from jaxcsdac.agents.networks import CSDACNetworks, NetworkSizes


def cascade_first_obs(first_obs: jax.Array, beta: jax.Array) -> jax.Array:
    """S^1[k] as the first module sees it (Section III-B): the env's part plus the base
    module's beta[k], the decision of the same step that the env cannot know when it emits
    the observation. first_obs: (..., F) -> (..., F + 1)."""
    b = jnp.asarray(beta, first_obs.dtype)[..., None]
    return jnp.concatenate([first_obs, b], axis=-1)


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """The loss hyperparameters (validated by the trainer's config)."""

    hidden: tuple[int, ...] = (64, 64)
    clip_eps: float = 0.2
    entropy_coef: float = 0.03  # on the sub-carrier policy pi_H1
    # on the trigger pi_H0: its entropy bonus pulls P(send) towards 1/2, so it sets how
    # often the trained trigger sends where the plant does not need an update
    trigger_entropy_coef: float = 0.03
    value_loss: str = "abs"  # "abs" (the paper) or "squared"
    alpha3: float = 0.1
    rho: float = 1e-3  # Lambda = {s : C(s) >= rho}
    lyapunov: bool = True  # false: lambda fixed at 0 (the unconstrained ablation)
    # "contraction" (default): e over the rollout, PI lambda, Gamma_C a cost critic;
    # "paper": Delta of eq. stability per minibatch, lambda by eq. lambda
    lyapunov_form: str = "contraction"
    # contraction form: "advantage" (Lagrangian cost advantage) or "reparam" (Delta via a')
    lyapunov_gradient: str = "advantage"
    lyapunov_horizon: int = 10  # N of the contraction estimate
    # Gamma_C's target in the paper/reparam forms: "cost" C(s,a), or "discounted"
    lyapunov_target: str = "cost"
    lyapunov_discount: float = 0.99  # gamma of the discounted cost (the cost critic's)
    # the cost critic after a termination (contraction form, advantage gradient; the
    # paper/reparam targets are unaffected): "zero" (nothing after it, as for the reward) or
    # "repeat" (an absorbing state, its cost repeated: C / (1 - gamma_C)); "repeat" makes a
    # fall outside the bound dear, but measured it drove lambda to 3-9 and failed 234 of
    # 250 cart-pole test episodes (docs/stability.md)
    terminal_cost: str = "zero"
    lambda_init: float = 1.0
    lambda_lr: float = 0.05  # paper form: dual ascent on Delta, in log space
    lambda_ki: float = 0.05  # contraction form: the PI's integral gain, per iteration
    lambda_kp: float = 0.1  # and its proportional gain on the moving average of e
    lambda_ema: float = 0.1  # that average's rate
    lambda_min_samples: int = 32  # no lambda step while Lambda holds fewer samples
    # contraction form: lambda held at lambda_init for this fraction of the run's first
    # iterations; while the policy has not learned its task, e measures that, not a trade-off
    # the multiplier should price, and the integral it winds up takes the rest of the run to
    # unwind (docs/stability.md)
    lambda_delay: float = 0.0
    lambda_max: float = 10.0
    # contraction form: what lambda's PI step acts on. "contraction": e, the decrease
    # estimate (excursions must shrink: Definition 3). "violation_rate": the share of the
    # rollout's samples in Lambda relative to violation_budget (share / budget - 1, as
    # scale-free as e), and the cost critic learns the
    # indicator 1[C >= rho] instead of C (PPO-Lagrangian on the violations themselves: a
    # hinge cost C would be cheapest hovering at the limit, half the steps over it)
    lambda_signal: str = "contraction"
    violation_budget: float = 0.01  # the share of samples in Lambda that lambda allows
    periodic: bool = False  # beta = 1 at every step (the time-triggered baseline)
    # pi_H0 sees beta[k-1] (the paper's S^H0); false hides it from the trigger, which then
    # decides on the plant state and the held input alone (no exact-alternation shortcut)
    trigger_prev_beta: bool = True
    # pi_H0 also sees the candidate input, pi_L0's mean for beta = 1 (held fixed in pi_H0's
    # gradient): an event trigger can then compare what it would send with what is held
    trigger_candidate: bool = False
    # during collection pi_H0 sends with probability at least this (beta = 1 drawn from
    # send_floor + (1 - send_floor) pi_H0(1)), and its PPO ratio is against that behaviour
    # probability; a way out of the passive trap (pi_L0 learns only where beta = 1). The
    # test episodes use pi_H0 itself. 0: the paper's sampling
    send_floor: float = 0.0
    # a warm start for the trigger: the floor begins at send_floor_start and falls linearly
    # to send_floor over the first send_floor_decay of the run's iterations, so that pi_L0
    # learns on sent inputs before pi_H0 may stop sending (the passive trap). 0: no warm start
    send_floor_start: float = 0.0
    send_floor_decay: float = 0.0
    # the floor's mirror image: during collection beta = 0 is forced with probability
    # hold_floor at every iteration (P(beta = 1) = f + (1 - f - hold_floor) pi_H0(1), with
    # the PPO ratio against it), so that pi_L0 learns its gait with the ZOH holding its
    # input on some steps, not only on sent inputs (the gait learned on sent inputs alone
    # breaks when the trigger starts to hold: docs/ant.md). 0: no forced holds
    hold_floor: float = 0.0
    # what the ZOH keeps after a delivered send (paper: the input sent). "sample": the sent
    # u itself, exploration noise included; "mean": pi_L0's mean, the noisy sample applied on
    # the send step only, so that one draw's noise is not paid again on every held step
    held_input: str = "sample"
    power_init: float = 0.6  # initial mean unit power level (0.6: about +2 dBm)
    u_log_std: float = -0.5
    power_log_std: float = -3.0
    # pi_L1's network: "subcarrier" (one MLP shared by the sub-carriers, over each one's
    # user, gain and beta) or "joint" (one MLP over s^1 and A, the paper's)
    power_policy: str = "subcarrier"
    # pi_L1's advantage: "subcarrier" (each sub-carrier's own reward against V^L1) or
    # "shared" (R^1's GAE advantage, the paper's)
    power_advantage: str = "subcarrier"
    power_db_cost: float = 0.01  # the per-sub-carrier reward's price of one dB of power
    # the per-sub-carrier pi_L1 learns a target SNR, and its mean power is that less the
    # sub-carrier's gain (channel inversion): a user's need is then one level at every
    # distance. false: it learns the power level itself
    power_inversion: bool = False
    # pi_H1 gives no sub-carrier to a URLLC user at beta = 0: with no packet to carry that
    # choice is dominated (the allocator never makes it), and masked it need not be learned
    mask_idle_urllc: bool = True
    # the per-sub-carrier pi_L1 and V^L1 (J evaluations each; a user's power need is a
    # simple curve of its gain)
    power_hidden: tuple[int, ...] = (32, 32)
    # pi_L1's log-std learns this much faster than the rest: a Gaussian mean settles about
    # 3 sigma above the rate's threshold, so the spread must shrink within the run (at the
    # common rate its log moves ~0.6 in the cart-pole budget)
    power_std_lr_scale: float = 10.0
    # a floor on pi_L1's std, in unit power levels (1 = the whole dBm range, 104 dB by
    # default; 0: none). Shrunk far below the mean's distance to the rate's threshold, the
    # std all but freezes the mean: its samples differ by too little power for the
    # advantage to tell apart, and PPO's clipped ratio keeps each step within about a std
    power_std_floor: float = 0.0


@struct.dataclass
class Decision:
    """One cascade decision; leading batch dims allowed. power_level: (J,) unit levels,
    which the env maps to watts. log-probs are those of the behaviour policies."""

    beta: jax.Array
    u_raw: jax.Array
    u_hold: jax.Array  # (m,) what the ZOH keeps if this send is delivered (``held_input``)
    assign: jax.Array
    power_level: jax.Array
    logp_h0: jax.Array
    logp_l0: jax.Array
    logp_h1: jax.Array
    logp_l1: jax.Array  # (J,) per sub-carrier, 0 where unassigned
    v0: jax.Array
    v1: jax.Array
    vc: jax.Array  # Gamma_C(s) of the cost critic (0 when Gamma_C is a function of (s, a))
    v_l1: jax.Array  # (J,) V^L1 per sub-carrier (0 without the per-sub-carrier advantage)


@struct.dataclass
class Batch:
    """Training samples, flattened (S, ...). Observations are normalized; obs1 lacks beta."""

    obs0: jax.Array
    obs1: jax.Array
    next_obs0: jax.Array
    beta: jax.Array
    u_raw: jax.Array
    u_applied: jax.Array
    assign: jax.Array
    power_level: jax.Array
    logp_h0: jax.Array
    logp_l0: jax.Array
    logp_h1: jax.Array
    logp_l1: jax.Array
    adv0: jax.Array
    target0: jax.Array
    adv1: jax.Array
    target1: jax.Array
    adv_l1: jax.Array  # (S, J) pi_L1's per-sub-carrier advantage (power_advantage=subcarrier)
    target_l1: jax.Array  # (S, J) V^L1's target
    target_c: jax.Array  # the cost critic's target (contraction form, advantage gradient)
    constraint: jax.Array
    terminated: jax.Array
    replay: jax.Array  # 1 where the sample is in D^Lambda


class CSDACAgent:
    """Stateless: parameters are passed in; ``nets`` holds the flax modules."""

    def __init__(self, sizes: NetworkSizes, cfg: AgentConfig):
        self.sizes, self.cfg = sizes, cfg
        self.nets = CSDACNetworks(sizes, cfg.hidden, cfg.power_init, cfg.u_log_std,
                                  cfg.power_log_std, cost_critic=self.cost_critic,
                                  power_policy=cfg.power_policy,
                                  power_baseline=self.subcarrier_credit,
                                  power_hidden=cfg.power_hidden,
                                  trigger_candidate=cfg.trigger_candidate,
                                  power_inversion=cfg.power_inversion)

    @property
    def cost_critic(self) -> bool:
        """True when Gamma_C(s) is a state cost critic whose GAE advantage shapes the actors
        (contraction form, advantage gradient); else Gamma_C(s, beta, u) as in the paper."""
        return (self.cfg.lyapunov_form == "contraction"
                and self.cfg.lyapunov_gradient == "advantage")

    @property
    def initial_lambda(self) -> float:
        """lambda at the start: lambda_init, or 0 for the unconstrained ablation
        (``lyapunov=false``), where no step moves it and every term it weights vanishes."""
        return self.cfg.lambda_init if self.cfg.lyapunov else 0.0

    @property
    def subcarrier_credit(self) -> bool:
        """True when pi_L1 learns from per-sub-carrier advantages against V^L1."""
        return self.cfg.power_advantage == "subcarrier"

    @property
    def network_names(self) -> tuple[str, ...]:
        """The parameter dict's keys, one per network."""
        names = ("pi_h0", "pi_l0", "v0", "gamma_c", "pi_h1", "pi_l1", "v1")
        return names + (("v_l1",) if self.subcarrier_credit else ())

    def init(self, key: jax.Array) -> dict:
        return self.nets.init(key)

    # --- the four policies ---
    def trigger_logits(self, params: dict, obs0: jax.Array) -> jax.Array:
        """pi_H0's two logits; s^0 = (plant obs, beta[k-1], u_held), beta[k-1] zeroed
        unless ``trigger_prev_beta``, and with ``trigger_candidate`` the candidate input
        clip(pi_L0's mean at beta = 1) appended."""
        return self._trigger_and_send_control(params, obs0)[0]

    def _trigger_and_send_control(self, params: dict, obs0: jax.Array):
        """pi_H0's logits and, with ``trigger_candidate``, pi_L0's (mean, log_std) at
        beta = 1 that made the candidate (else None)."""
        x = obs0
        if not self.cfg.trigger_prev_beta:
            col = self.sizes.base_obs - self.sizes.control - 1
            x = x.at[..., col].set(0.0)
        at_send = None
        if self.cfg.trigger_candidate:
            at_send = self._control_distribution(params, obs0, jnp.ones(obs0.shape[:-1]))
            x = jnp.concatenate([x, jax.lax.stop_gradient(jnp.clip(at_send[0], -1.0, 1.0))], -1)
        return self.nets.base_policy.apply(params["pi_h0"], x), at_send

    def _control_distribution(self, params: dict, obs0: jax.Array, beta, at_send=None):
        """pi_L0's (mean, log_std) at (s^0, beta). ``at_send``: its value at beta = 1 where the
        candidate already evaluated it, which then serves every beta: u counts only where
        beta = 1 (at beta = 0 the ZOH holds and pi_L0's loss is masked out)."""
        if at_send is not None:
            return at_send
        return self.nets.control_policy.apply(params["pi_l0"], self._control_input(obs0, beta))

    @property
    def floored(self) -> bool:
        """True when collection draws beta from a send floor at some point of the run."""
        return (self.cfg.send_floor > 0.0 or self.cfg.hold_floor > 0.0
                or (self.cfg.send_floor_start > 0.0 and self.cfg.send_floor_decay > 0.0))

    def send_floor_at(self, progress: jax.Array) -> jax.Array:
        """The send floor at ``progress`` = iteration / iterations in [0, 1): send_floor_start
        falling linearly to send_floor over the first send_floor_decay of the run."""
        cfg = self.cfg
        end = jnp.float32(cfg.send_floor)
        if cfg.send_floor_decay == 0.0:
            return end
        left = jnp.clip(1.0 - progress / cfg.send_floor_decay, 0.0, 1.0)
        return end + (jnp.float32(cfg.send_floor_start) - end) * left

    def behaviour_trigger_logits(self, logits0: jax.Array, floor=None) -> jax.Array:
        """The logits beta is drawn from during collection: pi_H0's, or with a send floor f
        (``floor``, else ``send_floor``) and the hold floor h the mixture
        P(beta = 1) = f + (1 - f - h) pi_H0(1), P(beta = 0) = h + (1 - f - h) pi_H0(0)
        (log-probabilities, (..., 2))."""
        if not self.floored:
            return logits0
        f = jnp.float32(self.cfg.send_floor) if floor is None else floor
        logp = jax.nn.log_softmax(logits0)
        if self.cfg.hold_floor > 0.0:
            h = jnp.float32(self.cfg.hold_floor)
            rest = jnp.log(1.0 - f - h)  # log of pi_H0's share of the draw
            hold = jnp.logaddexp(jnp.log(h), rest + logp[..., 0])
        else:
            rest = jnp.log1p(-f)
            hold = rest + logp[..., 0]
        return jnp.stack([hold, jnp.logaddexp(jnp.log(f), rest + logp[..., 1])], -1)

    def _control_input(self, obs0, beta):
        return jnp.concatenate([obs0, jnp.asarray(beta, obs0.dtype)[..., None]], -1)

    def subcarrier_features(self, obs1_full: jax.Array, assign: jax.Array) -> jax.Array:
        """x_j for each sub-carrier j: onehot of its user A_j (N+1), that user's channel
        feature on j (0 when unassigned or unobserved), and beta[k] (the obs' last entry).
        obs1_full: (..., F + 1), assign: (..., J) -> (..., J, N + 3)."""
        s = self.sizes
        n, j, c = s.num_users, s.num_subcarriers, s.channel_features
        start = n + j * (n + 1)
        user = jnp.minimum(assign, n - 1)
        if c == 0:
            gain = jnp.zeros(assign.shape, obs1_full.dtype)
        elif c == n:
            gain = jnp.take_along_axis(obs1_full[..., start:start + n], user, axis=-1)
        else:  # (N, J), user-major: user A_j's entry on sub-carrier j
            flat = user * j + jnp.arange(j)
            gain = jnp.take_along_axis(obs1_full[..., start:start + n * j], flat, axis=-1)
        gain = jnp.where(assign < n, gain, 0.0)
        beta = jnp.broadcast_to(obs1_full[..., -1:], assign.shape)
        onehot = jax.nn.one_hot(assign, n + 1, dtype=obs1_full.dtype)
        return jnp.concatenate([onehot, gain[..., None], beta[..., None]], -1)

    def subcarrier_logits(self, params: dict, obs1_full: jax.Array) -> jax.Array:
        """pi_H1's (..., J, N+1) logits; with ``mask_idle_urllc`` the URLLC users' are
        -1e9 where beta[k] (obs1_full's last entry) is 0."""
        logits = self.nets.subcarrier_policy.apply(params["pi_h1"], obs1_full)
        if not self.cfg.mask_idle_urllc:
            return logits
        s = self.sizes
        urllc = jnp.arange(s.num_users + 1) < s.num_urllc
        idle = (obs1_full[..., -1] == 0)[..., None, None]
        return jnp.where(urllc & idle, -1e9, logits)

    def power_distribution(self, params: dict, obs1_full: jax.Array, assign: jax.Array):
        """pi_L1's Gaussian over the (J,) unit power levels: (mean, log_std), (..., J)."""
        if self.cfg.power_policy == "subcarrier":
            x = self.subcarrier_features(obs1_full, assign)
            mean, log_std = self.nets.power_policy.apply(params["pi_l1"], x, assign)
        else:
            onehot = jax.nn.one_hot(assign, self.sizes.num_users + 1)
            x = jnp.concatenate([obs1_full, onehot.reshape(assign.shape[:-1] + (-1,))], -1)
            mean, log_std = self.nets.power_policy.apply(params["pi_l1"], x)
        if self.cfg.power_std_floor > 0.0:  # a Python branch: without it the program is unchanged
            log_std = jnp.maximum(log_std, jnp.log(jnp.float32(self.cfg.power_std_floor)))
        return mean, log_std

    def power_value(self, params: dict, obs1_full: jax.Array, assign: jax.Array
                    ) -> jax.Array:
        """V^L1 per sub-carrier, (..., J); zeros without the per-sub-carrier advantage."""
        if not self.subcarrier_credit:
            return jnp.zeros(assign.shape, obs1_full.dtype)
        x = self.subcarrier_features(obs1_full, assign)
        return self.nets.power_value.apply(params["v_l1"], x)

    def _assigned(self, assign):
        return (assign < self.sizes.num_users).astype(jnp.float32)

    def act(self, params: dict, obs0: jax.Array, obs1: jax.Array, key: jax.Array,
            deterministic: bool = False, floor=None) -> Decision:
        """The cascade for one env (vmap it): beta, then u, then A given beta, then P, with
        the four critics' values at this state."""
        dec = self.decide(params, obs0, obs1, key, deterministic, floor)
        return self.with_values(params, dec, obs0, obs1)

    def with_values(self, params: dict, dec: Decision, obs0: jax.Array, obs1: jax.Array
                    ) -> Decision:
        """``dec`` with V^0, V^1, Gamma_C and V^L1 at the state it was taken in; any leading
        dims. The rollout calls it once on the whole trajectory (one batched evaluation of
        each critic) rather than at every step, where acting does not need them."""
        obs1_full = cascade_first_obs(obs1, dec.beta)
        return dec.replace(v0=self.base_value(params, obs0),
                           v1=self.first_value(params, obs1_full),
                           vc=self.cost_value(params, obs0),
                           v_l1=self.power_value(params, obs1_full, dec.assign))

    def decide(self, params: dict, obs0: jax.Array, obs1: jax.Array, key: jax.Array,
               deterministic: bool = False, floor=None) -> Decision:
        """``act`` without the critics (their fields 0): what acting needs. ``floor``: the
        send floor of collection (``send_floor_at``), ``send_floor`` when None."""
        kb, ku, ka, kp = jax.random.split(key, 4)
        logits0, at_send = self._trigger_and_send_control(params, obs0)
        behaviour0 = logits0
        if self.cfg.periodic:
            beta = jnp.int32(1)
        elif deterministic:
            beta = jnp.argmax(logits0).astype(jnp.int32)
        else:
            behaviour0 = self.behaviour_trigger_logits(logits0, floor)
            beta = jax.random.categorical(kb, behaviour0).astype(jnp.int32)
        mean_u, log_std_u = self._control_distribution(params, obs0, beta, at_send)
        noise_u = jax.random.normal(ku, mean_u.shape)
        u_raw = mean_u if deterministic else mean_u + jnp.exp(log_std_u) * noise_u

        obs1_full = cascade_first_obs(obs1, beta)
        logits1 = self.subcarrier_logits(params, obs1_full)
        if deterministic:
            assign = jnp.argmax(logits1, -1).astype(jnp.int32)
        else:
            assign = jax.random.categorical(ka, logits1).astype(jnp.int32)
        mean_p, log_std_p = self.power_distribution(params, obs1_full, assign)
        noise_p = jax.random.normal(kp, mean_p.shape)
        level = mean_p if deterministic else mean_p + jnp.exp(log_std_p) * noise_p

        return Decision(
            beta=beta,
            u_raw=u_raw,
            u_hold=mean_u if self.cfg.held_input == "mean" else u_raw,
            assign=assign,
            power_level=level,
            logp_h0=ppo.categorical_log_prob(behaviour0, beta),
            logp_l0=ppo.gaussian_log_prob(u_raw, mean_u, log_std_u).sum(-1),
            logp_h1=ppo.categorical_log_prob(logits1, assign).sum(-1),
            logp_l1=ppo.gaussian_log_prob(level, mean_p, log_std_p) * self._assigned(assign),
            v0=jnp.float32(0), v1=jnp.float32(0), vc=jnp.float32(0),
            v_l1=jnp.zeros(assign.shape, jnp.float32),
        )

    def base_value(self, params: dict, obs0: jax.Array) -> jax.Array:
        return self.nets.base_value.apply(params["v0"], obs0)[..., 0]

    def first_value(self, params: dict, obs1_full: jax.Array) -> jax.Array:
        return self.nets.first_value.apply(params["v1"], obs1_full)[..., 0]

    def stability_cost(self, constraint: jax.Array) -> jax.Array:
        """What the cost critic Gamma_C learns and lambda prices: C itself, or with
        ``lambda_signal=violation_rate`` the indicator of Lambda, 1[C >= rho]."""
        if self.cfg.lambda_signal == "violation_rate":
            return (constraint >= self.cfg.rho).astype(constraint.dtype)
        return constraint

    def cost_value(self, params: dict, obs0: jax.Array) -> jax.Array:
        """Gamma_C(s) as the cost critic; zeros where Gamma_C takes (s, a)."""
        if not self.cost_critic:
            return jnp.zeros(obs0.shape[:-1], obs0.dtype)
        return self.nets.lyapunov_critic.apply(params["gamma_c"], obs0)

    # --- losses ---
    def expected_lyapunov(self, params: dict, gamma_params: dict, obs0: jax.Array,
                          u_held: jax.Array, key: jax.Array) -> jax.Array:
        """Gamma(s) = E_{beta ~ pi_H0, u ~ pi_L0} Gamma_C(s, beta, u): beta = 0 keeps the held
        input; beta = 1 sends a reparameterized u. Differentiable in both actors."""
        nets = self.nets
        logits0, at_send = self._trigger_and_send_control(params, obs0)
        probs = jax.nn.softmax(logits0)
        ones = jnp.ones(obs0.shape[:-1], jnp.int32)
        mean_u, log_std_u = self._control_distribution(params, obs0, ones, at_send)
        u_new = mean_u + jnp.exp(log_std_u) * jax.random.normal(key, mean_u.shape)
        u_new = jnp.clip(u_new, -1.0, 1.0)
        g_hold = nets.lyapunov_critic.apply(gamma_params, obs0, 0 * ones, u_held)
        g_send = nets.lyapunov_critic.apply(gamma_params, obs0, ones, u_new)
        if self.cfg.periodic:
            return g_send
        return probs[..., 0] * g_hold + probs[..., 1] * g_send

    def loss(self, params: dict, lam: jax.Array, mb: Batch, key: jax.Array):
        """The summed loss of all seven networks on one minibatch, and its diagnostics.

        ``lam`` is lambda (data). Each term depends on its own network's parameters only,
        except lambda * Delta (paper form, reparam gradient), which reaches both base actors
        (Gamma_C is frozen inside it). With the cost critic, ``mb.adv0`` already holds the
        Lagrangian advantage."""
        cfg = self.cfg
        # Base module: PPO for pi_H0 and pi_L0 on the shared advantage.
        adv0 = ppo.normalize(mb.adv0)
        logits0, at_send = self._trigger_and_send_control(params, mb.obs0)
        logp_h0 = ppo.categorical_log_prob(logits0, mb.beta)
        loss_h0, clip_h0 = ppo.clipped_surrogate(logp_h0, mb.logp_h0, adv0, cfg.clip_eps)
        ent_h0 = ppo.categorical_entropy(logits0).mean()
        mean_u, log_std_u = self._control_distribution(params, mb.obs0, mb.beta, at_send)
        logp_l0 = ppo.gaussian_log_prob(mb.u_raw, mean_u, log_std_u).sum(-1)
        send = mb.beta.astype(jnp.float32)  # pi_L0 acts only where beta = 1
        loss_l0, clip_l0 = ppo.clipped_surrogate(logp_l0, mb.logp_l0, adv0, cfg.clip_eps,
                                                 mask=send)
        v0 = self.base_value(params, mb.obs0)
        loss_v0 = ppo.value_loss(v0, mb.target0, cfg.value_loss)

        lam = jax.lax.stop_gradient(lam) if cfg.lyapunov else jnp.float32(0.0)
        if self.cost_critic:
            loss_gamma = ppo.value_loss(self.cost_value(params, mb.obs0), mb.target_c,
                                        "squared")
            delta = loss_stab = jnp.float32(0.0)
        else:
            loss_gamma, delta = self._stability_terms(params, mb, key)
            loss_stab = lam * delta

        # First module: PPO for pi_H1 and pi_L1.
        adv1 = ppo.normalize(mb.adv1)
        obs1_full = cascade_first_obs(mb.obs1, mb.beta)
        logits1 = self.subcarrier_logits(params, obs1_full)
        logp_h1 = ppo.categorical_log_prob(logits1, mb.assign).sum(-1)
        loss_h1, clip_h1 = ppo.clipped_surrogate(logp_h1, mb.logp_h1, adv1, cfg.clip_eps)
        ent_h1 = ppo.categorical_entropy(logits1).sum(-1).mean()
        loss_l1, clip_l1, loss_vl1 = self._power_terms(params, obs1_full, mb, adv1)
        v1 = self.first_value(params, obs1_full)
        loss_v1 = ppo.value_loss(v1, mb.target1, cfg.value_loss)

        total = (loss_h0 + loss_l0 + loss_stab + loss_v0 + loss_gamma
                 + loss_h1 + loss_l1 + loss_v1 + loss_vl1
                 - cfg.trigger_entropy_coef * ent_h0 - cfg.entropy_coef * ent_h1)
        diag = {
            "loss_pi_h0": loss_h0, "loss_pi_l0": loss_l0, "loss_v0": loss_v0,
            "loss_gamma_c": loss_gamma, "delta": jax.lax.stop_gradient(delta),
            "loss_pi_h1": loss_h1, "loss_pi_l1": loss_l1, "loss_v1": loss_v1,
            "loss_v_l1": loss_vl1,
            "entropy_h0": ent_h0, "entropy_h1": ent_h1,
            "clip_frac_h0": clip_h0, "clip_frac_l0": clip_l0,
            "clip_frac_h1": clip_h1, "clip_frac_l1": clip_l1,
        }
        return total, diag

    def _power_terms(self, params: dict, obs1_full: jax.Array, mb: Batch, adv1: jax.Array):
        """pi_L1's clipped surrogate and V^L1's loss. Per-sub-carrier credit: one ratio and
        one advantage per assigned sub-carrier (R^1 is a sum over sub-carriers and p_j moves
        only its own term, so the other terms are noise to p_j's gradient); shared: the
        joint ratio of all J powers on R^1's advantage."""
        mean_p, log_std_p = self.power_distribution(params, obs1_full, mb.assign)
        assigned = self._assigned(mb.assign)
        logp = ppo.gaussian_log_prob(mb.power_level, mean_p, log_std_p) * assigned
        if not self.subcarrier_credit:
            loss, clip = ppo.clipped_surrogate(logp.sum(-1), mb.logp_l1.sum(-1), adv1,
                                               self.cfg.clip_eps)
            return loss, clip, jnp.float32(0.0)
        adv = ppo.normalize(mb.adv_l1, assigned)
        loss, clip = ppo.clipped_surrogate(logp, mb.logp_l1, adv, self.cfg.clip_eps,
                                           mask=assigned)
        err = self.power_value(params, obs1_full, mb.assign) - mb.target_l1
        return loss, clip, 0.5 * ppo.masked_mean(err * err, assigned)

    def _stability_terms(self, params: dict, mb: Batch, key: jax.Array):
        """Gamma_C(s, a)'s regression (eq. upsilon) on D^Lambda and Delta (eq. stability)
        through a' from the current policies at s' (Gamma_C frozen inside Delta)."""
        cfg, nets = self.cfg, self.nets
        frozen = jax.lax.stop_gradient(params["gamma_c"])
        gamma_next = self.expected_lyapunov(params, frozen, mb.next_obs0, mb.u_applied, key)
        gamma_now = nets.lyapunov_critic.apply(params["gamma_c"], mb.obs0, mb.beta,
                                               mb.u_applied)
        in_now = (mb.constraint >= cfg.rho).astype(jnp.float32)
        in_next = (jax.lax.stop_gradient(gamma_next) >= cfg.rho).astype(jnp.float32)
        if cfg.lyapunov_target == "discounted":
            target = mb.constraint + cfg.lyapunov_discount * (1.0 - mb.terminated) * (
                jax.lax.stop_gradient(gamma_next))
        else:
            target = mb.constraint
        loss_gamma = lyapunov.lyapunov_loss(gamma_now, target, mb.replay * in_now)
        delta = lyapunov.stability_delta(
            gamma_next, jax.lax.stop_gradient(gamma_now), mb.constraint, in_next, in_now,
            cfg.alpha3, mb.replay)
        return loss_gamma, delta

    def update_lambda(self, lam: jax.Array, delta: jax.Array) -> jax.Array:
        """The paper form's per-minibatch dual step on Delta (eq. lambda), in log space;
        the contraction form steps lambda once per iteration instead (``step_multiplier``)."""
        if not self.cfg.lyapunov or self.cfg.lyapunov_form != "paper":
            return lam
        return jnp.exp(lyapunov.lambda_step(jnp.log(lam), delta, self.cfg.lambda_lr,
                                            self.cfg.lambda_max))

    def step_multiplier(self, m: lyapunov.Multiplier, e: jax.Array, count: jax.Array,
                        progress: jax.Array) -> lyapunov.Multiplier:
        """The contraction form's PI step of lambda on this rollout's e; none before
        ``lambda_delay`` of the run (``progress`` = iteration / iterations)."""
        cfg = self.cfg
        if not cfg.lyapunov or cfg.lyapunov_form != "contraction":
            return m
        if cfg.lambda_delay > 0.0:
            count = jnp.where(progress >= cfg.lambda_delay, count, 0.0)
        return lyapunov.pi_step(m, e, count, cfg.lambda_ki, cfg.lambda_kp, cfg.lambda_ema,
                                cfg.lambda_max, cfg.lambda_min_samples)
