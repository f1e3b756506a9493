"""Episode metrics and the grid's aggregation: hand-computed cases."""

import numpy as np
import pytest

from jaxcsdac.metrics import aggregate, episode_summary, pareto_mask, pareto_rows


def test_pareto_hand_cases():
    # dominated, ties, a single point
    assert pareto_mask(np.array([[1.0, 1.0]])).tolist() == [True]
    c = np.array([[1, 5], [2, 2], [5, 1], [3, 3], [2, 2], [1, 6]], float)
    assert pareto_mask(c).tolist() == [True, True, True, False, True, False]
    assert pareto_mask(np.array([[2, 2], [2, 3], [3, 2]], float)).tolist() == [
        True, False, False]

    def row(mu1, upd, pw, failed=0, div=0):
        return {"mu1": mu1, "mu2": 1.0, "mu3": 1.0, "updates_mean": upd,
                "mean_power_w_mean": pw, "failed_episodes": failed, "diverged_seeds": div}

    rows = [row(0.1, 10, 5), row(1, 5, 10), row(10, 1, 1, failed=2), row(3, 12, 12),
            row(5, 2, 2, div=1)]
    front = pareto_rows(rows)  # failed and diverged points are not candidates
    assert [r["mu1"] for r in front] == [1, 0.1]
    assert pareto_rows([row(1, 1, 1, failed=1)]) == []


def test_aggregate_means_and_stds_over_seeds():
    def point(seed, updates, failed, diverged=None):
        metrics = {k: 1.0 for k in ("delivered_updates", "mean_power_w", "mean_bs_power_w",
                                     "violations", "control_return", "network_return",
                                     "qos_ratio", "episode_length")}
        return {"mu1": 0.3, "mu2": 100.0, "mu3": 1.0, "seed": seed, "updates": updates,
                "failed_episodes": failed, "diverged": diverged, **metrics}

    (row,) = aggregate([point(0, 10.0, 1), point(1, 20.0, 0, "nan at 3")])
    assert row["seeds"] == 2 and row["failed_episodes"] == 1 and row["diverged_seeds"] == 1
    assert row["updates_mean"] == 15.0 and row["updates_std"] == 5.0


def test_episode_summary_per_step_means():
    sums = {"control_return": 10.0, "base_return": 8.0, "network_return": 5.0,
            "episode_length": 4.0, "updates": 2.0, "delivered_updates": 2.0,
            "violations": 1.0, "tx_energy": 2.0, "bs_energy": 4.0, "qos": 3.0, "speed": 6.0}
    out = episode_summary(sums)
    assert out["mean_speed"] == pytest.approx(1.5)
    assert out["mean_power_w"] == pytest.approx(0.5)
    assert out["mean_bs_power_w"] == pytest.approx(1.0)
    assert out["qos_ratio"] == pytest.approx(0.75)
    assert out["updates"] == 2.0
