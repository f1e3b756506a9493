"""The single-cell OFDMA downlink of the paper's Section II-A (Table II).

Users are ordered URLLC first (indices 0..Nc-1, the actuator gateways), then eMBB. An
assignment ``A`` is a (J,) int vector: ``A[j] = n`` gives sub-carrier j to user n, and
``A[j] = N`` leaves it unassigned, so exclusivity (C7, C8) holds by construction. Powers
``P`` are (J,) watts; user n radiates p_{n,j} = P_j on the sub-carriers it holds.
Every power is in watts here: dBm is converted once, in ``NetworkParams``.
"""

from __future__ import annotations

import dataclasses
import math
from statistics import NormalDist

import jax
import jax.numpy as jnp
from flax import struct

from jaxcsdac.config import check_fields, param

LOG2_E = math.log2(math.e)


def dbm_to_watt(dbm: float) -> float:
    return 10.0 ** ((dbm - 30.0) / 10.0)


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Table II's downlink, in the paper's units (dBm, m, Hz, s)."""

    num_embb_users: int = param(8, ge=0)
    # each URLLC user holds one sub-carrier
    num_urllc_users: int = param(1, ge=1, relation=("<=", "num_subcarriers"))
    num_subcarriers: int = param(8, ge=1)
    subcarrier_bandwidth_hz: float = param(180e3, gt=0.0)
    # powers in dBm are bounded so that watts stay finite (10^((dBm - 30) / 10))
    max_power_dbm: float = param(44.0, ge=-200.0, le=200.0)
    constant_power_dbm: float = param(20.0, ge=-200.0, le=200.0)
    noise_power_dbm: float = param(-62.0, ge=-200.0, le=200.0)
    min_distance_m: float = param(10.0, gt=0.0, relation=("<", "max_distance_m"))
    max_distance_m: float = param(50.0, gt=0.0)
    mobility_step_m: float = param(1.0, ge=0.0)  # eMBB random-walk step std per control step
    loss_factor: float = param(0.09, gt=0.0)
    path_loss_exponent: float = param(3.0, gt=0.0)
    embb_min_rate_bps: float = param(100.0, ge=0.0)
    control_packet_bits: float = param(70.0, gt=0.0)
    max_tx_delay_s: float = param(1e-3, gt=0.0)
    blocklength: float | None = param(None, gt=0.0)  # symbols per codeword; None: w * T_c
    urllc_error_prob: float = param(1e-5, gt=0.0, lt=0.5)
    amplifier_inefficiency: float = param(1.0 / 0.38, gt=0.0)
    rayleigh_fading: bool = False
    # floor of the log-scale power action
    min_power_dbm: float = param(-60.0, ge=-200.0, le=200.0, relation=("<", "max_power_dbm"))
    # (deviation) weight of a URLLC user's QoS status in R^1; 1 is the paper's equal sum.
    # With 9 users on 8 sub-carriers an equal sum is indifferent between the actuator and an
    # eMBB user, and the power term then prefers the eMBB user: C6 is lost.
    urllc_qos_weight: float = param(10.0, ge=0.0)

    def __post_init__(self):
        check_fields(self)  # the types, the ranges and relations declared above

    @property
    def num_users(self) -> int:
        return self.num_urllc_users + self.num_embb_users


@dataclasses.dataclass(frozen=True)
class NetworkParams:
    """The configuration in SI units (watts), computed once from a NetworkConfig."""

    num_users: int
    num_urllc: int
    num_subcarriers: int
    bandwidth: float
    max_power_w: float
    constant_power_w: float
    noise_w: float
    min_power_w: float
    blocklength: float
    error_prob: float
    urllc_rate_bps: float  # L_c / T_c
    embb_rate_bps: float
    amplifier_inefficiency: float
    loss_factor: float
    path_loss_exponent: float
    min_distance_m: float
    max_distance_m: float
    mobility_step_m: float
    rayleigh_fading: bool
    urllc_qos_weight: float

    @classmethod
    def from_config(cls, cfg: NetworkConfig) -> NetworkParams:
        blocklength = (
            cfg.blocklength
            if cfg.blocklength is not None
            else cfg.subcarrier_bandwidth_hz * cfg.max_tx_delay_s
        )
        return cls(
            num_users=cfg.num_users,
            num_urllc=cfg.num_urllc_users,
            num_subcarriers=cfg.num_subcarriers,
            bandwidth=float(cfg.subcarrier_bandwidth_hz),
            max_power_w=dbm_to_watt(cfg.max_power_dbm),
            constant_power_w=dbm_to_watt(cfg.constant_power_dbm),
            noise_w=dbm_to_watt(cfg.noise_power_dbm),
            min_power_w=dbm_to_watt(cfg.min_power_dbm),
            blocklength=float(blocklength),
            error_prob=float(cfg.urllc_error_prob),
            urllc_rate_bps=cfg.control_packet_bits / cfg.max_tx_delay_s,
            embb_rate_bps=float(cfg.embb_min_rate_bps),
            amplifier_inefficiency=float(cfg.amplifier_inefficiency),
            loss_factor=float(cfg.loss_factor),
            path_loss_exponent=float(cfg.path_loss_exponent),
            min_distance_m=float(cfg.min_distance_m),
            max_distance_m=float(cfg.max_distance_m),
            mobility_step_m=float(cfg.mobility_step_m),
            rayleigh_fading=bool(cfg.rayleigh_fading),
            urllc_qos_weight=float(cfg.urllc_qos_weight),
        )

    @property
    def q_inv(self) -> float:
        """Q^{-1}(epsilon), the inverse Gaussian tail."""
        return NormalDist().inv_cdf(1.0 - self.error_prob)


# --- rate formulas (element-wise, public) ---------------------------------------------


def shannon_rate(snr: jax.Array, bandwidth: float | jax.Array) -> jax.Array:
    """eMBB rate (eq. rateu) of one sub-carrier, bit/s: ``bandwidth * log2(1 + snr)``.

    Computed with log1p: at the microwatt powers an eMBB user needs, snr ~ 1e-4, where
    float32 ``log2(1 + snr)`` loses three digits.
    """
    return bandwidth * jnp.log1p(snr) * LOG2_E


def fbl_rate(
    snr: jax.Array,
    bandwidth: float | jax.Array,
    blocklength: float | jax.Array,
    error_prob: float | jax.Array,
) -> jax.Array:
    """URLLC finite-blocklength rate (eqs. rated, V) of one sub-carrier, bit/s, clipped at 0.

    ``bandwidth * [log2(1+snr) - sqrt(V/blocklength) Q^{-1}(error_prob) log2(e)]`` with the
    channel dispersion V = 1 - (1+snr)^-2.
    """
    dispersion = snr * (2.0 + snr) / (1.0 + snr) ** 2  # = 1 - (1+snr)^-2, exact near 0
    q_inv = -jax.scipy.special.ndtri(jnp.asarray(error_prob, jnp.float32))
    penalty = jnp.sqrt(dispersion / blocklength) * q_inv * LOG2_E
    return jnp.maximum(bandwidth * (jnp.log1p(snr) * LOG2_E - penalty), 0.0)


# --- channel -----------------------------------------------------------------------------


@struct.dataclass
class ChannelState:
    """distance: (N,) metres; fading: (N, J) power gains |h|^2 (ones without fading)."""

    distance: jax.Array
    fading: jax.Array


def channel_gains(channel: ChannelState, params: NetworkParams) -> jax.Array:
    """g_{n,j} = h d_n^-3 |h_{n,j}|^2, shape (N, J)."""
    path = params.loss_factor * channel.distance ** (-params.path_loss_exponent)
    return path[:, None] * channel.fading


def _fading(key: jax.Array, params: NetworkParams) -> jax.Array:
    shape = (params.num_users, params.num_subcarriers)
    if not params.rayleigh_fading:
        return jnp.ones(shape, jnp.float32)
    return jax.random.exponential(key, shape, jnp.float32)  # |CN(0,1)|^2


def channel_reset(key: jax.Array, params: NetworkParams) -> ChannelState:
    """Every user uniform in [min_distance, max_distance]; URLLC users then stay put."""
    kd, kf = jax.random.split(key)
    distance = jax.random.uniform(
        kd, (params.num_users,), jnp.float32, params.min_distance_m, params.max_distance_m
    )
    return ChannelState(distance=distance, fading=_fading(kf, params))


def channel_step(channel: ChannelState, key: jax.Array, params: NetworkParams) -> ChannelState:
    """eMBB users take a Gaussian random-walk step, reflected into the distance bounds."""
    kd, kf = jax.random.split(key)
    lo, hi = params.min_distance_m, params.max_distance_m
    step = params.mobility_step_m * jax.random.normal(kd, (params.num_users,), jnp.float32)
    moves = jnp.arange(params.num_users) >= params.num_urllc
    d = channel.distance + jnp.where(moves, step, 0.0)
    span = hi - lo
    # Reflect at both walls: fold into [0, 2 span) then mirror the upper half.
    folded = jnp.mod(d - lo, 2.0 * span)
    d = lo + jnp.where(folded > span, 2.0 * span - folded, folded)
    return ChannelState(distance=d, fading=_fading(kf, params))


# --- the downlink of one step -----------------------------------------------------------


@struct.dataclass
class Downlink:
    """The outcome of one assignment and power decision.

    assignment: (J, N) 0/1 matrix a_{j,n}; user_rate: (N,) bit/s (URLLC: finite-blocklength,
    eMBB: Shannon); qos: (N,) s^N; tx_power: sum a p (W); total_power: P_total (W).
    """

    assignment: jax.Array
    user_rate: jax.Array
    qos: jax.Array
    tx_power: jax.Array
    total_power: jax.Array
    cap_exceeded: jax.Array


def assignment_matrix(assign: jax.Array, num_users: int) -> jax.Array:
    """(J,) user indices in [0, N] (N: unassigned) -> (J, N) one-hot a_{j,n}."""
    return jax.nn.one_hot(assign, num_users + 1, dtype=jnp.float32)[:, :num_users]


def downlink(
    assign: jax.Array,
    power: jax.Array,
    beta: jax.Array,
    gains: jax.Array,
    params: NetworkParams,
) -> Downlink:
    """Rates, QoS and BS power of assignment ``assign`` (J,) with powers ``power`` (J,) W.

    ``gains`` is (N, J). URLLC QoS holds trivially when beta = 0 (no packet to carry).
    """
    a = assignment_matrix(assign, params.num_users)  # (J, N)
    p = a * power[:, None]  # p_{j,n}
    snr = p * gains.T / params.noise_w
    embb = shannon_rate(snr, params.bandwidth)
    urllc = fbl_rate(snr, params.bandwidth, params.blocklength, params.error_prob)
    is_urllc = jnp.arange(params.num_users) < params.num_urllc
    user_rate = jnp.where(is_urllc, (a * urllc).sum(0), (a * embb).sum(0))
    urllc_ok = (user_rate >= params.urllc_rate_bps) | (beta == 0)
    embb_ok = user_rate >= params.embb_rate_bps
    qos = jnp.where(is_urllc, urllc_ok, embb_ok).astype(jnp.float32)
    tx = p.sum()
    return Downlink(
        assignment=a,
        user_rate=user_rate,
        qos=qos,
        tx_power=tx,
        total_power=params.constant_power_w + params.amplifier_inefficiency * tx,
        cap_exceeded=(tx >= params.max_power_w).astype(jnp.float32),
    )


def network_reward(
    link: Downlink, mu2: jax.Array, mu3: jax.Array, params: NetworkParams
) -> jax.Array:
    """R^1 (eq. reward_first): -mu2 past the power cap, else -P_total + mu3 sum_n w_n s^N_n,
    w_n = urllc_qos_weight for URLLC users and 1 for eMBB users (all 1 in the paper)."""
    is_urllc = jnp.arange(params.num_users) < params.num_urllc
    served = jnp.where(is_urllc, params.urllc_qos_weight, 1.0) * link.qos
    return jnp.where(link.cap_exceeded > 0, -mu2, -link.total_power + mu3 * served.sum())


def subcarrier_reward(qos: jax.Array, cap_exceeded: jax.Array, assign: jax.Array,
                      power: jax.Array, mu2: jax.Array, mu3: jax.Array, db_cost: float,
                      params: NetworkParams) -> jax.Array:
    """R^1 split over the sub-carriers, with power priced per dB (the power policy's credit).

    Sub-carrier j held by user n earns mu3 w_n s^N_n of its user, less ``db_cost`` per dB
    of its power above the action's floor; past the power cap every held sub-carrier
    shares -mu2; an unassigned one earns 0. R^1 itself prices watts, in which an eMBB
    user's microwatt and the URLLC user's milliwatt differ by 10^3 and both vanish beside
    the QoS terms; per dB every user's power need is priced alike.
    qos: (N,) s^N and cap_exceeded of the step's ``Downlink``; assign: (J,) in [0, N];
    power: (J,) W -> (J,)."""
    n = params.num_users
    is_urllc = jnp.arange(n) < params.num_urllc
    served = jnp.where(is_urllc, params.urllc_qos_weight, 1.0) * qos
    held = assign < n
    earned = mu3 * jnp.concatenate([served, jnp.zeros((1,), served.dtype)])[assign]
    db = 10.0 * jnp.log10(jnp.maximum(power, params.min_power_w) / params.min_power_w)
    share = -mu2 / jnp.maximum(held.sum(), 1)
    r = jnp.where(cap_exceeded > 0, share, earned - db_cost * db)
    return jnp.where(held, r, 0.0)


def urllc_delivered(link: Downlink, params: NetworkParams) -> jax.Array:
    """1.0 when every URLLC user's rate carries L_c within T_c (condition C6)."""
    ok = link.user_rate[: params.num_urllc] >= params.urllc_rate_bps
    return jnp.all(ok).astype(jnp.float32)


def power_from_unit(x: jax.Array, params: NetworkParams) -> jax.Array:
    """Maps x in [0, 1] onto [min_power_w, max_power_w] on a log (dBm) scale."""
    lo, hi = math.log(params.min_power_w), math.log(params.max_power_w)
    return jnp.exp(lo + jnp.clip(x, 0.0, 1.0) * (hi - lo))
