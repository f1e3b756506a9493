"""``report table``: one row per run folder (single or grid), from the files a run leaves."""

import json

import pytest

from jaxcsdac.evaluate import EVAL_METRICS
from jaxcsdac.report import main, run_overrides, run_row, write_block
from jaxcsdac.train.run import resolve_config
from jaxcsdac.train.run_folder import RunFolder


def single_run(path, overrides, episode_lengths, final_lambda, env="cartpole"):
    path.mkdir()
    RunFolder(str(path)).save_config(
        resolve_config({"env": env, "run_dir": str(path), **overrides}))
    n = len(episode_lengths)
    mean = {k: 1.0 for k in EVAL_METRICS}
    mean["episode_length"] = sum(episode_lengths) / n
    std = {k: 0.0 for k in EVAL_METRICS}
    (path / "eval.json").write_text(json.dumps({
        "episodes": n, "mean": mean, "std": std, "last_violation_step": None,
        "full_length_episodes": sum(x == 300 for x in episode_lengths)}))
    (path / "metrics.jsonl").write_text(
        json.dumps({"iteration": 0, "lambda": 5.0}) + "\n"
        + json.dumps({"iteration": 1, "lambda": final_lambda}) + "\n")
    return str(path)


def grid_folder(path, overrides, points):
    path.mkdir()
    RunFolder(str(path)).save_config(
        resolve_config({"env": "cartpole", "run_dir": str(path), **overrides}))
    with open(path / "grid_points.jsonl", "w") as f:
        for i, p in enumerate(points):
            row = {"point": i, "mu1": 0.3, "mu2": 100.0, "mu3": 1.0, "seed": i, "episodes": 10,
                   **{k: 0.0 for k in EVAL_METRICS}, **p}
            f.write(json.dumps(row) + "\n")
    return str(path)


def test_overrides_are_the_keys_away_from_the_env_defaults(tmp_path):
    run = single_run(tmp_path / "a", {"lyapunov": False, "seed": 3, "mu1": 0.5},
                     [300, 300], 0.0)
    assert run_overrides(run) == {"lyapunov": False, "mu1": 0.5}  # seed: not what it trained


def test_rows_single_and_grid(tmp_path):
    one = single_run(tmp_path / "one", {}, [300, 100, 300, 300], 2.5)
    r = run_row(one)
    assert r["episode_length"] == (250.0, 0.0) and r["final_lambda"] == (2.5, 0.0)
    assert (r["failed"], r["episodes"], r["seeds"]) == (1, 4, 1)
    grid = grid_folder(tmp_path / "g", {"periodic": True, "value_loss": "abs"}, [
        {"violations": 2.0, "final_lambda": 1.0, "failed_episodes": 0,
         "last_violation_step": 17},
        {"violations": 6.0, "final_lambda": 3.0, "failed_episodes": 4,
         "last_violation_step": None}])
    g = run_row(grid)
    assert g["violations"] == (4.0, 2.0) and g["final_lambda"] == (2.0, 1.0)
    assert (g["failed"], g["episodes"], g["seeds"]) == (4, 20, 2)
    assert (r["last_violation"], g["last_violation"]) == ("none", "17")

    readme = tmp_path / "README.md"
    readme.write_text("a\n<!-- BEGIN results:t -->\nold\n<!-- END results:t -->\nb\n")
    assert main(["table", str(readme), "t", f"single={one}", f"lambda = 0={grid}"]) == 0
    text = readme.read_text()
    assert "old" not in text
    assert "| single | (defaults) |" in text
    assert "| lambda = 0 | `periodic=true` `value_loss=abs` |" in text
    assert "4.0 ± 2.0" in text and "4/20" in text


def test_a_one_seed_grid_shows_its_means_without_a_spread(tmp_path):
    grid = grid_folder(tmp_path / "g", {}, [{"violations": 2.0, "final_lambda": 1.5,
                                             "failed_episodes": 1}])
    readme = tmp_path / "README.md"
    readme.write_text("<!-- BEGIN results:t -->\n<!-- END results:t -->\n")
    assert main(["table", str(readme), "t", f"one={grid}"]) == 0
    row = next(line for line in readme.read_text().splitlines() if line.startswith("| one |"))
    assert "±" not in row and "| 2.0 |" in row and "| 1.5 |" in row and "1/10" in row


