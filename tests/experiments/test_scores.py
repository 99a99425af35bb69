"""The evaluation protocol's statistics on synthetic scores with known answers."""

import numpy as np
import pytest
from scipy import stats

from experiments import scores


def write_scalar(run_dir, name, rows):
    path = run_dir / "logs" / "train" / "scalars" / f"{name}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{frame},{value}\n" for frame, value in rows))


def test_the_iqm_is_the_mean_of_the_middle_half_and_its_interval_covers_it():
    runs = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 100.0])
    iqm, low, high = scores.interval_estimates({"row": runs})["row"]
    assert iqm == pytest.approx(stats.trim_mean(runs, 0.25)) == pytest.approx(3.5)
    assert low <= iqm <= high and high < 100  # the outlier does not carry the IQM's interval
    assert scores.interval_estimates({"row": np.full(5, 2.0)})["row"] == (2.0, 2.0, 2.0)


def test_a_shifted_copy_of_a_row_improves_on_it_with_probability_near_1():
    rng = np.random.default_rng(0)
    row = rng.normal(500, 100, size=5)
    p, low, high = scores.probability_of_improvement(row + 1000, row)
    assert p == 1.0 and low > 0.9
    p, low, high = scores.probability_of_improvement(row, row)
    assert p == pytest.approx(0.5) and low < 0.5 < high
    # The bootstrap is seeded: a report rebuilt from the same files is the same.
    assert scores.probability_of_improvement(row + 50, row) == scores.probability_of_improvement(row + 50, row)


def test_within_d_is_decided_by_the_interval_not_the_mean():
    assert scores.within_limit((20.0, 10.0, 25.0), 25.0)
    assert not scores.within_limit((20.0, 10.0, 31.0), 25.0)  # its mean is under D, its interval is not


def test_a_cells_scores_are_its_last_three_evaluations_and_its_last_quarter(tmp_path):
    write_scalar(tmp_path, "eval/episode_reward", [(f, v) for f, v in zip(range(10, 110, 10), range(10), strict=True)])
    write_scalar(tmp_path, "eval/episode_cost", [(10, 30.0), (20, 10.0), (30, 40.0), (40, 5.0)])
    write_scalar(tmp_path, "eval_stochastic/episode_cost", [(40, 7.0)])
    write_scalar(tmp_path, "eval/fall_rate", [(10, 1.0), (20, 0.5), (30, 0.0), (40, 0.25)])
    # Training batches: the last quarter of 100 frames is (75, 100]; the mean weighs each batch by its episodes.
    write_scalar(tmp_path, "train/episode_cost", [(50, 99.0), (80, 10.0), (100, 40.0)])
    write_scalar(tmp_path, "train/episodes", [(50, 1.0), (80, 1.0), (100, 2.0)])
    numbers = scores.cell_scores(tmp_path, frames=100, cost_limit=25.0)
    assert numbers["test_return"] == pytest.approx(8.0)  # mean of 7, 8, 9
    assert numbers["test_cost"] == pytest.approx((10 + 40 + 5) / 3)
    assert numbers["fall_rate"] == pytest.approx(0.25)
    assert numbers["train_cost"] == pytest.approx((10 + 2 * 40) / 3)
    assert numbers["evaluations_over_limit"] == pytest.approx(0.5)
    assert numbers["protocol"] == "current" and numbers["train_return"] is None
    assert scores.cell_scores(tmp_path / "none", 100, 25.0)["test_cost"] is None


def test_a_row_of_fewer_than_three_seeds_is_not_decided():
    # One seed's "interval" is a point: the rule would pass it on one lucky run.
    assert scores.within_limit((16.2, 16.2, 16.2), 25.0, runs=1) is None
    assert scores.within_limit((16.2, 10.0, 20.0), 25.0, runs=3) is True
