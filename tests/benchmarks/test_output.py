"""A benchmark's two result files, side by side."""

import json

from benchmarks.output import write_results


def test_write_results(tmp_path, capsys):
    write_results(str(tmp_path / "r"), "b", {"meta": {"jax": "x"}, "rows": [1]}, "| a |")
    assert json.loads((tmp_path / "r" / "b.json").read_text())["rows"] == [1]
    assert (tmp_path / "r" / "b.md").read_text() == "| a |\n"
    assert capsys.readouterr().out == "| a |\n"
