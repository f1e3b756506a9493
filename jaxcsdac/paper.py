"""The paper's experiments (Section IV) in one command, on the same envs and test protocol:

    python -m jaxcsdac.paper [out=runs/paper] [seeds=3] [parts=[cartpole,ant]] [readme=docs/PAGE.md]

Cart-pole: CSDAC, the periodic (time-triggered) baseline, and the model-based disjoint design
(LQR + Luo's event trigger + minimum-power allocation). Ant: CSDAC, the same trainer with the
Lyapunov term off (lambda = 0), and Brax's SAC. CSDAC and periodic train their seeds as one
vmapped grid (``jaxcsdac.train.grid``); every method is tested on the same ``episodes`` x 300
steps, and on as many displaced episodes of the UUB recovery test (Definition 3; each
method's ``recovery`` entry, from ``evaluate.recovery_summary``). Writes
``OUT/paper_results.json``, ``OUT/paper_results.md`` and figures under
``OUT/figures``; with ``readme=docs/PAGE.md`` the table goes into that page's
``results:BLOCK`` block.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time

import jax
import numpy as np

from jaxcsdac import plots
from jaxcsdac.baselines import run_model_based_episodes
from jaxcsdac.cli import parse_overrides, run_cli
from jaxcsdac.config import ConfigError, check_positive_int, check_range, check_type
from jaxcsdac.envs import make_env
from jaxcsdac.evaluate import (
    EVAL_SEED,
    RECOVERY_SEED,
    agent_policy,
    pool_recovery,
    recovery_summary,
    run_episodes,
    run_recovery,
    summarize,
)
from jaxcsdac.report import check_block, figure_home, write_block
from jaxcsdac.sweep import grid_run
from jaxcsdac.train.grid import GridConfig, load_grid_point, point_metrics
from jaxcsdac.train.run import env_defaults, resolve_config
from jaxcsdac.train.run_folder import RunFolder

TABLE_METRICS = ("updates", "delivered_updates", "mean_power_w", "mean_bs_power_w",
                 "violations", "episode_length", "control_return", "network_return",
                 "qos_ratio", "reference_power_w", "embb_qos_ratio", "reference_embb_qos_ratio")
# Section IV: the paper's headline numbers (reproduced in kind, not to the digit).
PAPER = {
    "cartpole": {"csdac_updates": 46, "model_based_updates": 102,
                 "update_reduction": 0.55, "power_reduction": 0.64},
    "ant": {"csdac_violations": "about zero", "sac_violations": "violates"},
}
PARTS = ("cartpole", "ant")


@dataclasses.dataclass(frozen=True)
class PaperConfig:
    """Budgets of every experiment (env steps per training seed)."""

    out: str = "runs/paper"
    seeds: int = 3  # cart-pole training seeds (CSDAC, periodic)
    ant_seeds: int = 2  # Ant training seeds (CSDAC, lambda = 0)
    episodes: int = 50
    # conf/cartpole.yaml's budget, read from it: one place for the default
    cartpole_steps: int = dataclasses.field(
        default_factory=lambda: env_defaults("cartpole")["total_env_steps"])
    ant_steps: int = 1_000_000
    sac_steps: int = 200_000
    sac_seeds: int = 1
    sigma: float = 0.2  # the event trigger's threshold of the model-based baseline
    # cart-pole: also train the Lyapunov ablations (lambda = 0; the paper's literal form)
    ablations: bool = True
    parts: tuple[str, ...] = PARTS
    readme: str | None = None
    block: str = "paper"  # the page's block (``results:BLOCK``) and its figures' prefix
    resume: bool = False
    # Train-config overrides for every training (``train.num_envs=64``): e.g. a faster run.
    train: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        check_type("out", self.out, str)
        for k in ("seeds", "ant_seeds", "episodes", "cartpole_steps", "ant_steps",
                  "sac_steps", "sac_seeds"):
            check_positive_int(k, getattr(self, k))
        check_range("sigma", self.sigma, 0.0, None, low_open=True)
        check_type("resume", self.resume, bool)
        check_type("ablations", self.ablations, bool)
        check_type("block", self.block, str)
        if not self.block or not all(c.isalnum() or c in "-_" for c in self.block):
            raise ConfigError(f"block: expected letters, digits, '-' or '_', got {self.block!r}")
        if self.readme is not None:
            check_type("readme", self.readme, str)
        for k in ("env", "run_dir", "resume", "total_env_steps", "eval_episodes"):
            if k in self.train:
                raise ConfigError(f"train.{k}: set by the paper command itself")
        if not isinstance(self.parts, tuple) or not self.parts:
            raise ConfigError(f"parts: expected a non-empty list of {list(PARTS)}")
        for p in self.parts:
            if p not in PARTS:
                raise ConfigError(f"parts: unknown part {p!r}; known: {', '.join(PARTS)}")

    @classmethod
    def from_flat(cls, flat: dict) -> PaperConfig:
        known = {f.name for f in dataclasses.fields(cls)} - {"train"}
        train = {k[len("train."):]: v for k, v in flat.items() if k.startswith("train.")}
        flat = {k: v for k, v in flat.items() if not k.startswith("train.")}
        for k in flat:
            if k not in known:
                raise ConfigError(f"unknown paper key {k!r}; known: {', '.join(sorted(known))}")
        if "parts" in flat:
            v = flat["parts"]
            flat = {**flat, "parts": tuple(v) if isinstance(v, list) else (v,)}
        return cls(**flat, train=train)


def _stats(values) -> dict:
    v = np.asarray([np.nan if x is None else x for x in values], np.float64)
    return {"mean": float(np.nanmean(v)), "std": float(np.nanstd(v)), "n": int(len(v))}


def _from_seed_rows(rows: list[dict], episodes: int) -> dict:
    """A method's entry from per-seed evaluation rows (each the mean over its episodes)."""
    out = {k: _stats([r[k] for r in rows]) for k in TABLE_METRICS}
    out["failed_episodes"] = int(sum(r["failed_episodes"] for r in rows))
    out["test_episodes"] = int(episodes * len(rows))
    out["over"] = "training seeds"
    out["final_lambda"] = _stats([r.get("final_lambda") for r in rows])
    out["power_ratio"] = _stats([r.get("power_ratio") for r in rows])
    out["recovery"] = pool_recovery([r.get("recovery") for r in rows])
    return out


