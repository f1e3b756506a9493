"""The throughput benchmark suite: ``python -m benchmarks.run [key=value ...]``.

Keys (Hydra-style ``key=value``, lists as ``[a,b]``):
  quick=false           a tiny, seconds-long run (tests): short windows, one round
  envs=[cartpole,ant]   which envs
  batches=[32,128,512]  batch sizes (total envs) on one device
  multi_batches=[128]   batch sizes at more than one device
  brax_batches=[128]    batch sizes of Brax's PPO reference (each compiles Brax's trainer)
  ant_train_batches=[128]  batches of the Ant rollout/train programs (minutes of compile each)
  devices=[1,2]         host device counts, one worker process each
                        (``--xla_force_host_platform_device_count``)
  physics=[mjx,native]  Ant physics engines (``env_config.physics``)
  brax=true             run Brax's PPO reference
  brax_epochs=12        Brax's epochs (3 training steps each; the median of all but the
                        first two, compile and re-trace, is its figure); CSDAC's training
                        iteration is timed in a window after each of them but the last,
                        and the goals against Brax are the median of those paired ratios
  out=benchmarks/results
  readme=null           a docs page: also write its ``throughput`` block
  reuse=[]              device counts whose worker JSON already in OUT is reused, not rerun
                        (to finish a run whose other worker failed; the command records it)

Writes OUT/benchmarks.json (every measurement), OUT/benchmarks.md (tables with the machine,
versions and command) and OUT/steps_per_s.png (steps/s against batch size).
``python -m benchmarks.run render [OUT]`` redraws the Markdown and plot from the JSON;
``python -m benchmarks.run readme docs/throughput.md [MD]`` writes that page's block from the
Markdown. See
benchmarks/worker.py for what each measurement is and benchmarks/NOTES.md for the findings.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from importlib import metadata
from typing import Any

DEFAULTS: dict[str, Any] = {
    "quick": False, "envs": ["cartpole", "ant"], "batches": [32, 128, 512],
    "multi_batches": [128], "brax_batches": [128], "ant_train_batches": [128],
    "devices": [1, 2],
    "physics": ["mjx", "native"], "brax": True, "out": "benchmarks/results", "readme": None,
    "reuse": [],
}
# worker-only tuning keys: accepted on the command line and passed through, no default here
TUNING_KEYS = ("rounds", "min_s", "brax_steps", "brax_epochs", "threads")
GOALS = (
    ("csdac_train_vs_brax_ppo", ">= 1", 1.0),
    ("csdac_native_train_vs_brax_ppo", ">= 2", 2.0),
    ("fused_env_vs_raw_mjx", ">= 0.9", 0.9),
    ("train_vs_rollout", ">= 0.5", 0.5),
    ("ant_train_compile_s", "<= 60", 60.0),
)


def _as_list(v) -> list:
    return list(v) if isinstance(v, (list, tuple)) else [v]


def options(argv: list[str]) -> dict:
    from jaxcsdac.cli import parse_overrides

    opts = dict(DEFAULTS)
    given = parse_overrides(argv)
    unknown = sorted(set(given) - set(DEFAULTS) - set(TUNING_KEYS))
    if unknown:
        raise SystemExit(f"error: unknown benchmark key {unknown[0]!r}; "
                         f"known: {', '.join(sorted(DEFAULTS))}")
    opts.update(given)
    if "brax_epochs" in opts:
        from benchmarks.worker import check_brax_epochs
        try:
            check_brax_epochs(opts["brax_epochs"])
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
    for k in ("envs", "batches", "multi_batches", "brax_batches", "ant_train_batches",
              "devices", "physics", "reuse"):
        opts[k] = _as_list(opts[k])
    return opts


def versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def machine() -> dict:
    from jaxcsdac.train.records import host_cpu
    cpu = host_cpu()
    try:
        with open("/proc/meminfo") as f:
            mem_gb = int(f.readline().split()[1]) / 2**20
    except (OSError, ValueError, IndexError):
        mem_gb = None
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gb": mem_gb,
            "system": f"{platform.system()} {platform.release()}", "arch": platform.machine()}


def run_workers(opts: dict) -> list[dict]:
    """One worker process per device count; returns their results."""
    results = []
    keys = ("quick", "envs", "physics", "brax", "brax_batches", "ant_train_batches",
            *TUNING_KEYS)
    for n in opts["devices"]:
        batches = opts["batches"] if n == 1 else opts["multi_batches"]
        os.makedirs(opts["out"], exist_ok=True)
        # each worker's JSON is kept (OUT/worker_devices_N.json)
        path = os.path.join(opts["out"], f"worker_devices_{n}.json")
        if n in opts["reuse"]:
            with open(path) as f:
                res = json.load(f)
            res.setdefault("wall_s", float("nan"))
            results.append(res)
            continue
        args = [f"devices={n}", f"batches=[{','.join(str(b) for b in batches)}]"]
        for k in keys:
            if k not in opts:
                continue
            v = opts[k]
            if isinstance(v, list):
                v = f"[{','.join(str(x) for x in v)}]"
            elif isinstance(v, bool):
                v = str(v).lower()
            args.append(f"{k}={v}")
        env = dict(os.environ)
        flags = [f for f in env.get("XLA_FLAGS", "").split()
                 if "xla_force_host_platform_device_count" not in f]
        if n > 1:
            flags.append(f"--xla_force_host_platform_device_count={n}")
        env["XLA_FLAGS"] = " ".join(flags)
        env.setdefault("JAX_PLATFORMS", "cpu")
        cmd = [sys.executable, "-m", "benchmarks.worker", path, *args]
        print(f"running: {shlex.join(cmd[1:])}", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, check=True)
        with open(path) as f:
            res = json.load(f)
        res["wall_s"] = time.perf_counter() - t0
        results.append(res)
    return results


# --- derived numbers ---

def _row(rows, **match):
    for r in rows:
        if all(r.get(k) == v for k, v in match.items()):
            return r
    return None


def goals(rows: list[dict], refs: list[dict]) -> list[dict]:
    """Each throughput goal as measured ratios (one line per device count and batch)."""
    out = []
    for ref in refs:
        if ref["kind"] != "brax_ppo" or "env_steps_per_s" not in ref:
            continue
        for phys, name, target in (("mjx", "csdac_train_vs_brax_ppo", 1.0),
                                   ("native", "csdac_native_train_vs_brax_ppo", 2.0)):
            r = _row(rows, env="ant", physics=phys, level="train", batch=ref["batch"],
                     devices=ref["devices"])
            pair = ref.get("paired", {}).get(phys)
            if pair:  # timed between Brax's epochs: the median of the paired ratios
                ratio, rs = pair["median_ratio"], pair["ratios"]
                detail = (f"median of {len(rs)} paired windows ({min(rs):.2f}-{max(rs):.2f}); "
                          f"{pair['median_window_sps']:.0f} / "
                          f"{pair['median_reference_sps']:.0f} env steps/s")
            elif r:
                ratio = r["env_steps_per_s"] / ref["env_steps_per_s"]
                detail = f"{r['env_steps_per_s']:.0f} / {ref['env_steps_per_s']:.0f} env steps/s"
            else:
                continue
            out.append({"goal": name, "devices": ref["devices"], "batch": ref["batch"],
                        "value": ratio, "target": f">= {target:g}", "met": ratio >= target,
                        "detail": detail})
    for ref in refs:
        if ref["kind"] != "raw_mjx_step":
            continue
        r = _row(rows, env="ant", physics="mjx", level="env", batch=ref["batch"],
                 devices=ref["devices"])
        if r:
            ratio = r["physics_steps_per_s"] / ref["physics_steps_per_s"]
            out.append({"goal": "fused_env_vs_raw_mjx", "devices": ref["devices"],
                        "batch": ref["batch"], "value": ratio, "target": ">= 0.9",
                        "met": ratio >= 0.9,
                        "detail": f"{r['physics_steps_per_s']:.0f} / "
                                  f"{ref['physics_steps_per_s']:.0f} physics steps/s"})
    for r in rows:
        if r["level"] != "train":
            continue
        roll = _row(rows, env=r["env"], physics=r["physics"], level="rollout", batch=r["batch"],
                    devices=r["devices"])
        if roll:
            ratio = r["env_steps_per_s"] / roll["env_steps_per_s"]
            out.append({"goal": "train_vs_rollout", "env": r["env"], "physics": r["physics"],
                        "devices": r["devices"], "batch": r["batch"], "value": ratio,
                        "target": ">= 0.5", "met": ratio >= 0.5,
                        "detail": f"{r['env_steps_per_s']:.0f} / {roll['env_steps_per_s']:.0f}"
                                  " env steps/s"})
        if r["env"] == "ant":
            out.append({"goal": "ant_train_compile_s", "physics": r["physics"],
                        "devices": r["devices"], "batch": r["batch"], "value": r["compile_s"],
                        "target": "<= 60", "met": r["compile_s"] <= 60.0,
                        "detail": "lower + compile of one training iteration"})
    return out


def time_split(rows: list[dict], refs: list[dict]) -> list[dict]:
    """Where a training iteration's time goes, per (env, physics, devices, batch) measured at
    all three levels, in seconds per million env steps: the env (physics, downlink, reset;
    random actions), what the rollout adds (the four policies' and the critics' inference,
    the trajectory) and what training adds (GAE, the D^Lambda mask, every network's and
    lambda's update). Beside it, the time per million steps that twice Brax's PPO rate at
    the same batch and devices would allow."""
    out = []
    for r in rows:
        if r["level"] != "train":
            continue
        match = {k: r[k] for k in ("env", "physics", "devices", "batch")}
        env, roll = _row(rows, level="env", **match), _row(rows, level="rollout", **match)
        if not (env and roll):
            continue
        per = {name: 1e6 / x["env_steps_per_s"] for name, x in
               (("env", env), ("rollout", roll), ("train", r))}
        split = {**match, "env_s": per["env"], "policies_s": per["rollout"] - per["env"],
                 "update_s": per["train"] - per["rollout"], "train_s": per["train"]}
        brax = next((x for x in refs if x["kind"] == "brax_ppo" and "env_steps_per_s" in x
                     and x["batch"] == r["batch"] and x.get("devices", 1) == r["devices"]
                     and r["env"] == "ant"), None)
        if brax:
            split["twice_brax_s"] = 1e6 / (2 * brax["env_steps_per_s"])
        out.append(split)
    return out


# --- outputs ---

def _fmt(x, digits=0) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:,.{digits}f}"
    return str(x)


def markdown(report: dict) -> str:
    m, v = report["machine"], report["versions"]
    lines = [
        "# Throughput benchmarks", "",
        f"Command: `{report['command']}`.", "",
        f"Machine: {m['cpu']}, {m['cores']} cores, "
        f"{_fmt(m['memory_gb'], 0)} GB, {m['system']} ({m['arch']}); CPU backend.", "",
        "Versions: " + ", ".join(f"{k} {val}" for k, val in v.items() if val), "",
        "env steps/s: control steps of one env per second (Ant: 5 physics steps each); physics "
        "steps/s: MuJoCo steps of one env per second. Medians of interleaved calls. The "
        "goals against Brax's PPO are paired: CSDAC's training iteration runs in a window "
        "after each of Brax's measured epochs but the last, as long as that epoch, and each "
        "window's rate is set against the mean of the two epochs around it; the goal is the "
        "median of those ratios (the jaxcsdac table's train rows are the unpaired medians).",
        "",
        "## Goals", "",
        "| goal | devices | batch | env / physics | measured | target | met | from |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for g in report["goals"]:
        what = "/".join(x for x in (g.get("env"), g.get("physics")) if x) or "ant"
        val = f"{g['value']:.1f} s" if g["goal"].endswith("_s") else f"{g['value']:.2f}"
        lines.append(f"| {g['goal']} | {g['devices']} | {g['batch']} | {what} | {val} | "
                     f"{g['target']} | {'yes' if g['met'] else '**no**'} | {g['detail']} |")
    lines += ["", "## jaxcsdac", "",
              "| env | physics | level | devices | batch | env steps/s | physics steps/s | "
              "compile s | XLA temp MB |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(report["rows"], key=lambda r: (r["env"], r["physics"], r["level"],
                                                   r["devices"], r["batch"])):
        lines.append(f"| {r['env']} | {r['physics']} | {r['level']} | {r['devices']} | "
                     f"{r['batch']} | {_fmt(r['env_steps_per_s'])} | "
                     f"{_fmt(r.get('physics_steps_per_s'))} | {r['compile_s']:.1f} | "
                     f"{_fmt(r.get('temp_mb'), 1)} |")
    lines += ["", "## Where the time goes", "",
              "Seconds per million env steps of each level's program, and their differences: "
              "the env (physics, downlink, auto-reset), what the rollout adds (inference of "
              "the four policies and the critics), what training adds (GAE and the update of "
              "every network); 2x Brax: the whole iteration's time that twice Brax's PPO rate "
              "at the same batch and devices allows.", "",
              "| env | physics | devices | batch | env s | + policies s | + update s | "
              "iteration s | env / policies / update | 2x Brax s |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for t in sorted(time_split(report["rows"], report["references"]),
                    key=lambda t: (t["env"], t["physics"], t["devices"], t["batch"])):
        shares = "/".join(f"{100 * t[k] / t['train_s']:.0f}%"
                          for k in ("env_s", "policies_s", "update_s"))
        lines.append(f"| {t['env']} | {t['physics']} | {t['devices']} | {t['batch']} | "
                     f"{t['env_s']:.1f} | {t['policies_s']:.1f} | {t['update_s']:.1f} | "
                     f"{t['train_s']:.1f} | {shares} | {_fmt(t.get('twice_brax_s'), 1)} |")
    lines += ["", "## References (Ant)", "",
              "| reference | devices | batch | env steps/s | physics steps/s | notes |",
              "|---|---|---|---|---|---|"]
    for r in sorted(report["references"], key=lambda r: (r["kind"], r.get("devices", 1),
                                                         r["batch"])):
        if "error" in r:
            note = f"failed: {r['error']}"
        elif r["kind"] == "brax_ppo":
            note = (f"Brax's training/sps, median of {r.get('measured_epochs', 1)} "
                    f"compile-free epochs; compile ~{r['compile_s_estimate']:.0f} s; "
                    f"{r['networks']}")
        elif r["kind"] == "raw_mjx_step":
            note = f"jit(scan(vmap(mjx.step))); compile {r['compile_s']:.1f} s"
        elif r["kind"] == "native_mj_step":
            note = "mj_step in a Python loop, 1 thread"
        else:
            note = f"mujoco.rollout, {r.get('threads')} threads"
        lines.append(f"| {r['kind']} | {r.get('devices', 1)} | {r['batch']} | "
                     f"{_fmt(r.get('env_steps_per_s'))} | {_fmt(r.get('physics_steps_per_s'))} "
                     f"| {note} |")
    lines += ["", "Peak resident memory per worker process: " + ", ".join(
        f"{w['devices']} device(s) {w['peak_rss_mb']:.0f} MB" for w in report["workers"]) + "."]
    return "\n".join(lines) + "\n"


def plot(report: dict, path: str) -> None:
    import matplotlib.pyplot as plt

    from jaxcsdac.plots import save_figure  # selects Agg, before the first figure below

    envs = sorted({r["env"] for r in report["rows"]})
    fig, axes = plt.subplots(1, max(1, len(envs)), figsize=(6 * max(1, len(envs)), 4.5),
                             squeeze=False)
    for ax, env in zip(axes[0], envs, strict=False):
        series: dict[str, list] = {}
        for r in report["rows"]:
            if r["env"] == env:
                key = f"{r['level']} ({r['physics']}, {r['devices']} dev)"
                series.setdefault(key, []).append((r["batch"], r["env_steps_per_s"]))
        if env == "ant":
            for r in report["references"]:
                if "error" in r:
                    continue
                key = f"{r['kind']} ({r.get('devices', 1)} dev)"
                val = r.get("env_steps_per_s")
                if r["kind"] != "brax_ppo":  # physics steps -> control steps of 5
                    val = r["physics_steps_per_s"] / 5.0
                series.setdefault(key, []).append((r["batch"], val))
        colors = plt.get_cmap("tab20").colors
        for i, (key, pts) in enumerate(sorted(series.items())):
            pts.sort()
            ref = key.split(" ")[0] not in ("env", "rollout", "train")
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "--" if ref else "-",
                    marker="os^vD"[i % 5], color=colors[i % len(colors)], label=key)
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("batch (envs)")
        ax.set_ylabel("env steps/s" + (" (physics steps / 5 for references)"
                                       if env == "ant" else ""))
        ax.set_title(env)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    save_figure(fig, path)


def readme_block(md: str) -> str:
    """The ``throughput`` block of a docs page: benchmarks.md without its title,
    its sections as bold captions."""
    keep: list[str] = []
    for line in md.splitlines():
        if line.startswith("# "):
            continue
        keep.append("**" + line[3:] + "**" if line.startswith("## ") else line)
    text = "\n".join(keep).strip()
    while "\n\n\n" in text:
        text = text.replace("\n\n\n", "\n\n")
    return text


def write_readme(page: str, md_path: str) -> None:
    from jaxcsdac.report import write_block

    with open(md_path) as f:
        md = f.read()
    write_block(page, "throughput", readme_block(md))


def main(argv: list[str]) -> int:
    if argv and argv[0] == "readme":  # python -m benchmarks.run readme docs/throughput.md [MD]
        md = argv[2] if len(argv) > 2 else os.path.join(DEFAULTS["out"], "benchmarks.md")
        write_readme(argv[1] if len(argv) > 1 else "docs/throughput.md", md)
        return 0
    if argv and argv[0] == "render":  # python -m benchmarks.run render [OUT]: md + png again
        out = argv[1] if len(argv) > 1 else DEFAULTS["out"]
        with open(os.path.join(out, "benchmarks.json")) as f:
            report = json.load(f)
        with open(os.path.join(out, "benchmarks.md"), "w") as f:
            f.write(markdown(report))
        plot(report, os.path.join(out, "steps_per_s.png"))
        return 0
    opts = options(argv)
    if opts["readme"]:
        from jaxcsdac.report import check_block

        check_block(opts["readme"], "throughput")  # before the suite, not after
    t0 = time.perf_counter()
    workers = run_workers(opts)
    rows = [r for w in workers for r in w["rows"]]
    refs = [r for w in workers for r in w["references"]]
    report = {
        "command": shlex.join(["python", "-m", "benchmarks.run", *argv]),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": machine(), "versions": versions(), "options": opts,
        "rows": rows, "references": refs, "goals": goals(rows, refs),
        "workers": [{"devices": w["devices"], "peak_rss_mb": w["peak_rss_mb"],
                     "wall_s": w["wall_s"]} for w in workers],
        "wall_s": time.perf_counter() - t0,
    }
    out = opts["out"]
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "benchmarks.json"), "w") as f:
        json.dump(report, f, indent=1)
    md = markdown(report)
    with open(os.path.join(out, "benchmarks.md"), "w") as f:
        f.write(md)
    plot(report, os.path.join(out, "steps_per_s.png"))
    if opts["readme"]:
        write_readme(opts["readme"], os.path.join(out, "benchmarks.md"))
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
