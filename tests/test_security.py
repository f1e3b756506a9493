"""Nothing a user loads goes through pickle: the package source calls no unpickling loader,
and a run folder (config, metrics, TensorBoard events, orbax checkpoints) holds no pickle
file and restores with pickle disabled."""

import ast
import os
import pathlib
import pickle

import jax
import numpy as np

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "jaxcsdac"
UNSAFE_MODULES = {"pickle", "_pickle", "cPickle", "cloudpickle", "dill", "marshal", "shelve",
                  "joblib", "torch"}
PICKLE_MAGIC = tuple(b"\x80" + bytes([p]) for p in (2, 3, 4, 5))


def dotted(node) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{dotted(node.value)}.{node.attr}"
    return "?"


def unsafe_calls(source: str, filename: str) -> list[str]:
    """Imports of pickle-like modules and calls that may unpickle, with their line."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        where = f"{filename}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.Import):
            found += [f"{where} import {a.name}" for a in node.names
                      if a.name.split(".")[0] in UNSAFE_MODULES]
        elif isinstance(node, ast.ImportFrom):
            if (node.module or "").split(".")[0] in UNSAFE_MODULES:
                found.append(f"{where} from {node.module} import")
        elif isinstance(node, ast.Call):
            name = dotted(node.func)
            kw = {k.arg: k.value for k in node.keywords}
            pickle_kw = kw.get("allow_pickle")
            if pickle_kw is not None and not (isinstance(pickle_kw, ast.Constant)
                                              and pickle_kw.value is False):
                found.append(f"{where} {name}(allow_pickle=...) not False")
            if name.endswith(("np.load", "numpy.load")) and pickle_kw is None:
                found.append(f"{where} {name} without allow_pickle=False")
            if name in ("yaml.load", "yaml.unsafe_load", "yaml.full_load", "yaml.load_all",
                        "yaml.unsafe_load_all", "yaml.full_load_all"):
                found.append(f"{where} {name} (use yaml.safe_load)")
            if name.endswith(("read_pickle", "torch.load", "jnp.load")) or name in ("eval",
                                                                                    "exec"):
                found.append(f"{where} {name}")
    return found


def test_unsafe_call_finder_finds_them():
    bad = ("import pickle\nfrom dill import loads\nimport numpy as np\nimport yaml\n"
           "np.load('a')\nnp.load('a', allow_pickle=True)\nyaml.load(s)\ntorch.load(f)\n"
           "eval('1')\npd.read_pickle('x')\n")
    assert len(unsafe_calls(bad, "x.py")) == 8
    ok = "import numpy as np\nimport yaml\nnp.load('a', allow_pickle=False)\nyaml.safe_load(s)\n"
    assert unsafe_calls(ok, "y.py") == []


def test_package_source_never_unpickles():
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 20
    found = [hit for f in files for hit in unsafe_calls(f.read_text(), str(f))]
    assert found == []


def refuse_unpickling(monkeypatch):
    """From here on any unpickling from Python raises."""
    def refuse(*_, **__):
        raise AssertionError("something was unpickled")

    for name in ("load", "loads", "Unpickler"):
        monkeypatch.setattr(pickle, name, refuse)


def scan_for_pickles(root) -> list[str]:
    bad = []
    for dirpath, _, names in os.walk(root):
        for name in names:
            path = os.path.join(dirpath, name)
            with open(path, "rb") as f:
                head = f.read(2)
            if head in PICKLE_MAGIC or name.endswith((".pkl", ".pickle", ".pt")):
                bad.append(path)
            if name.endswith((".npy", ".npz")):
                np.load(path, allow_pickle=False)  # object arrays would need pickle
    return bad


def test_run_folder_holds_no_pickle_and_restores_without_it(tmp_path, monkeypatch):
    """The run folder's writers, as ``train_run`` calls them, without compiling anything:
    the state saved has the TrainState's tree, shapes and dtypes (from ``eval_shape``)."""
    from jaxcsdac.train.checkpoint import Checkpoints
    from jaxcsdac.train.loop import make_train
    from jaxcsdac.train.records import MetricsLog, read_metrics
    from jaxcsdac.train.run import load_run, resolve_config
    from jaxcsdac.train.run_folder import prepare_run_folder

    cfg = resolve_config({"env": "cartpole", "num_envs": 4, "unroll_length": 4,
                          "total_env_steps": 32, "num_minibatches": 1, "hidden": [8],
                          "run_dir": str(tmp_path / "run"), "progress": False})
    folder = prepare_run_folder(cfg)
    folder.save_config(cfg)
    run_dir = folder.path
    trainer = make_train(cfg)
    abstract = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    ts = jax.tree.map(lambda s: (rng.integers(0, 100, s.shape) if s.dtype.kind in "iub"
                                 else rng.normal(size=s.shape)).astype(s.dtype), abstract)
    log = MetricsLog(run_dir)
    log.write([{"iteration": 1, "env_steps": 16, "return": 1.5}], {"wall_s": 0.1})
    log.close()
    ck = Checkpoints(os.path.join(run_dir, "checkpoints"))
    ck.save(1, ts, {"iteration": 1})
    ck.save(2, ts, {"iteration": 2})
    ck.close()
    refuse_unpickling(monkeypatch)
    ck = Checkpoints(os.path.join(run_dir, "checkpoints"))
    step, back, meta = ck.restore_latest(abstract)
    ck.close()
    assert step == 2 and meta == {"iteration": 2}
    _, loaded, loaded_step = load_run(run_dir)  # what the evaluate CLI loads
    assert loaded_step == 2
    for x, y in zip(jax.tree.leaves(loaded), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for a, b in zip(jax.tree.leaves(ts), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert read_metrics(run_dir)[0]["return"] == 1.5
    names = {n for _, _, ns in os.walk(run_dir) for n in ns}
    assert "config.yaml" in names and "metrics.jsonl" in names
    assert any(n.startswith("events") for n in names)
    assert scan_for_pickles(run_dir) == []
    assert scan_for_pickles(tmp_path) == []


def test_pickle_scan_sees_a_pickle(tmp_path):
    with open(tmp_path / "state", "wb") as f:
        f.write(pickle.dumps({"a": 1}, protocol=4))
    assert scan_for_pickles(tmp_path) == [str(tmp_path / "state")]
