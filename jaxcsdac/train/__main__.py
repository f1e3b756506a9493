"""``python -m jaxcsdac.train env=cartpole [key=value ...]``: train CSDAC into a run folder."""

from __future__ import annotations

import sys

from jaxcsdac.cli import parse_overrides, run_cli


def main(argv: list[str]) -> int:
    from jaxcsdac.evaluate import format_table
    from jaxcsdac.train.run import resolve_config, train_run

    cfg = resolve_config(parse_overrides(argv))
    print(f"training {cfg.env}: {cfg.num_iterations} iterations x {cfg.num_envs} envs x "
          f"{cfg.unroll_length} steps", file=sys.stderr)
    out = train_run(cfg)
    print(format_table(out["eval"], f"{cfg.env}: {out['eval']['episodes']} test episodes "
                                    f"({out['run_dir']})"))
    return 0


def entry() -> None:
    raise SystemExit(run_cli(main))


if __name__ == "__main__":
    entry()