def _from_summary(summaries: list[dict]) -> dict:
    """A method's entry from eval.json summaries: over seeds if several, else episodes."""
    if len(summaries) == 1:
        s = summaries[0]
        out = {k: {"mean": s["mean"][k], "std": s["std"][k], "n": s["episodes"]}
               for k in TABLE_METRICS}
        out["over"] = "test episodes"
        # a ratio of sums over the episodes: no spread over episodes to report
        out["power_ratio"] = {"mean": s.get("power_ratio"), "std": None, "n": 1}
    else:
        out = {k: _stats([s["mean"][k] for s in summaries]) for k in TABLE_METRICS}
        out["over"] = "training seeds"
        out["power_ratio"] = _stats([s.get("power_ratio") for s in summaries])
    out["failed_episodes"] = int(sum(s["episodes"] - s["full_length_episodes"]
                                     for s in summaries))
    out["test_episodes"] = int(sum(s["episodes"] for s in summaries))
    out["recovery"] = pool_recovery([s.get("recovery") for s in summaries])
    return out


def _train_seeds(cfg: PaperConfig, name: str, overrides: dict,
                 seeds: int) -> tuple[dict, str]:
    run_dir = os.path.join(cfg.out, name)
    tcfg = resolve_config({**overrides, **cfg.train, "run_dir": run_dir,
                           "eval_episodes": cfg.episodes,
                           "resume": cfg.resume and os.path.exists(run_dir)})
    out = grid_run(tcfg, GridConfig(seeds=seeds))
    entry = _from_seed_rows(out["points"], cfg.episodes)
    entry["train_wall_s"] = out["wall_s"]
    entry["env_steps_per_seed"] = tcfg.num_iterations * tcfg.steps_per_iteration
    return entry, run_dir


def _point_figures(run_dir: str) -> None:
    """The test-episode figures (Figs. 4-12 in kind) of a grid run's first seed."""
    trainer, ts, _ = load_grid_point(run_dir, 0)
    _, trace = run_episodes(trainer.env, agent_policy(trainer, ts),
                            jax.random.PRNGKey(EVAL_SEED), 4, trainer.default_hparams())
    plots.episode_figures(jax.tree.map(np.asarray, trace), trainer.env,
                          RunFolder(run_dir).figures())


