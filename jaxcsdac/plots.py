"""Figures: learning curves, and the state, input, update and power traces of a test
episode (in kind with the paper's Figs. 4-12)."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

STATE_LABELS = {"cartpole": ["x (m)", "x_dot (m/s)", "theta (rad)", "theta_dot (rad/s)"]}


def save_figure(fig, path: str) -> None:
    """Lays out, writes (PNG, 110 dpi: every figure of the docs) and closes ``fig``."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def learning_curves(rows: list[dict], path: str, keys=None) -> None:
    keys = keys or ["return", "updates_per_episode", "power_w", "violations", "lambda",
                    "delivery_ratio"]
    keys = [k for k in keys if k in rows[0]]
    steps = np.array([r["env_steps"] for r in rows], float)
    fig, axes = plt.subplots(len(keys), 1, figsize=(7, 1.8 * len(keys)), sharex=True)
    for ax, k in zip(np.atleast_1d(axes), keys, strict=False):
        ax.plot(steps, [np.nan if r.get(k) is None else r[k] for r in rows])
        ax.set_ylabel(k, fontsize=8)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[-1].set_xlabel("environment steps")
    save_figure(fig, path)


def compare_curves(runs: dict[str, list[dict]], path: str, keys=None) -> None:
    """Learning curves of several runs side by side ({label: metrics rows}). The sign of
    ``contraction_e`` (the contraction form's decrease estimate, every form logs it) or of
    ``delta`` (the paper form's) says whether the decrease condition held (< 0)."""
    keys = keys or ["return", "violations", "updates_per_episode", "lambda",
                    "contraction_e", "delta"]
    fig, axes = plt.subplots(len(keys), 1, figsize=(7, 1.9 * len(keys)), sharex=True)
    for label, rows in runs.items():
        steps = np.array([r["env_steps"] for r in rows], float)
        for ax, k in zip(np.atleast_1d(axes), keys, strict=False):
            ax.plot(steps, [np.nan if r.get(k) is None else r[k] for r in rows], label=label)
            ax.set_ylabel(k, fontsize=8)
            ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=8)
    np.atleast_1d(axes)[-1].set_xlabel("environment steps")
    save_figure(fig, path)


def episode_figures(trace: dict, env, out_dir: str, episode: int = 0) -> None:
    """trace: per-step arrays (E, T, ...) from ``evaluate.run_episodes``."""
    alive = trace["alive"][episode] > 0
    t = np.arange(alive.sum()) * getattr(env.plant, "dt", getattr(env.plant.cfg, "tau", 1.0))
    obs = trace["plant_obs"][episode][alive]
    labels = STATE_LABELS.get(env.name, [f"s[{i}]" for i in range(obs.shape[-1])])
    shown = min(obs.shape[-1], 4 if env.name == "cartpole" else 6)
    fig, axes = plt.subplots(shown, 1, figsize=(7, 1.6 * shown), sharex=True)
    for i, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(t, obs[:, i])
        ax.set_ylabel(labels[i], fontsize=8)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[-1].set_xlabel("time (s)")
    fig.suptitle("state response")
    save_figure(fig, os.path.join(out_dir, "state_response.png"))

    u = trace["u_applied"][episode][alive]
    beta = trace["beta"][episode][alive]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 4), sharex=True)
    a1.step(t, u[:, 0] if u.ndim > 1 else u, where="post")
    a1.set_ylabel("applied u[0]")
    a1.grid(alpha=0.3)
    a2.vlines(t[beta > 0], 0, 1, lw=0.8)
    a2.set_ylabel("beta (updates)")
    a2.set_xlabel("time (s)")
    a2.set_title(f"{int(beta.sum())} updates", fontsize=9)
    save_figure(fig, os.path.join(out_dir, "input_and_updates.png"))

    fig, ax = plt.subplots(figsize=(7, 3))
    ax.semilogy(t, np.maximum(trace["tx_power"][episode][alive], 1e-12), label="sum a p")
    ax.semilogy(t, trace["total_power"][episode][alive], label="P_total (BS)")
    ax.set_ylabel("downlink power (W)")
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, os.path.join(out_dir, "downlink_power.png"))


