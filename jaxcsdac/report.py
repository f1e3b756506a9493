"""Writes a run's results into a Markdown page (``docs/*.md``) between markers, so that the
docs' tables come from the command shown beside them, never typed by hand.

``python -m jaxcsdac.report PAGE.md NAME SOURCE`` replaces the text between
``<!-- BEGIN results:NAME -->`` and ``<!-- END results:NAME -->`` with SOURCE's table (a run
folder's eval.json, a grid run folder's grid.csv, or a benchmark's Markdown file);
``python -m jaxcsdac.report compare OUT.png LABEL=RUN_DIR ... [keys=[METRIC,...]]`` draws their
learning curves side by side (the default panels, or the training-log metrics named);
``python -m jaxcsdac.report table PAGE.md NAME LABEL=RUN_DIR ...`` writes one row per run
(single or grid; RUN_DIR,RUN_DIR,... pools folders of one config as one row's seeds) into
block NAME; ``... power PAGE.md NAME LABEL=RUN_DIR ...`` the same with
the downlink's columns (power against the allocator's); ``python -m jaxcsdac.report keys
docs/config.md`` writes the table of config keys.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import platform
import shutil
import statistics
import sys

from jaxcsdac import plots
from jaxcsdac.agents.csdac import AgentConfig
from jaxcsdac.cli import parse_overrides
from jaxcsdac.config import INT32_MAX, INT32_MIN, ConfigError, describe_field, field_specs
from jaxcsdac.envs import env_configs, plant_config_class
from jaxcsdac.envs.icps import ICPSConfig
from jaxcsdac.envs.ofdma import NetworkConfig
from jaxcsdac.evaluate import EVAL_METRICS, format_recovery, pool_recovery
from jaxcsdac.metrics import weight_key
from jaxcsdac.train.config import TrainConfig
from jaxcsdac.train.grid import point_metrics
from jaxcsdac.train.records import read_metrics
from jaxcsdac.train.run import load_config, resolve_config
from jaxcsdac.train.run_folder import RunFolder


def results_markdown(run_dir: str) -> str:
    folder = RunFolder(run_dir)
    ev = folder.read_json(folder.eval)
    timing = folder.read_json(folder.timing) if os.path.exists(folder.timing) else {}
    lines = [f"| metric (per test episode, {ev['episodes']} episodes) | mean | std |",
             "|---|---|---|"]
    for k in EVAL_METRICS:
        if k in ev["mean"]:  # a run evaluated before a metric existed lacks it
            lines.append(f"| {k} | {ev['mean'][k]:.4g} | {ev['std'][k]:.4g} |")
    lines.append("")
    ratio = ev["delivery_ratio"]
    delivered = "n/a (no update sent)" if ratio is None else f"{100 * ratio:.2f}%"
    lines.append(f"Episodes with the pole/torso up for the full length: "
                 f"**{ev['full_length_episodes']}/{ev['episodes']}**; updates delivered: "
                 f"**{delivered}** (every update delivered in "
                 f"{ev['episodes_all_delivered']}/{ev['episodes']} episodes).")
    if ev.get("power_ratio") is not None:
        margins = ", ".join(f"{kind} {ev[key]:.1f} dB" for kind, key in
                            (("URLLC", "urllc_margin_db"), ("eMBB", "embb_margin_db"))
                            if ev.get(key) is not None)
        lines.append(f"Radiated power: **{ev['power_ratio']:.2f}x** the minimum-power "
                     f"allocator's on the same test steps (mean margin over the least power "
                     f"that meets each rate: {margins}).")
    if ev.get("recovery"):
        lines.append(format_recovery(ev["recovery"]) + " (the paper's Definition 3).")
    if timing:
        # training, and (when the train CLI wrote it) the evaluation that followed it
        wall = timing["train_run_wall_s"] + timing.get("eval_wall_s", 0.0)
        cpu = f"{timing['cpu']}, " if timing.get("cpu") else ""
        lines.append(f"Wall time of the whole command (compile, training, evaluation, "
                     f"figures): **{wall:.0f} s** on "
                     f"{os.cpu_count()} CPU cores ({cpu}{platform.machine()}, "
                     f"{timing['backend']}, {timing['devices']} device(s)).")
    return "\n".join(lines)


def config_keys_markdown(env: str = "cartpole") -> str:
    """Every ``key=value`` key of the training CLI: where it lives, its type, the values it
    accepts (the same ``Spec`` that ``check_fields`` enforces) and its default."""
    groups = [("trainer", TrainConfig), ("agent", AgentConfig), ("env", ICPSConfig),
              ("downlink", NetworkConfig), ("cartpole", plant_config_class("cartpole")),
              ("ant", plant_config_class("ant"))]
    seen: set[str] = set()
    lines = ["| key | group | type | allowed | default |", "|---|---|---|---|---|"]
    for group, cls in groups:
        specs = field_specs(cls)
        for f in dataclasses.fields(cls):
            if f.name in seen or f.name in ("agent", "env_config"):
                continue
            seen.add(f.name)
            kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", f.type)
            kind = str(kind).replace("|", "\\|")
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            allowed = describe_field(f, specs[f.name])
            lines.append(f"| `{f.name}` | {group} | {kind} | {allowed} | `{default!r}` |")
    lines.append("")
    lines.append(f"Every float must be finite and every integer must fit in int32 "
                 f"([{INT32_MIN}, {INT32_MAX}]); a key of a group `ant` or `cartpole` "
                 f"exists only with that `env`.")
    return "\n".join(lines)


def figure_home(page: str) -> tuple[str, str]:
    """Where a page's figures go and how it links them: beside a page inside ``docs/``,
    else in the ``docs/`` beside it. Returns (folder, link prefix)."""
    here = os.path.dirname(os.path.abspath(page))
    if os.path.basename(here) == "docs":
        return here, ""
    return os.path.join(here, "docs"), "docs/"


def grid_markdown(run_dir: str, page: str, name: str = "grid") -> str:
    """A grid run's table (mean ± std over seeds per weight triple, Pareto-optimal rows in
    bold) and its front figure, copied where ``page`` keeps its figures as
    ``NAME_pareto_front.png``; for a grid whose points were tested with the downlink audit,
    also the downlink's table and its power-QoS front (``NAME_power_qos_front.png``)."""
    folder = RunFolder(run_dir)
    with open(folder.grid_csv) as f:
        rows = list(csv.DictReader(f))
    with open(folder.pareto_csv) as f:
        front = {weight_key(r) for r in csv.DictReader(f)}
    grid = folder.read_yaml(folder.grid_config)
    cfg = folder.read_yaml(folder.config)
    timing = folder.read_json(folder.timing)
    axes = " ".join(f"grid.{k}={json.dumps(grid[k]).replace(' ', '')}"
                    for k in ("mu1", "mu2", "mu3") if grid[k])
    lines = [f"`python -m jaxcsdac.train env={cfg['env']} total_env_steps="
             f"{cfg['total_env_steps']} {axes} grid.seeds={grid['seeds']} "
             f"run_dir={run_dir}`: {timing['points']} training runs in "
             f"**{timing['grid_run_wall_s']:.0f} s** (batches of {timing['batch_size']} "
             f"points, {timing['devices']} device(s), {os.cpu_count()} CPU cores"
             + (f", {timing['cpu']}" if timing.get("cpu") else "") + "). "
             f"Mean ± std over seeds of the {cfg['eval_episodes']}-episode test means; "
             "**bold**: Pareto-optimal.",
             "", "| mu1 | mu2 | mu3 | updates | radiated power (W) | BS power (W) | "
             "violations | control return | failed episodes |", "|---" * 9 + "|"]

    def pm(r, k, fmt):
        return f"{fmt.format(float(r[k + '_mean']))} ± {fmt.format(float(r[k + '_std']))}"

    for r in rows:
        on = weight_key(r) in front
        b = "**" if on else ""
        lines.append(f"| {b}{float(r['mu1']):.3g}{b} | {float(r['mu2']):.3g} | "
                     f"{float(r['mu3']):.3g} | {b}{pm(r, 'updates', '{:.1f}')}{b} | "
                     f"{b}{pm(r, 'mean_power_w', '{:.3g}')}{b} | "
                     f"{pm(r, 'mean_bs_power_w', '{:.4g}')} | {pm(r, 'violations', '{:.1f}')} "
                     f"| {pm(r, 'control_return', '{:.1f}')} | {r['failed_episodes']} |")
    docs, link = figure_home(page)
    fig = folder.figure("pareto_front.png", create=False)
    if os.path.isdir(docs) and os.path.exists(fig):
        shutil.copy(fig, os.path.join(docs, f"{name}_pareto_front.png"))
        lines += ["", f"![Pareto front of the grid]({link}{name}_pareto_front.png)"]
    if all(_finite(r.get("power_ratio_mean")) for r in rows):
        lines += ["", *_grid_power_lines(rows, pm)]
        if os.path.isdir(docs):  # drawn from grid.csv, as the run's own figure is
            numeric = [{k: _number(v) for k, v in r.items()} for r in rows]
            plots.power_qos_front(numeric, os.path.join(docs, f"{name}_power_qos_front.png"))
            lines += ["", f"![power-QoS front of the grid]({link}{name}_power_qos_front.png)"]
    return "\n".join(lines)