def run_cartpole(cfg: PaperConfig) -> dict:
    res = {}
    common = {"env": "cartpole", "total_env_steps": cfg.cartpole_steps}
    res["csdac"], csdac_dir = _train_seeds(cfg, "cartpole-csdac", common, cfg.seeds)
    _point_figures(csdac_dir)
    if cfg.ablations:  # the same seeds with the stability term off, and in the paper's form
        res["csdac_lambda0"], _ = _train_seeds(cfg, "cartpole-lambda0",
                                               {**common, "lyapunov": False}, cfg.seeds)
        res["csdac_paper_form"], _ = _train_seeds(
            cfg, "cartpole-paper-form", {**common, "lyapunov_form": "paper"}, cfg.seeds)
    res["periodic"], periodic_dir = _train_seeds(cfg, "cartpole-periodic",
                                                 {**common, "periodic": True}, cfg.seeds)
    # the env and reward weights the CSDAC runs trained with (the trainer owns mu1..mu3)
    tcfg = resolve_config({**common, **cfg.train})
    env, weights = make_env("cartpole", **tcfg.env_kwargs), tcfg.weights
    t0 = time.perf_counter()
    per, trace = run_model_based_episodes(env, jax.random.PRNGKey(EVAL_SEED), cfg.episodes,
                                          cfg.sigma, weights=weights)
    summary = summarize(per, env.episode_length)
    # the UUB recovery test, the same displaced episodes and summary as every method's
    per_rec, _ = run_model_based_episodes(env, jax.random.PRNGKey(RECOVERY_SEED),
                                          cfg.episodes, cfg.sigma, weights=weights,
                                          displaced=True)
    summary["recovery"] = recovery_summary(jax.tree.map(np.asarray, per_rec),
                                           env.episode_length)
    res["model_based"] = _from_summary([summary])
    res["model_based"]["sigma"] = cfg.sigma
    res["model_based"]["eval_wall_s"] = time.perf_counter() - t0
    plots.episode_figures(jax.tree.map(np.asarray, trace), env,
                          RunFolder(os.path.join(cfg.out, "cartpole-model-based")).figures())
    c, m = res["csdac"], res["model_based"]
    res["margins_vs_model_based"] = {
        "update_reduction": 1 - c["updates"]["mean"] / m["updates"]["mean"],
        "radiated_power_reduction": 1 - c["mean_power_w"]["mean"] / m["mean_power_w"]["mean"],
        "bs_power_reduction": 1 - c["mean_bs_power_w"]["mean"] / m["mean_bs_power_w"]["mean"],
        "csdac_failed_episodes": c["failed_episodes"],
    }
    return res


def run_ant(cfg: PaperConfig) -> dict:
    # lazy: Brax's SAC (slow to import) stays off the cart-pole path
    from jaxcsdac.baselines.sac import SACConfig, evaluate_sac, sac_policy, train_sac

    res = {}
    common = {"env": "ant", "total_env_steps": cfg.ant_steps}
    res["csdac"], csdac_dir = _train_seeds(cfg, "ant-csdac", common, cfg.ant_seeds)
    _point_figures(csdac_dir)
    res["csdac_lambda0"], _ = _train_seeds(cfg, "ant-lambda0", {**common, "lyapunov": False},
                                           cfg.ant_seeds)
    # SAC sees the env the CSDAC runs saw (``train.speed_limit=...`` included), and
    # their reward weights: the trainer's (mu1..mu3 have one owner)
    tcfg = resolve_config({**common, **cfg.train})
    env, weights = make_env("ant", **tcfg.env_kwargs), tcfg.weights
    summaries, walls = [], []
    for s in range(cfg.sac_seeds):
        run_dir = os.path.join(cfg.out, f"ant-sac-seed{s}")
        saved = RunFolder(run_dir).eval
        if cfg.resume and os.path.exists(saved):
            with open(saved) as f:
                summaries.append(json.load(f))
            continue
        make_policy, params, metrics = train_sac(
            env, weights, SACConfig(num_timesteps=cfg.sac_steps, seed=s))
        walls.append(metrics["sac/wall_s"])
        summary = evaluate_sac(env, make_policy, params, weights, cfg.episodes)
        summary["recovery"], _ = run_recovery(env, sac_policy(env, make_policy, params),
                                              cfg.episodes, weights)
        os.makedirs(run_dir, exist_ok=True)
        with open(saved, "w") as f:
            json.dump(summary, f, indent=1)
        summaries.append(summary)
    res["speed_limit"] = float(env.plant.cfg.speed_limit)
    res["sac"] = _from_summary(summaries)
    res["sac"]["env_steps_per_seed"] = cfg.sac_steps
    res["sac"]["train_wall_s"] = float(sum(walls)) if walls else None
    return res