def test_folders_of_one_config_pool_into_one_row_over_their_seeds(tmp_path):
    """LABEL=DIR,DIR,...: one-seed runs trained apart (single or one-point grids) give one
    row, mean ± std over the seeds; folders of another config or a seed twice: one line."""
    a = single_run(tmp_path / "a", {"seed": 38, "mu1": 0.5}, [300, 100], 2.0)
    b = grid_folder(tmp_path / "b", {"seed": 39, "mu1": 0.5}, [
        {"seed": 39, "episode_length": 300.0, "final_lambda": 4.0, "failed_episodes": 3,
         "last_violation_step": 250}])
    r = run_row(f"{a},{b}")
    assert r["seeds"] == 2 and r["over"] == "seeds"
    assert r["episode_length"] == (250.0, 50.0) and r["final_lambda"] == (3.0, 1.0)
    assert (r["failed"], r["episodes"], r["last_violation"]) == (4, 12, "250")
    assert r["overrides"] == {"mu1": 0.5}
    page = tmp_path / "p.md"
    page.write_text("<!-- BEGIN results:t -->\n<!-- END results:t -->\n")
    assert main(["table", str(page), "t", f"pooled={a},{b}"]) == 0
    assert "| pooled | `mu1=0.5` | 2,998,272 x 2 | 0.5 ± 0.5 | 0.5 ± 0.5 | 250 ± 50 |" \
        in page.read_text()
    other = single_run(tmp_path / "c", {"seed": 40, "mu1": 1.5}, [300], 2.0)
    with pytest.raises(SystemExit, match="not the config of"):
        run_row(f"{a},{other}")
    again = single_run(tmp_path / "d", {"seed": 38, "mu1": 0.5}, [300], 2.0)
    with pytest.raises(SystemExit, match="a seed twice"):
        run_row(f"{a},{again}")
    from jaxcsdac.report import power_row

    with pytest.raises(SystemExit, match="a seed twice"):  # the downlink table alike
        power_row(f"{a},{again}")
    (tmp_path / "d" / "eval.json").unlink()  # trained, never evaluated
    with pytest.raises(SystemExit, match="no eval.json"):
        run_row(str(tmp_path / "d"))


def test_a_grid_of_several_weights_is_refused(tmp_path):
    grid = grid_folder(tmp_path / "g", {}, [{"failed_episodes": 0, "final_lambda": 1.0},
                                            {"failed_episodes": 0, "final_lambda": 1.0,
                                             "mu1": 0.9}])
    with pytest.raises(SystemExit, match="several weight triples"):
        run_row(grid)


def test_a_missing_run_folder_is_one_line(tmp_path):
    page = tmp_path / "README.md"
    page.write_text("<!-- BEGIN results:t -->\n<!-- END results:t -->\n")
    with pytest.raises(SystemExit, match="not a run folder"):
        main(["table", str(page), "t", f"x={tmp_path / 'nothing'}"])


def test_a_page_without_the_block_is_refused_first_and_left_as_it_was(tmp_path):
    """Missing markers once truncated the page: the write opened it before the check."""
    page = tmp_path / "page.md"
    page.write_text("keep me\n<!-- BEGIN results:other -->\nold\n<!-- END results:other -->\n")
    before = page.read_text()
    for cmd in ("table", "power"):  # refused before the (missing) run is even read
        with pytest.raises(SystemExit, match="markers for 't' not found"):
            main([cmd, str(page), "t", f"x={tmp_path / 'nothing'}"])
    with pytest.raises(SystemExit, match="markers for 't' not found"):
        main([str(page), "t", str(tmp_path / "nothing")])
    with pytest.raises(SystemExit, match="markers for 't' not found"):
        write_block(str(page), "t", "new")
    assert page.read_text() == before and [p.name for p in tmp_path.iterdir()] == ["page.md"]
    with pytest.raises(SystemExit, match="page .*missing.md.*No such file"):
        main(["table", str(tmp_path / "missing.md"), "t", f"x={tmp_path / 'nothing'}"])
    write_block(str(page), "other", "new")
    assert page.read_text() == before.replace("\nold\n", "\nnew\n")
    assert [p.name for p in tmp_path.iterdir()] == ["page.md"]  # no temporary file left


def test_labels_split_at_the_last_equals_sign():
    from jaxcsdac.report import labelled_runs

    assert labelled_runs(["lambda <= 1=runs/a", "b=runs/b"]) == {"lambda <= 1": "runs/a",
                                                                  "b": "runs/b"}
    with pytest.raises(SystemExit, match="expected LABEL=RUN_DIR"):
        labelled_runs(["runs/a"])
    with pytest.raises(SystemExit, match="given twice"):
        labelled_runs(["x=runs/a", "x=runs/b"])