def _number(v):
    """A grid.csv cell as a float where it is one."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return v


def _finite(v) -> bool:
    number = _number(v)
    return isinstance(number, float) and math.isfinite(number)


def _grid_power_lines(rows: list[dict], pm) -> list[str]:
    """The downlink per weight triple: radiated power, the allocator's on the same test
    steps and their ratio, the eMBB QoS ratio beside the allocator's, delivered updates."""
    lines = ["| mu1 | mu2 | mu3 | radiated power (W) | allocator, same steps (W) | ratio | "
             "eMBB QoS | allocator's eMBB QoS | delivered / updates |", "|---" * 9 + "|"]
    for r in rows:
        delivered = float(r["delivered_updates_mean"]) / max(float(r["updates_mean"]), 1e-12)
        lines.append(f"| {float(r['mu1']):.3g} | {float(r['mu2']):.3g} | {float(r['mu3']):.3g}"
                     f" | {pm(r, 'mean_power_w', '{:.3g}')} | "
                     f"{pm(r, 'reference_power_w', '{:.3g}')} | {pm(r, 'power_ratio', '{:.2f}')}"
                     f" | {pm(r, 'embb_qos_ratio', '{:.4f}')} | "
                     f"{pm(r, 'reference_embb_qos_ratio', '{:.4f}')} | {delivered:.4f} |")
    return lines


