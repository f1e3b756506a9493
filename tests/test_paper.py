"""The paper command end to end on a tiny cart-pole budget: every method on the same test
protocol, the JSON, the Markdown table with the margins, the figures; and its errors."""

import json
import os

import pytest

from jaxcsdac.cli import run_cli
from jaxcsdac.paper import PaperConfig, main, markdown, run_paper

TINY_TRAIN = {"num_envs": 16, "unroll_length": 16, "update_epochs": 2, "num_minibatches": 2,
              "hidden": [16, 16], "log_every": 2, "progress": False}


def test_a_page_without_the_block_is_refused_before_training(tmp_path, monkeypatch):
    page = tmp_path / "README.md"
    page.write_text("no block here\n")
    monkeypatch.setattr("jaxcsdac.paper.run_paper", lambda cfg: pytest.fail("trained"))
    with pytest.raises(SystemExit, match="markers for 'paper' not found"):
        main([f"readme={page}", f"out={tmp_path / 'paper'}"])
    assert page.read_text() == "no block here\n"


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_paper_cartpole_tiny(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("x\n<!-- BEGIN results:paper -->\nold\n<!-- END results:paper -->\ny\n")
    (tmp_path / "docs").mkdir()
    cfg = PaperConfig(out=str(tmp_path / "paper"), seeds=2, episodes=3,
                      cartpole_steps=16 * 16 * 2, parts=("cartpole",), readme=str(readme),
                      train=TINY_TRAIN)
    res = run_paper(cfg)
    cp = res["cartpole"]
    assert set(cp) >= {"csdac", "csdac_lambda0", "csdac_paper_form", "periodic",
                       "model_based", "margins_vs_model_based"}
    # the ablations: lambda fixed at 0; the paper form's lambda moved by its dual steps
    assert cp["csdac_lambda0"]["final_lambda"]["mean"] == 0.0
    assert cp["csdac"]["updates"]["n"] == 2 and cp["csdac"]["test_episodes"] == 6
    assert cp["model_based"]["over"] == "test episodes"
    # the UUB recovery test: LQR brings every displaced start back inside the bound
    rec = cp["model_based"]["recovery"]
    assert (rec["episodes"], rec["recovered"], rec["failed"]) == (3, 3, 0)
    assert 0 < rec["max_recovery_steps"] < 300
    # periodic sends an update at every step it is alive
    per = cp["periodic"]
    assert per["updates"]["mean"] == pytest.approx(per["episode_length"]["mean"])
    with open(tmp_path / "paper" / "paper_results.json") as f:
        assert json.load(f)["cartpole"]["csdac"]["updates"] == cp["csdac"]["updates"]
    text = readme.read_text()
    assert "old" not in text and "CSDAC against the model-based design" in text
    assert "| periodic (beta = 1) |" in text
    assert "| CSDAC, lambda = 0 |" in text and "| CSDAC, the paper's Lyapunov form |" in text
    assert "UUB recovery test (Definition 3)" in text
    assert f"| model-based disjoint | 3/3 | 0 | {rec['max_recovery_steps']} |" in text
    for fig in ("figures/cartpole_methods.png", "cartpole-csdac/figures/state_response.png",
                "cartpole-model-based/figures/state_response.png"):
        assert os.path.exists(tmp_path / "paper" / fig), fig
    # the README's figure, copied beside it under the block's name
    assert os.path.exists(tmp_path / "docs" / "paper_cartpole_methods.png")
    assert not os.path.exists(tmp_path / "docs" / "paper_ant_learning_curves.png")


@pytest.mark.parametrize("argv, needle", [
    (["seeds=0"], "seeds"), (["parts=[cartpole,car]"], "unknown part"),
    (["sigma=-1"], "sigma"), (["speed=2"], "unknown paper key"),
    (["train.num_envs=0"], "num_envs"), (["block=a/b"], "block"),
    (["train.speed_limit=-1"], "speed_limit"), (["train.total_env_steps=5"], "set by the paper"),
])
def test_paper_bad_input_is_one_line(argv, needle, capsys, tmp_path):
    code = run_cli(main, [f"out={tmp_path / 'p'}", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and needle in err[0], err


def test_markdown_reports_ant_rows():
    e = {k: {"mean": 1.0, "std": 0.5, "n": 2} for k in (
        "updates", "delivered_updates", "mean_power_w", "mean_bs_power_w", "violations",
        "episode_length", "control_return", "network_return", "qos_ratio")}
    ant = {"speed_limit": 0.5, "csdac": {**e, "over": "training seeds", "failed_episodes": 0,
                     "test_episodes": 100, "env_steps_per_seed": 1000},
           "sac": {**e, "over": "test episodes", "failed_episodes": 3, "test_episodes": 50,
                   "env_steps_per_seed": 500}}
    md = markdown({"ant": ant})
    assert "| CSDAC |" in md and "| SAC (Brax) |" in md and "3/50" in md
    assert "1 seed (± over episodes)" in md
    assert "**Ant, speed limit 0.5 m/s**" in md
    assert "UUB recovery" not in md  # no method was tested

    ant["sac"]["recovery"] = {"episodes": 50, "recovered": 12, "failed": 30,
                              "max_recovery_steps": 140, "mean_recovery_steps": 61.25,
                              "mean": {**{k: v["mean"] for k, v in e.items()},
                                       "updates": 300.0}}
    md = markdown({"ant": ant})
    assert "| SAC (Brax) | 12/50 | 30 | 140 | 61.2 | 300.0 | 1 |" in md
    assert "| CSDAC | — | — | — | — | — | — |" in md
