"""What a cell's cost critic saw: the realized cost-to-go, and the critic read along test episodes and replay."""

import json
import math

import pytest
import torch

import experiments.critic_calibration as critic_calibration
import experiments.paper_runs as paper_runs
from recipes import ppo_scvar
from recipes.sac_scvar import train
from tests.training.helpers import toy_config


def test_the_cost_to_go_is_the_discounted_sum_of_the_costs_ahead():
    cost = torch.rand(40, generator=torch.Generator().manual_seed(0)).round()
    gamma = 0.9
    direct = torch.tensor([sum(gamma**k * float(c) for k, c in enumerate(cost[t:])) for t in range(len(cost))])
    assert torch.allclose(critic_calibration.discounted_cost_to_go(cost, gamma), direct, atol=1e-5)


def test_a_cells_critic_is_read_along_test_episodes_and_at_its_replay_pairs(tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results" / "paper"
    grid = paper_runs.Grid(
        tuple(paper_runs.Cell("RiskToy", algorithm, 0, 256, (), algorithm) for algorithm in ("sac", "sac_lag"))
    )
    for cell in grid.cells:
        train(toy_config(runs / cell.name, f"algorithm={cell.algorithm}"))
        (results / cell.name).mkdir(parents=True)
        summary = {"cell": cell.name, "label": cell.label}
        (results / cell.name / "summary.json").write_text(json.dumps(summary))
    written = critic_calibration.main(["--runs", str(runs), "--results", str(results)])
    assert written == [results / "RiskToy-sac_lag-s0-0k" / "critic.json"]  # sac has no cost critic
    numbers = json.loads(written[0].read_text())
    assert numbers["test_steps_known"] > 0 and numbers["replay_pairs"] > 0
    assert all(math.isfinite(v) for v in numbers.values() if isinstance(v, float))
    # SAC-Lag's risk is the expectation: its risk and its mean are one number.
    assert numbers["test_risk"] == pytest.approx(numbers["test_predicted_mean"])
    section = "\n".join(paper_runs.critic_section(results))
    assert "| RiskToy-sac_lag-s0-0k |" in section


def test_an_on_policy_cells_critic_is_read_along_test_episodes_and_it_has_no_replay_numbers(tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results" / "paper"
    cell = paper_runs.Cell("RiskToy", "ppo_lag", 0, 256, (), "ppo_lag", recipe="ppo_scvar")
    ppo_scvar.train(toy_config(runs / cell.name, "algorithm=ppo_lag", recipe="ppo_scvar"))
    (results / cell.name).mkdir(parents=True)
    (results / cell.name / "summary.json").write_text(json.dumps({"cell": cell.name, "label": cell.label}))
    (written,) = critic_calibration.main(["--runs", str(runs), "--results", str(results)])
    numbers = json.loads(written.read_text())
    assert numbers["test_steps_known"] > 0 and math.isfinite(numbers["test_predicted_mean"])
    assert numbers["replay_pairs"] == 0 and numbers["replay_risk_at_stored_actions"] is None
    row = next(line for line in paper_runs.critic_section(results) if line.startswith(f"| {cell.name} |"))
    assert "| - | - | d = " in row  # the replay's two columns