# Keys that say where and how a run ran, not what it trained: left out of "overrides".
_NOT_OVERRIDES = {"run_dir", "resume", "progress", "eval_episodes", "total_env_steps", "seed",
                  "log_every", "checkpoint_every", "keep_checkpoints"}


def run_overrides(run_dir: str) -> dict:
    """The config keys a run set away from its env's defaults (what makes it different)."""
    return _overrides(load_config(run_dir))


def _overrides(cfg) -> dict:
    default = _resolved_flat(resolve_config({"env": cfg.env}))
    return {k: v for k, v in _resolved_flat(cfg).items()
            if k not in _NOT_OVERRIDES and default.get(k) != v}


def _resolved_flat(cfg) -> dict:
    """A config's flat keys with every env key's value, not only those it set: an env key
    whose default moved since a run still shows as that run's override."""
    env = {}
    for part in env_configs(cfg.env, **cfg.env_kwargs):
        env.update(dataclasses.asdict(part))
    return {**env, **cfg.to_flat()}


def run_row(run_dir: str) -> dict:
    """One run's test metrics: a grid folder's mean ± std over its seeds (one weight triple),
    or a single run's mean ± std over its test episodes; with the final training lambda.
    ``run_dir`` may join several folders with "," (one config trained apart, a seed or more
    in each): one row, the mean ± std over all their seeds."""
    dirs = run_dir.split(",")
    tcfg = _pooled_config(dirs)  # a missing or corrupt folder: one ConfigError line
    metrics = (*EVAL_METRICS, "final_lambda")
    folder = RunFolder(dirs[0])
    if len(dirs) > 1 or os.path.exists(folder.grid_points):
        rows = _distinct_seeds(run_dir, [r for d in dirs for r in _seed_rows(d)])
        vals = {k: [r.get(k, math.nan) for r in rows] for k in metrics}
        row = {k: ((math.nan, math.nan) if any(map(math.isnan, v))  # not recorded then
                   else (statistics.fmean(v), statistics.pstdev(v))) for k, v in vals.items()}
        row["last_violation"] = _latest([r.get("last_violation_step", "n/a") for r in rows])
        row.update(seeds=len(rows), over="seeds",
                   failed=sum(r["failed_episodes"] for r in rows),
                   episodes=sum(r["episodes"] for r in rows))
        row["recovery"] = pool_recovery([r.get("recovery") for r in rows])
    else:
        ev = _eval_json(run_dir)
        row = {k: (ev["mean"].get(k, math.nan), ev["std"].get(k, math.nan))
               for k in EVAL_METRICS}
        row["final_lambda"] = (read_metrics(run_dir)[-1]["lambda"], 0.0)
        row["last_violation"] = _latest([ev.get("last_violation_step", "n/a")])
        row.update(seeds=1, over="episodes", failed=ev["episodes"] - ev["full_length_episodes"],
                   episodes=ev["episodes"])
        row["recovery"] = pool_recovery([ev.get("recovery")])
    row["steps"] = tcfg.num_iterations * tcfg.steps_per_iteration
    row["overrides"] = _overrides(tcfg)
    row["env"] = tcfg.env
    return row