def test_compare_draws_labels_with_equals_and_refuses_a_missing_folder(tmp_path):
    one = single_run(tmp_path / "one", {}, [300], 1.0)
    (tmp_path / "one" / "metrics.jsonl").write_text("".join(
        json.dumps({"env_steps": 8192 * (i + 1), "return": float(i), "violations": 0.0,
                    "updates_per_episode": 3.0, "lambda": 1.0}) + "\n" for i in range(3)))
    out = tmp_path / "curves.png"
    assert main(["compare", str(out), f"lambda <= 1={one}"]) == 0
    assert out.stat().st_size > 0
    with pytest.raises(SystemExit, match="nothing.*not a run folder"):
        main(["compare", str(out), f"x={tmp_path / 'nothing'}"])


def test_compare_draws_the_named_training_metrics_and_refuses_one_never_logged(tmp_path):
    one = single_run(tmp_path / "one", {}, [300], 1.0)
    (tmp_path / "one" / "metrics.jsonl").write_text("".join(
        json.dumps({"env_steps": 8192 * (i + 1), "return": float(i), "update_rate": 0.5,
                    "entropy_h0": 0.1}) + "\n" for i in range(3)))
    out = tmp_path / "release.png"
    assert main(["compare", str(out), f"a={one}", "keys=[update_rate, entropy_h0]"]) == 0
    assert out.stat().st_size > 0
    with pytest.raises(SystemExit, match="'send_floor' is in no run's training log"):
        main(["compare", str(out), f"a={one}", "keys=[update_rate,send_floor]"])
    with pytest.raises(SystemExit, match="expected keys="):
        main(["compare", str(out), f"a={one}", "keys=[]"])


def _block(recovered, episodes, max_steps):
    """A pooled-form UUB recovery block as eval.json / grid rows hold it."""
    return {"episodes": episodes, "recovered": recovered, "failed": episodes - recovered,
            "max_recovery_steps": max_steps,
            "mean_recovery_steps": None if max_steps is None else max_steps / 2,
            "mean": {k: 1.0 for k in EVAL_METRICS}}


def test_recovery_columns_sum_over_seeds_and_old_folders_show_a_dash(tmp_path):
    old = single_run(tmp_path / "old", {}, [300, 300], 1.0)  # eval.json without the block
    new = single_run(tmp_path / "new", {}, [300, 300], 1.0)
    ev = json.loads((tmp_path / "new" / "eval.json").read_text())
    ev["recovery"] = _block(1, 2, 57)
    (tmp_path / "new" / "eval.json").write_text(json.dumps(ev))
    seeds = [{"failed_episodes": 0, "final_lambda": 1.0, "recovery": _block(9, 10, 40)},
             {"failed_episodes": 0, "final_lambda": 1.0, "recovery": _block(7, 10, 85)}]
    grid = grid_folder(tmp_path / "g", {}, seeds)
    none = grid_folder(tmp_path / "n", {}, [{"failed_episodes": 0, "final_lambda": 1.0,
                                            "recovery": _block(0, 10, None)}])
    assert run_row(old)["recovery"] is None
    assert run_row(grid)["recovery"]["recovered"] == 16
    readme = tmp_path / "README.md"
    readme.write_text("<!-- BEGIN results:t -->\n<!-- END results:t -->\n")
    assert main(["table", str(readme), "t", f"old={old}", f"new={new}", f"grid={grid}",
                 f"none={none}"]) == 0
    lines = {line.split(" | ")[0]: line for line in readme.read_text().splitlines()}
    assert lines["| old"].endswith("| — | — |")
    assert lines["| new"].endswith("| 1/2 | 57 |")
    assert lines["| grid"].endswith("| 16/20 | 85 |")
    assert lines["| none"].endswith("| 0/10 | none |")
    assert "| recovered | max recovery steps |" in readme.read_text()


def test_results_markdown_adds_the_recovery_line_when_tested(tmp_path):
    from jaxcsdac.report import results_markdown

    ev = {"episodes": 2, "mean": {k: 1.0 for k in EVAL_METRICS},
          "std": {k: 0.0 for k in EVAL_METRICS}, "delivery_ratio": 1.0,
          "full_length_episodes": 2, "episodes_all_delivered": 2}
    (tmp_path / "eval.json").write_text(json.dumps(ev))
    assert "UUB recovery" not in results_markdown(str(tmp_path))
    (tmp_path / "eval.json").write_text(json.dumps({**ev, "recovery": _block(3, 4, 61)}))
    md = results_markdown(str(tmp_path))
    assert "UUB recovery from displaced starts: 3/4 recovered (recovery steps: max 61, " \
           "mean 30.5); 1 failed" in md
    # the wall-time line names the CPU the run's timing.json recorded (older ones: none)
    timing = {"train_run_wall_s": 100.0, "eval_wall_s": 20.5, "backend": "cpu", "devices": 1}
    (tmp_path / "timing.json").write_text(json.dumps(timing))
    assert "**120 s** on" in results_markdown(str(tmp_path))
    assert "Some CPU" not in results_markdown(str(tmp_path))
    (tmp_path / "timing.json").write_text(json.dumps({**timing, "cpu": "Some CPU"}))
    assert "CPU cores (Some CPU, " in results_markdown(str(tmp_path))


