"""Writes a run's results into the README between markers, so that the README's tables
come from the command shown beside them, never typed by hand.

``python -m jaxcsdac.report README.md NAME RUN_DIR`` replaces the text between
``<!-- BEGIN results:NAME -->`` and ``<!-- END results:NAME -->``;
``python -m jaxcsdac.report compare OUT.png LABEL=RUN_DIR ...`` draws their learning curves
side by side; ``python -m jaxcsdac.report keys README.md`` writes the table of config keys.
"""

from __future__ import annotations

import json
import os
import platform
import sys

from jaxcsdac.evaluate import EVAL_METRICS


def results_markdown(run_dir: str) -> str:
    with open(os.path.join(run_dir, "eval.json")) as f:
        ev = json.load(f)
    timing = {}
    if os.path.exists(os.path.join(run_dir, "timing.json")):
        with open(os.path.join(run_dir, "timing.json")) as f:
            timing = json.load(f)
    lines = [f"| metric (per test episode, {ev['episodes']} episodes) | mean | std |",
             "|---|---|---|"]
    for k in EVAL_METRICS:
        lines.append(f"| {k} | {ev['mean'][k]:.4g} | {ev['std'][k]:.4g} |")
    lines.append("")
    ratio = ev["delivery_ratio"]
    delivered = "n/a (no update sent)" if ratio is None else f"{100 * ratio:.2f}%"
    lines.append(f"Episodes with the pole/torso up for the full length: "
                 f"**{ev['full_length_episodes']}/{ev['episodes']}**; updates delivered: "
                 f"**{delivered}** (every update delivered in "
                 f"{ev['episodes_all_delivered']}/{ev['episodes']} episodes).")
    if timing:
        lines.append(f"Wall time of the whole command (compile, training, evaluation, "
                     f"figures): **{timing['train_run_wall_s']:.0f} s** on "
                     f"{os.cpu_count()} CPU cores ({platform.machine()}, "
                     f"{timing['backend']}, {timing['devices']} device(s)).")
    return "\n".join(lines)


def config_keys_markdown(env: str = "cartpole") -> str:
    """Every ``key=value`` key of the training CLI: where it lives, its type, the values it
    accepts (the same ``Spec`` that ``check_fields`` enforces) and its default."""
    import dataclasses

    from jaxcsdac.agents.csdac import AgentConfig
    from jaxcsdac.config import INT32_MAX, INT32_MIN, describe_field, field_specs
    from jaxcsdac.envs import plant_config_class
    from jaxcsdac.envs.icps import ICPSConfig
    from jaxcsdac.envs.ofdma import NetworkConfig
    from jaxcsdac.train.config import TrainConfig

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


def replace_block(text: str, name: str, body: str) -> str:
    begin, end = f"<!-- BEGIN results:{name} -->", f"<!-- END results:{name} -->"
    if begin not in text or end not in text:
        raise SystemExit(f"error: markers for {name!r} not found")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{begin}\n{body}\n{end}{tail}"


def main(argv: list[str]) -> int:
    if argv and argv[0] == "compare" and len(argv) >= 3:
        from jaxcsdac.plots import compare_curves
        from jaxcsdac.train.records import read_metrics

        runs = dict(a.split("=", 1) for a in argv[2:])
        compare_curves({k: read_metrics(v) for k, v in runs.items()}, argv[1])
        return 0
    if argv and argv[0] == "keys" and len(argv) == 2:
        with open(argv[1]) as f:
            text = f.read()
        with open(argv[1], "w") as f:
            f.write(replace_block(text, "config-keys", config_keys_markdown()))
        return 0
    if len(argv) != 3:
        print("usage: python -m jaxcsdac.report README.md NAME RUN_DIR | keys README.md | "
              "compare OUT.png LABEL=RUN_DIR ...", file=sys.stderr)
        return 2
    readme, name, run_dir = argv
    with open(readme) as f:
        text = f.read()
    with open(readme, "w") as f:
        f.write(replace_block(text, name, results_markdown(run_dir)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