def _pooled_config(dirs: list[str]):
    """The config of folders pooled into one row: the first's, after checking that every
    folder trained the same one (the same overrides and env steps; seeds may differ)."""
    cfgs = [load_config(d) for d in dirs]
    sig = [(_overrides(c), c.num_iterations * c.steps_per_iteration) for c in cfgs]
    for d, s in zip(dirs[1:], sig[1:], strict=True):
        if s != sig[0]:
            raise SystemExit(f"error: {d}: not the config of {dirs[0]} ({s[0]}, {s[1]:,} env "
                             f"steps against {sig[0][0]}, {sig[0][1]:,}); only seeds may "
                             "differ between folders pooled into one row")
    return cfgs[0]


def _distinct_seeds(run_dir: str, rows: list[dict]) -> list[dict]:
    """Pooled per-seed rows, each training seed once (a folder given twice, or two folders
    of one seed, would count it twice): one line otherwise. One folder: its rows as they are."""
    seeds = [r.get("seed") for r in rows]
    if "," in run_dir and len(set(seeds)) != len(seeds):
        raise SystemExit(f"error: {run_dir}: a seed twice among the folders ({seeds})")
    return rows


def _seed_rows(run_dir: str) -> list[dict]:
    """A folder's test metrics per training seed, as a grid's point rows: its points (one
    weight triple), or a single run's eval.json means with its seed and final lambda."""
    folder = RunFolder(run_dir)
    if os.path.exists(folder.grid_points):
        rows = folder.read_point_rows()
        if len({weight_key(r) for r in rows}) != 1:
            raise SystemExit(f"error: {run_dir}: a grid of several weight triples; "
                             "use `report PAGE.md NAME RUN_DIR` for its table")
        return rows
    ev = _eval_json(run_dir)
    return [{**ev["mean"], "seed": load_config(run_dir).seed,
             "final_lambda": read_metrics(run_dir)[-1]["lambda"],
             "last_violation_step": ev.get("last_violation_step", "n/a"),
             "failed_episodes": ev["episodes"] - ev["full_length_episodes"],
             "episodes": ev["episodes"], "recovery": ev.get("recovery")}]


def _eval_json(run_dir: str) -> dict:
    """A single run's eval.json; a folder without one (and no grid points): one line."""
    folder = RunFolder(run_dir)
    if not os.path.exists(folder.eval):
        raise SystemExit(f"error: {run_dir}: no eval.json and no grid points yet (a run "
                         "still training, or one killed before its evaluation)")
    return folder.read_json(folder.eval)


def _latest(steps: list) -> str:
    """The latest violation step over seeds: 'none' if no violation, 'n/a' if not recorded."""
    if "n/a" in steps:
        return "n/a"
    seen = [x for x in steps if x is not None]
    return str(max(seen)) if seen else "none"


def labelled_runs(args: list[str]) -> dict[str, str]:
    """LABEL=RUN_DIR arguments -> {label: run_dir}, split at the last "=" (a label may hold
    "=", as in "lambda <= 1"; a path does not). A bare path or a repeated label: one line."""
    runs: dict[str, str] = {}
    for a in args:
        label, sep, run_dir = a.rpartition("=")
        if not sep or not label or not run_dir:
            raise SystemExit(f"error: {a!r}: expected LABEL=RUN_DIR")
        if label in runs:
            raise SystemExit(f"error: label {label!r} given twice")
        runs[label] = run_dir
    return runs


