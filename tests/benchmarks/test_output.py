"""A benchmark's two result files, side by side."""

import json

import pytest

from benchmarks.output import parse_keys, run_meta, write_results


def test_write_results(tmp_path, capsys):
    write_results(str(tmp_path / "r"), "b", {"meta": {"jax": "x"}, "rows": [1]}, "| a |")
    assert json.loads((tmp_path / "r" / "b.json").read_text())["rows"] == [1]
    assert (tmp_path / "r" / "b.md").read_text() == "| a |\n"
    assert capsys.readouterr().out == "| a |\n"


def test_parse_keys_names_an_unknown_key():
    assert parse_keys(["rounds=2", "out=x"], ("rounds", "out")) == {"rounds": 2, "out": "x"}
    with pytest.raises(SystemExit, match="unknown key 'batch'; known: rounds, out"):
        parse_keys(["batch=3"], ("rounds", "out"))


def test_run_meta_ends_with_the_command_that_wrote_it():
    import jax

    meta = run_meta("last_chunk", ["env=cartpole", "out=a b"], env="cartpole")
    assert list(meta) == ["machine", "jax", "env", "command"]
    assert meta["jax"] == jax.__version__ and meta["env"] == "cartpole"
    assert meta["command"] == "python -m benchmarks.last_chunk env=cartpole 'out=a b'"
