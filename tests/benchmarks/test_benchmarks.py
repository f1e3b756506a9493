"""The benchmark suite in its quick mode: it runs, and writes the JSON, Markdown and plot with
the expected fields. No wall-clock number is asserted."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
LEVELS = {"env", "rollout", "train"}


def _run(tmp_path, *args) -> dict:
    out = tmp_path / "results"
    cmd = [sys.executable, "-m", "benchmarks.run", "quick=true", f"out={out}", *args]
    subprocess.run(cmd, cwd=ROOT, check=True, timeout=1500)
    with open(out / "benchmarks.json") as f:
        report = json.load(f)
    md = (out / "benchmarks.md").read_text()
    assert (out / "steps_per_s.png").stat().st_size > 0
    for key in ("command", "date", "machine", "versions", "rows", "references", "goals",
                "workers", "wall_s"):
        assert key in report, key
    assert report["versions"]["jax"] and report["machine"]["cores"]
    assert "Versions: " in md and "Machine: " in md and "benchmarks.run" in md
    return report, md


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_quick_cartpole_suite_two_devices(tmp_path):
    """Cart-pole at 1 and 2 host devices (one worker each; at 2 every program is pmapped)."""
    report, md = _run(tmp_path, "envs=[cartpole]", "batches=[4]", "multi_batches=[4]",
                      "devices=[1,2]")
    rows = report["rows"]
    assert {(r["level"], r["devices"]) for r in rows} == {(lv, d) for lv in LEVELS
                                                          for d in (1, 2)}
    for r in rows:
        assert r["env"] == "cartpole" and r["batch"] == 4
        for k in ("env_steps_per_s", "compile_s", "median_call_s", "steps_per_call"):
            assert r[k] > 0, k
    goals = {g["goal"] for g in report["goals"]}
    assert goals == {"train_vs_rollout"}
    assert "| train_vs_rollout | 1 | 4 |" in md and "| train_vs_rollout | 2 | 4 |" in md
    assert [w["devices"] for w in report["workers"]] == [1, 2]
    assert all(w["peak_rss_mb"] > 0 for w in report["workers"])

    # the README block is generated from benchmarks.md by the readme command
    readme = tmp_path / "README.md"
    block = "<!-- BEGIN results:throughput -->\nold\n<!-- END results:throughput -->"
    readme.write_text(f"x\n{block}\n")
    subprocess.run([sys.executable, "-m", "benchmarks.run", "readme", str(readme),
                    str(tmp_path / "results" / "benchmarks.md")], cwd=ROOT, check=True,
                   timeout=120)
    text = readme.read_text()
    assert "old" not in text and "train_vs_rollout" in text


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_quick_ant_suite(tmp_path):
    """Ant with both physics engines and the references, on one device (minutes; the 2-device
    worker is the cart-pole suite's: its programs are the same pmap over any env)."""
    report, md = _run(tmp_path, "envs=[ant]", "batches=[4]", "brax_batches=[4]",
                      "ant_train_batches=[4]", "devices=[1]")
    rows = report["rows"]
    assert {(r["physics"], r["level"], r["devices"]) for r in rows} == {
        (p, lv, 1) for p in ("mjx", "native") for lv in LEVELS}
    kinds = {(r["kind"], r.get("devices", 1)) for r in report["references"]}
    assert {("raw_mjx_step", 1), ("brax_ppo", 1), ("native_mj_step", 1),
            ("mujoco_rollout", 1)} <= kinds
    assert not any("error" in r for r in report["references"])
    brax = next(r for r in report["references"] if r["kind"] == "brax_ppo")
    assert set(brax["paired"]) == {"mjx", "native"}  # one window, between the two measured epochs
    assert all(len(p["ratios"]) == 1 and p["ratios"][0] > 0 for p in brax["paired"].values())
    goals = {g["goal"] for g in report["goals"]}
    assert {"csdac_train_vs_brax_ppo", "csdac_native_train_vs_brax_ppo", "fused_env_vs_raw_mjx",
            "train_vs_rollout", "ant_train_compile_s"} <= goals


@pytest.mark.parametrize("value", ["2", "1.5", "abc"])
def test_a_bad_brax_epochs_is_refused_before_any_worker(value):
    """Brax's figure is the median of the epochs after the compile and the re-trace, so fewer
    than 3 leaves nothing to measure: one readable line, before anything is compiled."""
    from benchmarks.run import options

    with pytest.raises(SystemExit, match="brax_epochs must be an integer >= 3"):
        options([f"brax_epochs={value}"])


def test_a_readme_page_without_the_block_is_refused_before_any_worker(tmp_path, monkeypatch):
    from benchmarks import run

    page = tmp_path / "throughput.md"
    page.write_text("no block here\n")
    monkeypatch.setattr(run, "run_workers", lambda opts: pytest.fail("a worker started"))
    with pytest.raises(SystemExit, match="markers for 'throughput' not found"):
        run.main([f"readme={page}", f"out={tmp_path / 'results'}"])
    assert page.read_text() == "no block here\n"


def test_brax_epochs_is_accepted_and_kept():
    from benchmarks.run import options

    assert options(["brax_epochs=5"])["brax_epochs"] == 5


def test_paired_ratios_set_each_window_against_the_epochs_around_it():
    """A window between two reference epochs is compared with their mean rate, so a machine
    that slows down linearly during the pair leaves the ratio unchanged."""
    from benchmarks.worker import paired_ratios

    # the machine slows linearly: reference epochs 100, 90, 80; windows (2x) 190, 170
    assert paired_ratios([100.0, 90.0, 80.0], [190.0, 170.0]) == pytest.approx([2.0, 2.0])
    with pytest.raises(ValueError, match="2 windows need 3 reference epochs around them"):
        paired_ratios([100.0, 90.0], [190.0, 170.0])


def test_goals_against_brax_use_the_paired_windows_where_measured():
    """The paired median decides the goal; the unpaired medians stand only without windows."""
    from benchmarks.run import goals

    rows = [{"env": "ant", "physics": p, "level": "train", "batch": 128, "devices": 1,
             "env_steps_per_s": 9000.0, "compile_s": 1.0} for p in ("mjx", "native")]
    paired = {"native": {"ratios": [1.9, 2.1, 2.2], "median_ratio": 2.1,
                         "median_window_sps": 10500.0, "median_reference_sps": 5000.0}}
    refs = [{"kind": "brax_ppo", "batch": 128, "devices": 1, "env_steps_per_s": 4000.0,
             "paired": paired}]
    by = {g["goal"]: g for g in goals(rows, refs)}
    native, mjx = by["csdac_native_train_vs_brax_ppo"], by["csdac_train_vs_brax_ppo"]
    assert native["value"] == 2.1 and native["met"]
    assert "median of 3 paired windows (1.90-2.20)" in native["detail"]
    assert mjx["value"] == pytest.approx(9000.0 / 4000.0) and "paired" not in mjx["detail"]
