"""Imports run one way: configuration and metrics -> envs -> agents -> train -> evaluation,
baselines, paper, report, CLIs -> benchmarks. An import (at module level or inside a
function) never points to a higher floor; agents import nothing of envs (they see sizes,
not env objects); and no two modules import each other, directly or around a cycle."""

import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Floor of each module, by the longest matching prefix (train.__main__ is a CLI).
FLOORS = {
    "jaxcsdac.config": 0, "jaxcsdac.metrics": 0,
    "jaxcsdac.envs": 1,
    "jaxcsdac.agents": 2,
    "jaxcsdac.train": 3,
    "jaxcsdac.evaluate": 4, "jaxcsdac.sweep": 4, "jaxcsdac.baselines": 4,
    "jaxcsdac.paper": 4, "jaxcsdac.report": 4, "jaxcsdac.plots": 4, "jaxcsdac.cli": 4,
    "jaxcsdac.train.__main__": 4,
    "jaxcsdac": 0,  # the package's own __init__
    "benchmarks": 5,
}


def floor(module: str) -> int:
    best = max((p for p in FLOORS if module == p or module.startswith(p + ".")), key=len)
    return FLOORS[best]


def module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool) -> set[str]:
    """Every project module named by an import statement anywhere in ``source``."""
    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the importing module's package
                base = module.split(".")
                base = base if is_package else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.add(target)
            # ``from jaxcsdac.envs import ofdma`` imports the module jaxcsdac.envs.ofdma
            out |= {f"{target}.{a.name}" for a in node.names}
    return {m for m in out if m.split(".")[0] in ("jaxcsdac", "benchmarks")}


def project_graph() -> dict[str, set[str]]:
    files = sorted((ROOT / "jaxcsdac").rglob("*.py")) + sorted((ROOT / "benchmarks").glob("*.py"))
    names = {module_name(f): f for f in files}
    graph = {}
    for name, f in names.items():
        targets = imports_of(f.read_text(), name, f.name == "__init__.py")
        graph[name] = {t for t in targets if t in names and t != name}
    return graph


def violations(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for mod, targets in graph.items():
        for t in sorted(targets):
            if floor(t) > floor(mod):
                bad.append(f"{mod} (floor {floor(mod)}) imports {t} (floor {floor(t)})")
            if floor(mod) == 2 and floor(t) == 1:
                bad.append(f"{mod} imports {t}: agents see sizes, not envs")
    return bad


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Import cycles among modules (a package's __init__ re-exporting its own submodules
    is not one: the edge from a submodule up to its package is left out)."""
    def edges(m):
        return {t for t in graph[m] if not m.startswith(t + ".")}

    found, state = [], {}

    def visit(m, stack):
        state[m] = 1
        stack.append(m)
        for t in sorted(edges(m)):
            if state.get(t) == 1:
                found.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t, stack)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    return found


def test_no_import_points_to_a_higher_floor():
    graph = project_graph()
    assert "jaxcsdac.train.loop" in graph and "jaxcsdac.envs.icps" in graph
    assert violations(graph) == []


def test_no_import_cycles():
    assert cycles(project_graph()) == []


@pytest.mark.parametrize("mod, target", [
    ("jaxcsdac.envs.icps", "jaxcsdac.agents.csdac"),  # env knows the agent
    ("jaxcsdac.train.run", "jaxcsdac.evaluate"),  # train reaches up to evaluation
    ("jaxcsdac.agents.csdac", "jaxcsdac.envs.icps"),  # agent holds an env object
    ("jaxcsdac.evaluate", "benchmarks.run"),
])
def test_the_check_catches_a_wrong_import(mod, target):
    graph = project_graph()
    graph[mod] = graph[mod] | {target}
    assert violations(graph)


def test_the_check_catches_a_cycle_and_reads_function_level_imports():
    src = "def f():\n    from jaxcsdac.evaluate import x\n"
    assert "jaxcsdac.evaluate" in imports_of(src, "jaxcsdac.train.run", False)
    assert imports_of("from . import ofdma", "jaxcsdac.envs", True) >= {"jaxcsdac.envs.ofdma"}
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}}
    assert cycles(graph) == [["a", "b", "c", "a"]]


# The lazy imports kept on purpose (each file says why beside it): the Ant plant (MuJoCo and
# MJX) off the cart-pole path, Brax's SAC off every other path, Brax's MJCF loader.
LAZY = {("jaxcsdac/envs/__init__.py", "jaxcsdac.envs.ant"),
        ("jaxcsdac/baselines/__init__.py", "jaxcsdac.baselines"),
        ("jaxcsdac/paper.py", "jaxcsdac.baselines.sac"),
        ("jaxcsdac/envs/ant.py", "brax.io")}


def function_level_imports() -> set[tuple[str, str]]:
    out = set()
    for f in sorted((ROOT / "jaxcsdac").rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for inner in ast.walk(node):
                    if isinstance(inner, ast.ImportFrom):
                        out.add((str(f.relative_to(ROOT)), inner.module or ""))
                    elif isinstance(inner, ast.Import):
                        out |= {(str(f.relative_to(ROOT)), a.name) for a in inner.names}
    return out


def test_imports_sit_at_module_level_but_the_documented_lazy_ones():
    assert function_level_imports() == LAZY


def test_the_cart_pole_path_imports_neither_mujoco_nor_brax():
    """What the lazy imports are for: the train CLI and a cart-pole trainer (config
    validation included, which names the Ant's keys) in a fresh interpreter."""
    code = ("import sys\n"
            "from jaxcsdac.train.__main__ import main\n"
            "from jaxcsdac.train.loop import make_train\n"
            "from jaxcsdac.train.run import resolve_config\n"
            "make_train(resolve_config({'env': 'cartpole'}))\n"
            "print(sorted(m for m in ('mujoco', 'brax') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout

