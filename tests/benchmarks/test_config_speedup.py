"""The one-key A/B benchmark: each value's training iteration timed in turn and set against
the first; every value checked before anything compiles. No wall-clock number is asserted."""

from __future__ import annotations

import json

import pytest

from benchmarks import config_speedup


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_config_speedup_times_each_value(tmp_path):
    argv = ["env=cartpole", "num_envs=4", "key=power_std_floor", "values=[0.0,0.01]",
            "rounds=2", "min_s=0", f"out={tmp_path}"]
    assert config_speedup.main(argv) == 0
    report = json.loads((tmp_path / "config_speedup_power_std_floor.json").read_text())
    assert report["meta"]["key"] == "power_std_floor"
    assert [r["power_std_floor"] for r in report["rows"]] == [0.0, 0.01]
    assert report["rows"][0]["speedup_vs_first"] == 1.0
    # interleaved: both programs called once per round, two rounds
    assert [r["calls"] for r in report["rows"]] == [2, 2]
    assert all(r["env_steps_per_s"] > 0 for r in report["rows"])
    md = (tmp_path / "config_speedup_power_std_floor.md").read_text()
    assert "benchmarks.config_speedup env=cartpole" in md and "| 0.01 |" in md
    assert "the first value's call time" in md


@pytest.mark.parametrize("argv, message", [
    (["batch=3"], "unknown key 'batch'"),
    (["values=[1,2]"], "key must name one trainer config key"),
    (["key=num_epochs"], "values needs a list of at least two"),
    (["key=num_epochs", "values=[2]"], "values needs a list of at least two"),
    (["key=num_epochs", "values=2"], "values needs a list of at least two"),
    (["key=num_envs", "values=[4,8]"], "'num_envs' is set by the benchmark"),
    (["key=num_epochs", "values=[1,2]", "physics=gpu"], "physics must be mjx or native"),
    (["key=bogus", "values=[1,2]"], "unknown config key 'bogus'"),
    # the second value is bad: caught before the first value's program compiles
    (["key=power_std_floor", "values=[0.0,-1.0]"], "power_std_floor: must be >= 0"),
])
def test_config_speedup_rejects_bad_input(argv, message, monkeypatch):
    def no_compile(*a, **k):
        raise AssertionError("compiled before the input was checked")

    monkeypatch.setattr(config_speedup, "train_program", no_compile)
    with pytest.raises(SystemExit, match=message):
        config_speedup.main(["env=cartpole", *argv])