def compare_keys(args: list[str]) -> tuple[list[str] | None, list[str]]:
    """``compare``'s arguments split into its ``keys=[a,b,...]`` option (the training-log
    metrics to draw, one panel each; None: the default panels) and the LABEL=RUN_DIR rest."""
    keys, rest = None, []
    for a in args:
        if not a.startswith("keys="):
            rest.append(a)
            continue
        try:
            value = parse_overrides([a])["keys"]
        except ConfigError as e:
            raise SystemExit(f"error: {e}") from None
        keys = [str(k) for k in (value if isinstance(value, list) else [value])]
        if not keys:
            raise SystemExit(f"error: {a!r}: expected keys=[METRIC,...]")
    return keys, rest


def _read_run(label: str, run_dir: str, read):
    """read(run_dir), with a folder that is no run's (load_config's ConfigError) reported
    as one line naming the argument, not as a traceback."""
    try:
        return read(run_dir)
    except ConfigError as e:
        raise SystemExit(f"error: {label}={run_dir}: {e}") from None


def run_curves(run_dir: str) -> dict[str, list[dict]]:
    """A run's metrics rows as {"": rows}; a grid folder's, one entry per point
    ({"seed S": rows}, with the weights in the name where they differ)."""

    load_config(run_dir)  # a missing or corrupt folder: one ConfigError line
    if not os.path.exists(RunFolder(run_dir).grid_config):
        return {"": read_metrics(run_dir)}
    points = RunFolder(run_dir).read_point_rows()
    if not points:  # an unfinished grid: its first point's log
        return {"": point_metrics(run_dir)}
    weights = {k for k in ("mu1", "mu2", "mu3") if len({p[k] for p in points}) > 1}
    return {" ".join([f"seed {p['seed']}"] + [f"{k}={p[k]:g}" for k in sorted(weights)]):
            point_metrics(run_dir, p["point"]) for p in points}


def recovery_cells(recovery: dict | None) -> tuple[str, str]:
    """(recovered/total, max recovery steps) of a pooled UUB recovery block; "—" for a run
    without the test, max "none" when no displaced episode recovered."""
    if recovery is None:
        return "—", "—"
    mx = recovery["max_recovery_steps"]
    return (f"{recovery['recovered']}/{recovery['episodes']}",
            "none" if mx is None else str(mx))


def mean_spread(v: tuple[float, float] | None, fmt: str, one: bool) -> str:
    """A table cell "mean ± std" (the mean alone when ``one``: one seed, no spread); —
    for a value not recorded (None, or NaN in either part)."""
    if v is None:
        return "—"
    mean, std = ("—" if math.isnan(x) else fmt.format(x) for x in v)
    return mean if one else f"{mean} ± {std}"


def runs_table_markdown(runs: dict[str, str]) -> str:
    """{label: run_dir} -> a Markdown table, one row per run; an Ant table adds the mean
    forward speed (—: a run evaluated before it was recorded)."""
    rows = {label: _read_run(label, run_dir, run_row) for label, run_dir in runs.items()}
    cols = (("updates", "{:.1f}"), ("violations", "{:.1f}"), ("episode_length", "{:.0f}"),
            ("control_return", "{:.1f}"), ("final_lambda", "{:.3g}"))
    speed = bool(rows) and all(r["env"] == "ant" for r in rows.values())
    if speed:
        cols = (*cols[:3], ("mean_speed", "{:.2f}"), *cols[3:])
    lines = ["| run | overrides | env steps x seeds | " + " | ".join(c for c, _ in cols)
             + " | last violation step | failed episodes | recovered | max recovery steps |",
             "|---" * (len(cols) + 7) + "|"]

    for label, r in rows.items():
        over = " ".join(f"`{k}={v if isinstance(v, str) else json.dumps(v)}`"
                        for k, v in sorted(r["overrides"].items()))  # as the CLI takes them
        one = r["over"] == "seeds" and r["seeds"] == 1  # a one-seed grid: no spread to show
        cells = [mean_spread(r[k], fmt, one) for k, fmt in cols]
        recovered, max_steps = recovery_cells(r["recovery"])
        lines.append(f"| {label} | {over or '(defaults)'} | {r['steps']:,} x {r['seeds']} | "
                     + " | ".join(cells) + f" | {r['last_violation']} | "
                     f"{r['failed']}/{r['episodes']} | {recovered} | {max_steps} |")
    lines += ["", "± over training seeds (each the mean of its test episodes), or over test "
              "episodes for a single seed; `final_lambda`: the last training iteration's; "
              + ("`mean_speed`: the torso's mean forward speed in m/s; " if speed else "")
              + "last violation step: the latest step (0-based) of any test episode with C > 0; "
              "recovered: displaced episodes (the UUB recovery test, Definition 3) back "
              "inside the bound for good by their end, summed over seeds, and the most steps "
              "one took (—: not tested)."]
    return "\n".join(lines)