# --- the table and figures ---
LABELS = {"csdac": "CSDAC", "csdac_lambda0": "CSDAC, lambda = 0",
          "csdac_paper_form": "CSDAC, the paper's Lyapunov form",
          "periodic": "periodic (beta = 1)", "model_based": "model-based disjoint",
          "sac": "SAC (Brax)"}
COLUMNS = (("updates", "updates", "{:.1f}"), ("delivered_updates", "delivered", "{:.1f}"),
           ("mean_power_w", "radiated power (W)", "{:.3g}"),
           ("mean_bs_power_w", "BS power (W)", "{:.4g}"),
           ("violations", "violations", "{:.1f}"), ("episode_length", "length", "{:.0f}"),
           ("control_return", "control return", "{:.1f}"), ("qos_ratio", "QoS", "{:.2f}"),
           ("power_ratio", "power / allocator's", "{:.2f}"))


def _cell(stat: dict | None, fmt: str) -> str:
    """'mean ± std'; 'mean' where there is no spread; '—' where there is no value (a
    method without the downlink audit, or no power to compare: SAC's entry)."""
    if not stat or stat.get("mean") is None or not np.isfinite(stat["mean"]):
        return "—"
    if stat.get("std") is None:
        return fmt.format(stat["mean"])
    return f"{fmt.format(stat['mean'])} ± {fmt.format(stat['std'])}"


def _change(reduction: float, fewer: str, more: str) -> str:
    """1 - new/old as words: 0.55 -> '55% fewer'; -63 -> '64x more'; -0.05 -> '5.0% more'."""
    if reduction >= 0:
        return f"{100 * reduction:.0f}% {fewer}"
    ratio = 1 - reduction
    return f"{ratio:.1f}x {more}" if ratio >= 2 else f"{100 * -reduction:.1f}% {more}"


def recovery_markdown(res: dict) -> list[str]:
    """One part's UUB recovery table (Definition 3), a row per method ("—": not tested);
    no lines if no method has the test."""
    names = [n for n in LABELS if n in res]
    if not any(res[n].get("recovery") for n in names):
        return []
    lines = ["UUB recovery test (Definition 3): test episodes that start displaced outside "
             "the bound; recovery steps: until the plant re-enters it for good (over the "
             "recovered episodes; means over all displaced episodes).", "",
             "| method | recovered | failed | max recovery steps | mean recovery steps | "
             "updates | radiated power (W) |", "|---" * 7 + "|"]
    for n in names:
        r = res[n].get("recovery")
        if not r:
            lines.append(f"| {LABELS[n]} | — | — | — | — | — | — |")
            continue
        mx, mean = r["max_recovery_steps"], r["mean_recovery_steps"]
        lines.append(f"| {LABELS[n]} | {r['recovered']}/{r['episodes']} | {r['failed']} | "
                     f"{'—' if mx is None else mx} | "
                     f"{'—' if mean is None else f'{mean:.1f}'} | "
                     f"{r['mean']['updates']:.1f} | {r['mean']['mean_power_w']:.3g} |")
    return [*lines, ""]


def markdown(results: dict) -> str:
    lines = []
    for part, title in (("cartpole", "Cart-pole"), ("ant", "Ant")):
        if part not in results:
            continue
        res = results[part]
        if "speed_limit" in res:
            title += f", speed limit {res['speed_limit']:g} m/s"
        lines += [f"**{title}** (per 300-step test episode; mean ± std over training "
                  "seeds, or over test episodes where the budget says so)", "",
                  "| method | " + " | ".join(c[1] for c in COLUMNS) +
                  " | failed episodes | budget |",
                  "|---" * (len(COLUMNS) + 3) + "|"]
        for name, label in LABELS.items():
            if name not in res:
                continue
            e = res[name]
            cells = [_cell(e.get(k), fmt) for k, _, fmt in COLUMNS]
            budget = (f"{e['env_steps_per_seed']:,} steps x {e[COLUMNS[0][0]]['n']} seeds"
                      if "env_steps_per_seed" in e and e["over"] == "training seeds" else
                      f"{e['env_steps_per_seed']:,} steps, 1 seed (± over episodes)"
                      if "env_steps_per_seed" in e else
                      f"no training, sigma {e.get('sigma')} (± over episodes)")
            lines.append(f"| {label} | " + " | ".join(cells) +
                         f" | {e['failed_episodes']}/{e['test_episodes']} | {budget} |")
        lines.append("")
        lines += recovery_markdown(res)
        if part == "cartpole" and "margins_vs_model_based" in res:
            mg, pp = res["margins_vs_model_based"], PAPER["cartpole"]
            lines.append(
                f"CSDAC against the model-based design: "
                f"**{_change(mg['update_reduction'], 'fewer', 'more')} updates** (paper: "
                f"{100 * pp['update_reduction']:.0f}% fewer, {pp['csdac_updates']} vs "
                f"{pp['model_based_updates']}), "
                f"**{_change(mg['radiated_power_reduction'], 'less', 'more')} radiated "
                f"power** and {_change(mg['bs_power_reduction'], 'less', 'more')} BS power "
                f"(paper: {100 * pp['power_reduction']:.0f}% less downlink power); CSDAC "
                f"failed episodes: {mg['csdac_failed_episodes']}.")
            ratio = res["csdac"].get("power_ratio", {}).get("mean")
            if ratio is not None:
                lines.append(
                    f"On its own test steps (its own trigger, the same channels) CSDAC's "
                    f"downlink radiates **{ratio:.2f}x** the minimum-power allocator's power "
                    f"(mean over seeds; the model-based design: "
                    f"{_cell(res['model_based'].get('power_ratio'), '{:.2f}')}x, its margin "
                    f"for float32 rounding).")
            lines.append("")
        if part == "ant":
            lines.append("Paper: CSDAC about zero violations of the speed constraint; SAC "
                         "violates it.")
            lines.append("")
    return "\n".join(lines).rstrip()