def power_against_need(trace: dict, num_urllc: int, path: str) -> None:
    """The power each user was given against the least that meets its rate, against its
    distance: one point per (test episode, user), means over the steps where it needed
    service and held a sub-carrier. trace: ``evaluate.run_episodes``'s (E, T, N) arrays."""
    power = np.asarray(trace["user_power"], np.float64)
    need = np.asarray(trace["user_need"], np.float64)
    dist = np.asarray(trace["distance"], np.float64)
    m = (np.asarray(trace["alive"])[..., None] > 0) & (need > 0) & (power > 0)
    count = np.maximum(m.sum(1), 1)  # (E, N)
    has = m.sum(1) > 0

    def mean_over_steps(x):
        return (np.where(m, x, 0.0).sum(1) / count)[has]

    dbm = lambda w: 10.0 * np.log10(w) + 30.0  # noqa: E731
    d, p, q = mean_over_steps(dist), mean_over_steps(power), mean_over_steps(need)
    kind = np.broadcast_to(np.arange(power.shape[-1]) < num_urllc, has.shape)[has]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for sel, name, color in ((kind, "URLLC", "C3"), (~kind, "eMBB", "C0")):
        if sel.any():
            ax.scatter(d[sel], dbm(p[sel]), s=12, color=color, label=f"{name}: given")
            ax.scatter(d[sel], dbm(q[sel]), s=12, color=color, marker="x", alpha=0.6,
                       label=f"{name}: least that meets its rate")
    ax.set_xlabel("distance (m)")
    ax.set_ylabel("power on its sub-carrier (dBm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    save_figure(fig, path)


def recovery_figure(trace: dict, env, path: str, shown: int = 16) -> None:
    """The UUB recovery test's displaced episodes: C(s) after each step while alive, for
    the first ``shown`` episodes (C > 0: outside the bound). trace: per-step arrays
    (E, T, ...) from ``evaluate.run_episodes(..., displaced=True)``."""
    dt = getattr(env.plant, "dt", getattr(env.plant.cfg, "tau", 1.0))
    c, alive = trace["constraint"][:shown], trace["alive"][:shown] > 0
    fig, ax = plt.subplots(figsize=(7, 3))
    for e in range(len(c)):
        ax.plot(np.arange(alive[e].sum()) * dt, c[e][alive[e]], lw=0.8)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("C(s) (> 0: outside the bound)")
    ax.set_title(f"recovery from displaced starts ({len(c)} episodes)", fontsize=9)
    ax.grid(alpha=0.3)
    save_figure(fig, path)


def pareto_front(grid_rows: list[dict], front: list[dict], path: str) -> None:
    """Updates per episode against mean radiated power for every grid point (error bars:
    std over seeds; colour: the weight that varies most, log scale), the Pareto front
    joined, failed points hollow."""
    if not grid_rows:
        return
    varying = [k for k in ("mu1", "mu2", "mu3") if len({r[k] for r in grid_rows}) > 1]
    colour_key = varying[0] if varying else "mu1"
    c = np.array([max(r[colour_key], 1e-12) for r in grid_rows])
    x = np.array([r["updates_mean"] for r in grid_rows])
    y = np.array([r["mean_power_w_mean"] for r in grid_rows])
    ok = np.array([r["failed_episodes"] == 0 and r["diverged_seeds"] == 0 for r in grid_rows])
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    ax.errorbar(x, y, xerr=[r["updates_std"] for r in grid_rows],
                yerr=[r["mean_power_w_std"] for r in grid_rows], fmt="none", ecolor="0.7",
                lw=0.8, zorder=1)
    norm = matplotlib.colors.LogNorm(vmin=c.min(), vmax=max(c.max(), c.min() * 1.0001))
    sc = ax.scatter(x[ok], y[ok], c=c[ok], cmap="viridis", norm=norm, zorder=2,
                    label="no failed episode")
    if (~ok).any():
        ax.scatter(x[~ok], y[~ok], facecolors="none", edgecolors="tab:red", zorder=2,
                   label="failed episodes")
    if front:
        ax.plot([r["updates_mean"] for r in front], [r["mean_power_w_mean"] for r in front],
                "k--", lw=1, zorder=3, label="Pareto front")
    fig.colorbar(sc, ax=ax, label=colour_key)
    ax.set_xlabel("actuator updates per episode")
    ax.set_ylabel("mean radiated downlink power (W)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, path)


def power_qos_front(grid_rows: list[dict], path: str) -> None:
    """The downlink's trade-off over a grid: the eMBB QoS ratio against the mean radiated
    power for every weight triple (error bars: std over seeds; colour: the weight that
    varies most), with the minimum-power allocator's point on the same test steps (the
    mean of its per-point references) and the front of the points that no other beats in
    both."""
    rows = [r for r in grid_rows if np.isfinite(r.get("embb_qos_ratio_mean", np.nan))]
    if not rows:
        return
    varying = [k for k in ("mu3", "mu2", "mu1") if len({r[k] for r in rows}) > 1]
    colour_key = varying[0] if varying else "mu3"
    c = np.array([max(r[colour_key], 1e-12) for r in rows])
    x = np.array([r["mean_power_w_mean"] for r in rows])
    y = np.array([r["embb_qos_ratio_mean"] for r in rows])
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    ax.errorbar(x, y, xerr=[r["mean_power_w_std"] for r in rows],
                yerr=[r["embb_qos_ratio_std"] for r in rows], fmt="none", ecolor="0.7",
                lw=0.8, zorder=1)
    norm = matplotlib.colors.LogNorm(vmin=c.min(), vmax=max(c.max(), c.min() * 1.0001))
    sc = ax.scatter(x, y, c=c, cmap="viridis", norm=norm, zorder=2, label="CSDAC")
    labels: dict[tuple, list[str]] = {}  # points that coincide (mu2 below the cap) share one
    for r, xi, yi in zip(rows, x, y, strict=True):
        labels.setdefault((xi, yi), []).append(" ".join(f"{k}={r[k]:g}" for k in varying))
    for (xi, yi), names in labels.items():
        ax.annotate("; ".join(names), (xi, yi), fontsize=6, xytext=(4, -8),
                    textcoords="offset points")
    order = np.argsort(x)
    best = np.maximum.accumulate(y[order])
    keep = np.r_[True, best[1:] > best[:-1]]
    ax.step(x[order][keep], best[keep], "k--", where="post", lw=1, zorder=3, label="front")
    ref_x = np.mean([r["reference_power_w_mean"] for r in rows])
    ref_y = np.mean([r["reference_embb_qos_ratio_mean"] for r in rows])
    ax.scatter([ref_x], [ref_y], marker="*", s=160, color="tab:red", zorder=4,
               label="minimum-power allocator")
    fig.colorbar(sc, ax=ax, label=colour_key)
    ax.set_xscale("log")
    ax.set_xlabel("mean radiated downlink power (W)")
    ax.set_ylabel("eMBB QoS ratio")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    save_figure(fig, path)


def method_bars(methods: dict[str, dict], keys, path: str) -> None:
    """One panel per metric in ``keys``, one bar (mean, std as error bar) per method;
    methods: {label: {metric: {"mean", "std"}}}."""
    labels = list(methods)
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.4))
    for ax, k in zip(np.atleast_1d(axes), keys, strict=True):
        ax.bar(range(len(labels)), [methods[n][k]["mean"] for n in labels],
               yerr=[methods[n][k]["std"] for n in labels], capsize=3, color="tab:blue")
        ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right", fontsize=8)
        ax.set_title(k, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    save_figure(fig, path)