# A seed's downlink: per-episode means (eval.json's "mean", a grid row's own keys), and
# the summary's pooled values (None where the run predates them).
_POWER_MEANS = ("mean_power_w", "reference_power_w", "embb_qos_ratio",
                "reference_embb_qos_ratio", "updates", "delivered_updates")
_POWER_SUMMARY = ("power_ratio", "urllc_margin_db", "embb_margin_db")


def power_row(run_dir: str) -> dict:
    """One run's downlink against the allocator: per training seed (a grid folder's points,
    or one run's eval.json), the radiated power, the allocator's on the same test steps,
    their ratio, the URLLC and eMBB margins over need (dB), the share of updates delivered,
    and the eMBB QoS ratio less the allocator's. Several folders joined by ",": their seeds
    pooled, as in ``run_row``."""
    dirs = run_dir.split(",")
    _pooled_config(dirs)  # a missing or corrupt folder: one ConfigError line
    seeds = _distinct_seeds(run_dir, [s for d in dirs for s in _power_seeds(d)])
    if any(r["power_ratio"] is None for r in seeds):
        raise SystemExit(f"error: {run_dir}: evaluated before the downlink audit; "
                         f"re-run `python -m jaxcsdac.evaluate run_dir={run_dir}`")
    col = lambda k: [r[k] for r in seeds if r[k] is not None]  # noqa: E731
    updates = sum(r["updates"] for r in seeds)
    return {
        "seeds": len(seeds),
        "episodes": sorted({r["episodes"] for r in seeds}),
        **{k: (statistics.fmean(col(k)), statistics.pstdev(col(k))) if col(k) else None
           for k in ("mean_power_w", "reference_power_w", "power_ratio", "urllc_margin_db",
                     "embb_margin_db", "updates")},
        "max_power_ratio": max(col("power_ratio")),
        "delivered": sum(r["delivered_updates"] for r in seeds) / updates if updates else None,
        "qos_gap": min(r["embb_qos_ratio"] - r["reference_embb_qos_ratio"] for r in seeds),
    }


def _power_seeds(run_dir: str) -> list[dict]:
    """A folder's downlink numbers per training seed (``power_row``'s inputs)."""
    folder = RunFolder(run_dir)
    if os.path.exists(folder.grid_points):
        return [{**{k: r[k] for k in _POWER_MEANS}, **{k: r.get(k) for k in _POWER_SUMMARY},
                 "episodes": r["episodes"], "seed": r.get("seed")}
                for r in folder.read_point_rows()]
    ev = _eval_json(run_dir)
    return [{**{k: ev["mean"][k] for k in _POWER_MEANS},
             **{k: ev.get(k) for k in _POWER_SUMMARY}, "episodes": ev["episodes"],
             "seed": load_config(run_dir).seed}]