FIGURES = ("cartpole_methods.png", "ant_methods.png", "ant_learning_curves.png")


def figures(results: dict, out: str) -> None:
    figs = RunFolder(out).figures()
    for part, keys in (("cartpole", ("updates", "mean_power_w", "mean_bs_power_w")),
                       ("ant", ("violations", "control_return", "episode_length"))):
        if part in results:
            res = results[part]
            names = [n for n in LABELS if n in res]
            plots.method_bars({LABELS[n]: res[n] for n in names}, keys,
                              os.path.join(figs, f"{part}_methods.png"))
    if "ant" in results:
        curves = {}
        for label, name in (("CSDAC", "ant-csdac"), ("lambda = 0", "ant-lambda0")):
            if os.path.exists(RunFolder(os.path.join(out, name)).timing):
                curves[label] = point_metrics(os.path.join(out, name), 0)
        if curves:
            plots.compare_curves(curves, os.path.join(figs, "ant_learning_curves.png"),
                                 keys=["return", "violations", "episode_length", "lambda"])


def run_paper(cfg: PaperConfig) -> dict:
    for part in cfg.parts:  # every train override checked before anything compiles
        resolve_config({"env": part, **cfg.train})
    os.makedirs(cfg.out, exist_ok=True)
    path = os.path.join(cfg.out, "paper_results.json")
    results: dict = {}
    if cfg.resume and os.path.exists(path):
        with open(path) as f:
            results = json.load(f)
    t0 = time.perf_counter()
    for part, fn in (("cartpole", run_cartpole), ("ant", run_ant)):
        if part in cfg.parts and not (cfg.resume and part in results):
            results[part] = fn(cfg)
            results["config"] = dataclasses.asdict(cfg)
            results["paper"] = PAPER
            with open(path + ".tmp", "w") as f:  # after each part: a kill loses one part
                json.dump(results, f, indent=1)
            os.replace(path + ".tmp", path)
    results.setdefault("wall_s", {})
    results["wall_s"]["last_call"] = time.perf_counter() - t0
    with open(path, "w") as f:
        json.dump(results, f, indent=1)
    md = markdown(results)
    with open(os.path.join(cfg.out, "paper_results.md"), "w") as f:
        f.write(md + "\n")
    figures(results, cfg.out)
    if cfg.readme:
        write_block(cfg.readme, cfg.block, md)
        docs, _ = figure_home(cfg.readme)
        for name in FIGURES:  # the figures the page shows, as docs/BLOCK_NAME.png
            src = RunFolder(cfg.out).figure(name, create=False)
            if os.path.isdir(docs) and os.path.exists(src):
                shutil.copy(src, os.path.join(docs, f"{cfg.block}_{name}"))
    return results


def main(argv: list[str]) -> int:
    cfg = PaperConfig.from_flat(parse_overrides(argv))
    if cfg.readme:
        check_block(cfg.readme, cfg.block)  # before hours of training, not after
    results = run_paper(cfg)
    print(markdown(results))
    print(f"written: {os.path.join(cfg.out, 'paper_results.json')}", file=sys.stderr)
    return 0


def entry() -> None:
    raise SystemExit(run_cli(main))


if __name__ == "__main__":
    entry()