def test_power_table_pools_seeds_and_refuses_an_unaudited_run(tmp_path, capsys):
    """``report power``: per seed ratio mean ± std and the worst seed's, updates delivered
    summed over seeds, the eMBB QoS gap of the worst seed; a run evaluated before the audit
    is one line naming the command that fixes it."""
    from jaxcsdac.report import power_row

    def seed(ratio, qos, ref, updates, delivered):
        return {"power_ratio": ratio, "embb_qos_ratio": qos, "reference_embb_qos_ratio": ref,
                "updates": updates, "delivered_updates": delivered, "mean_power_w": ratio,
                "reference_power_w": 1.0, "urllc_margin_db": 2.0 * ratio,
                "embb_margin_db": None, "failed_episodes": 0}

    grid = grid_folder(tmp_path / "g", {}, [seed(1.5, 0.98, 0.98, 40.0, 40.0),
                                            seed(2.5, 0.97, 0.98, 60.0, 59.0)])
    r = power_row(grid)
    assert r["seeds"] == 2 and r["power_ratio"] == (2.0, 0.5) and r["max_power_ratio"] == 2.5
    assert r["delivered"] == pytest.approx(99.0 / 100.0)
    assert r["qos_gap"] == pytest.approx(-0.01) and r["embb_margin_db"] is None
    assert r["urllc_margin_db"] == (4.0, 1.0)
    page = tmp_path / "p.md"
    page.write_text("<!-- BEGIN results:pw -->\n<!-- END results:pw -->\n")
    assert main(["power", str(page), "pw", f"g={grid}"]) == 0
    text = page.read_text()
    assert "| g | 2 | " in text and "| 2.00 ± 0.50 | 2.50 |" in text and "99.00%" in text
    assert "each the mean of its 10 test episodes" in text  # the grid's own count, not 50
    old = single_run(tmp_path / "old", {}, [300], 0.0)  # an eval.json without the audit
    with pytest.raises(SystemExit, match="evaluated before the downlink audit"):
        power_row(old)


def test_an_ant_table_shows_the_mean_speed_and_a_dash_where_it_was_not_recorded(tmp_path):
    new = single_run(tmp_path / "new", {}, [300, 300], 0.0, env="ant")
    ev = json.loads((tmp_path / "new" / "eval.json").read_text())
    ev["mean"]["mean_speed"], ev["std"]["mean_speed"] = 2.125, 0.25
    (tmp_path / "new" / "eval.json").write_text(json.dumps(ev))
    old = single_run(tmp_path / "old", {}, [300, 300], 0.0, env="ant")
    ev = json.loads((tmp_path / "old" / "eval.json").read_text())
    del ev["mean"]["mean_speed"], ev["std"]["mean_speed"]  # evaluated before it existed
    (tmp_path / "old" / "eval.json").write_text(json.dumps(ev))
    cart = single_run(tmp_path / "cart", {}, [300, 300], 0.0)
    rows = [{"failed_episodes": 0, "final_lambda": 0.0}] * 2
    grid = grid_folder(tmp_path / "g", {}, rows)
    for line in (lines := (tmp_path / "g" / "grid_points.jsonl").read_text().splitlines()):
        assert "mean_speed" in json.loads(line)
    (tmp_path / "g" / "grid_points.jsonl").write_text("\n".join(
        json.dumps({k: v for k, v in json.loads(x).items() if k != "mean_speed"})
        for x in lines) + "\n")
    assert run_row(grid)["mean_speed"][0] != run_row(grid)["mean_speed"][0]  # nan: a dash
    page = tmp_path / "page.md"
    page.write_text("<!-- BEGIN results:a -->\n<!-- END results:a -->\n"
                    "<!-- BEGIN results:c -->\n<!-- END results:c -->\n")
    assert main(["table", str(page), "a", f"new={new}", f"old={old}"]) == 0
    assert main(["table", str(page), "c", f"cart={cart}"]) == 0
    text = page.read_text()
    lines = {line.split(" | ")[0]: line for line in text.splitlines()}
    assert "| 2.12 ± 0.25 |" in lines["| new"] and "| — ± — |" in lines["| old"]
    assert text.count("mean_speed") == 2  # the Ant table's header and footer only
    assert lines["| cart"].count(" | ") == lines["| new"].count(" | ") - 1
