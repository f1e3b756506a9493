"""What the per-sub-carrier networks' size costs a training iteration: pi_L1 and V^L1 run once
per sub-carrier (J rows a sample), so their hidden layers are paid J times in the rollout
and in every minibatch. The iteration at each ``power_hidden`` in interleaved rounds, one
process, as a ratio to the first.

``python -m benchmarks.power_network [env=ant] [physics=native] [num_envs=128]
[sizes=[[32,32],[16,16],[16]]] [rounds=8] [min_s=60] [out=benchmarks/results]`` writes
OUT/power_network.json and OUT/power_network.md. Each size is the env's trainer config
(``conf/<env>.yaml``) with ``power_hidden`` replaced; ``physics`` applies to Ant only.
A preset of ``benchmarks.config_speedup`` (key=power_hidden) with its own checks and names.
"""

from __future__ import annotations

import sys

from benchmarks.config_speedup import common, report
from benchmarks.output import parse_keys

KEYS = ("env", "physics", "num_envs", "sizes", "rounds", "min_s", "out")
DEFAULT_SIZES = ((32, 32), (16, 16), (16,))


def check_sizes(sizes) -> tuple[tuple[int, ...], ...]:
    """[[32, 32], [16]] -> ((32, 32), (16,)); at least two, each a non-empty list of
    positive widths."""
    try:
        out = tuple(tuple(int(w) for w in s) for s in sizes)
    except TypeError:
        raise SystemExit(f"error: sizes must be a list of lists of widths, got {sizes!r}"
                         ) from None
    if len(out) < 2 or any(not s or min(s) < 1 for s in out):
        raise SystemExit("error: sizes needs at least two non-empty lists of widths >= 1, "
                         f"got {sizes!r}")
    return out


def main(argv: list[str]) -> int:
    args = parse_keys(argv, KEYS)
    settings = common(args)  # physics checked before sizes
    sizes = [list(s) for s in check_sizes(args.get("sizes", DEFAULT_SIZES))]
    return report("power_network", argv, "power_network", settings, "power_hidden", sizes,
                  label="power_hidden (pi_L1, V^L1)", noun="size")


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