def power_table_markdown(runs: dict[str, str]) -> str:
    """{label: run_dir} -> the downlink table, one row per run (``power_row``)."""
    lines = ["| run | seeds | radiated power (W) | allocator, same steps (W) | ratio | "
             "worst seed's ratio | URLLC margin (dB) | eMBB margin (dB) | updates delivered "
             "| eMBB QoS - allocator's (worst seed) | updates |", "|---" * 11 + "|"]

    episodes: set[int] = set()
    for label, run_dir in runs.items():
        r = _read_run(label, run_dir, power_row)
        episodes.update(r["episodes"])

        def pm(v, fmt, one=r["seeds"] == 1):  # one seed: no spread over seeds to show
            return mean_spread(v, fmt, one)

        delivered = "—" if r["delivered"] is None else f"{100 * r['delivered']:.2f}%"
        lines.append(
            f"| {label} | {r['seeds']} | {pm(r['mean_power_w'], '{:.3g}')} | "
            f"{pm(r['reference_power_w'], '{:.3g}')} | {pm(r['power_ratio'], '{:.2f}')} | "
            f"{r['max_power_ratio']:.2f} | {pm(r['urllc_margin_db'], '{:.1f}')} | "
            f"{pm(r['embb_margin_db'], '{:.1f}')} | {delivered} | {r['qos_gap']:+.4f} | "
            f"{pm(r['updates'], '{:.1f}')} |")
    counts = " or ".join(str(n) for n in sorted(episodes))
    lines += ["", f"± over training seeds, each the mean of its {counts} test episodes (none "
              "for a single run). The "
              "allocator's power is its minimum for each test step's channel and beta (the "
              "run's own trigger), so the ratio compares the downlink decisions alone; a "
              "margin is 10 log10(power / the least that meets the user's rate) over the "
              "steps where the user needed service and held a sub-carrier; updates "
              "delivered: of all update steps, summed over seeds."]
    return "\n".join(lines)


def replace_block(text: str, name: str, body: str) -> str:
    begin, end = f"<!-- BEGIN results:{name} -->", f"<!-- END results:{name} -->"
    if begin not in text or end not in text:
        raise SystemExit(f"error: markers for {name!r} not found")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{begin}\n{body}\n{end}{tail}"


def _read_page(page: str) -> str:
    try:
        with open(page) as f:
            return f.read()
    except OSError as e:
        raise SystemExit(f"error: page {page!r}: {e.strerror}") from None


def check_block(page: str, name: str) -> None:
    """Refuses, in one line, a page that is missing or lacks block ``results:NAME``.

    Called before any work, so a long run does not end on a page it cannot write.
    """
    replace_block(_read_page(page), name, "")


def write_block(page: str, name: str, body: str) -> None:
    """Replaces block ``results:NAME`` of the Markdown file ``page`` with ``body``.

    The page is replaced whole (a temporary file, then a rename), only once the new text
    exists: missing markers or an interrupted write leave it as it was.
    """
    text = replace_block(_read_page(page), name, body)
    tmp = f"{page}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, page)


def main(argv: list[str]) -> int:
    if argv and argv[0] == "compare" and len(argv) >= 3:
        keys, rest = compare_keys(argv[2:])
        curves = {}
        for label, run_dir in labelled_runs(rest).items():
            for sub, rows in _read_run(label, run_dir, run_curves).items():
                curves[f"{label} {sub}".strip()] = rows
        if keys is not None:
            logged = {k for rows in curves.values() for r in rows for k in r}
            missing = [k for k in keys if k not in logged]
            if missing:
                raise SystemExit(f"error: keys: {missing[0]!r} is in no run's training log; "
                                 f"logged: {', '.join(sorted(logged))}")
        plots.compare_curves(curves, argv[1], keys)
        return 0
    if argv and argv[0] in ("table", "power") and len(argv) >= 4:
        check_block(argv[1], argv[2])  # before the runs are read
        table = runs_table_markdown if argv[0] == "table" else power_table_markdown
        write_block(argv[1], argv[2], table(labelled_runs(argv[3:])))
        return 0
    if argv and argv[0] == "keys" and len(argv) == 2:
        write_block(argv[1], "config-keys", config_keys_markdown())
        return 0
    if len(argv) != 3:
        print("usage: python -m jaxcsdac.report PAGE.md NAME RUN_DIR | keys docs/config.md | "
              "compare OUT.png LABEL=RUN_DIR ... [keys=[METRIC,...]] | "
              "table PAGE.md NAME LABEL=RUN_DIR ... | "
              "power PAGE.md NAME LABEL=RUN_DIR ...",
              file=sys.stderr)
        return 2
    page, name, source = argv
    check_block(page, name)
    if source.endswith(".md"):  # a table a benchmark wrote
        with open(source) as f:
            body = f.read().strip()
    elif os.path.exists(RunFolder(source).grid_csv):
        body = grid_markdown(source, page, name)
    else:
        body = results_markdown(source)
    write_block(page, name, body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
