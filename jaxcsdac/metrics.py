"""Episode metrics and their aggregation: what training logs, evaluation reports and a grid
summarizes, computed in one place (the bottom floor, beside ``config``).

``episode_increments`` reads the fields of an ICPS env state (``info``, ``reward_base``,
``reward_first``) without importing the env, so that training and evaluation share it from
below. ``aggregate``, ``pareto_mask`` and ``pareto_rows`` are plain functions of rows and
arrays: the grid's per-weight summary and Definition 2's non-dominated set.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

# Per-episode sums kept for every env during training and every test episode.
EPISODE_FIELDS = ("control_return", "base_return", "network_return", "episode_length",
                  "updates", "delivered_updates", "violations", "tx_energy", "bs_energy",
                  "qos", "speed")
# Per-point test metrics aggregated over seeds in a grid's grid.csv.
GRID_METRICS = ("updates", "delivered_updates", "mean_power_w", "mean_bs_power_w",
                "violations", "control_return", "network_return", "qos_ratio",
                "episode_length", "urllc_power_w", "reference_power_w", "power_ratio",
                "embb_qos_ratio", "reference_embb_qos_ratio")


def episode_increments(state) -> dict:
    """What one step of an ICPS env state adds to each per-episode sum (works batched)."""
    info = state.info
    return {
        "control_return": info.control_reward,
        "base_return": state.reward_base,
        "network_return": state.reward_first,
        "episode_length": jnp.ones_like(info.beta),
        "updates": info.beta,
        "delivered_updates": info.delivered,
        "violations": (info.constraint > 0).astype(jnp.float32),
        "tx_energy": info.tx_power,
        "bs_energy": info.total_power,
        "qos": info.qos.mean(-1),
        "speed": info.speed,
    }


def episode_summary(sums: dict) -> dict:
    """Per-episode metrics from sums: totals, and per-step means for power and QoS."""
    n = jnp.maximum(sums["episode_length"], 1.0)
    out = {k: sums[k] for k in ("control_return", "base_return", "network_return",
                                 "episode_length", "updates", "delivered_updates",
                                 "violations")}
    out["mean_power_w"] = sums["tx_energy"] / n
    out["mean_bs_power_w"] = sums["bs_energy"] / n
    out["qos_ratio"] = sums["qos"] / n
    out["mean_speed"] = sums["speed"] / n  # the plant's mean forward speed, m/s
    return out


def pareto_mask(costs: np.ndarray) -> np.ndarray:
    """Definition 2 (Pareto optimality) for minimization: row i is kept unless some row j is
    no worse in every column and strictly better in one. Equal rows keep each other.
    costs: (n, m) -> bool (n,)."""
    costs = np.asarray(costs, np.float64)
    n = len(costs)
    keep = np.ones(n, bool)
    for i in range(n):
        no_worse = (costs <= costs[i]).all(axis=1)
        better = (costs < costs[i]).any(axis=1)
        keep[i] = not (no_worse & better).any()
    return keep


def weight_key(row: dict) -> tuple:
    """The weight triple (mu1, mu2, mu3) a grid row belongs to."""
    return (row["mu1"], row["mu2"], row["mu3"])


def aggregate(point_rows: list[dict]) -> list[dict]:
    """grid.csv rows: per weight triple, mean and std over seeds of each metric."""
    groups: dict[tuple, list[dict]] = {}
    for r in point_rows:
        groups.setdefault(weight_key(r), []).append(r)
    out = []
    for (mu1, mu2, mu3), rs in groups.items():
        row = {"mu1": mu1, "mu2": mu2, "mu3": mu3, "seeds": len(rs),
               "failed_episodes": sum(r["failed_episodes"] for r in rs),
               "diverged_seeds": sum(r["diverged"] is not None for r in rs)}
        for k in GRID_METRICS:
            vals = np.array([np.nan if r.get(k) is None else r[k] for r in rs], np.float64)
            row[f"{k}_mean"] = float(vals.mean())
            row[f"{k}_std"] = float(vals.std())
        out.append(row)
    return out


def pareto_rows(grid_rows: list[dict]) -> list[dict]:
    """The Pareto-optimal weight triples in (updates, radiated power), among those whose
    every seed trained without divergence and kept every test episode to full length."""
    ok = [r for r in grid_rows if r["failed_episodes"] == 0 and r["diverged_seeds"] == 0
          and math.isfinite(r["updates_mean"]) and math.isfinite(r["mean_power_w_mean"])]
    if not ok:
        return []
    costs = np.array([[r["updates_mean"], r["mean_power_w_mean"]] for r in ok])
    keep = pareto_mask(costs)
    front = [r for r, k in zip(ok, keep, strict=True) if k]
    return sorted(front, key=lambda r: (r["updates_mean"], r["mean_power_w_mean"]))
