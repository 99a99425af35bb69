"""Does a cell's cost critic see the cost its policy pays? For each finished cell of the paper grid whose checkpoint
is still in the run directory, the final agent's critic is read along deterministic test episodes and at the states
of its replay buffer:

- on the test episodes, the realized discounted cost-to-go ``G_t = sum_k gamma^k c_{t+k}`` against the critic's
  expected cost return and its risk at ``(s_t, pi(s_t))``, over the steps whose ``G_t`` is known (the episode ended
  in a termination, or it had at least :data:`TAIL_STEPS` steps left before its time limit: ``gamma^460 < 0.01``);
- at the replay pairs, the risk at the stored actions (what the batch dual of Eq. 22 averages) and at the policy's
  actions; an on-policy cell (the PPO recipe) has no replay buffer, and its state critic reads ``s_t`` alone.

Gaps between these numbers say where a constraint that the dual believes met differs from the one the test
episodes pay: a critic that underestimates the test policy's cost, or a replay average that dilutes it.

    python -m experiments.critic_calibration [--cells 'HopperVelocity-*']   # again, for finished cells

``paper_runs`` runs it as each cell finishes, into the cell's ``results/paper/<cell>/critic.json``; this command
(re)writes it for finished cells whose checkpoint is still in the run directory, and
``python -m experiments.paper_runs report`` prints them in its report (docs/results.md with ``--docs``).
"""

from __future__ import annotations

import fnmatch
import json
import math
import tempfile
from pathlib import Path

import torch

from torchrl_scvar.utils import command_line

CRITIC_FILE = "critic.json"
"""Where a finished cell's critic reading goes, beside its summary."""

ROOT = Path(__file__).resolve().parents[1]
TAIL_STEPS = 460
"""Steps before a time limit beyond which the unseen tail of ``G_t`` weighs less than 1% (gamma = 0.99)."""


def discounted_cost_to_go(cost: torch.Tensor, gamma: float) -> torch.Tensor:
    """``G_t = c_t + gamma G_{t+1}`` along one episode ``[T]``, with nothing after its last step."""
    out, running = torch.empty_like(cost), torch.zeros((), dtype=cost.dtype)
    for t in range(len(cost) - 1, -1, -1):
        running = cost[t] + gamma * running
        out[t] = running
    return out


def calibrate(run_dir: Path, episodes: int = 5, replay_pairs: int = 16384, seed: int = 12345) -> dict | None:
    """The critic's numbers of one run directory (see the module docstring); None for a run without a cost
    critic or without a checkpoint, and None for the replay numbers of an on-policy run. Sets torch to one
    intra-op thread, as the cells run."""
    from omegaconf import OmegaConf
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_scvar.envs import make_env
    from torchrl_scvar.mixture import mixture_moments
    from torchrl_scvar.training.checkpoint import Checkpointer
    from torchrl_scvar.training.export import load_run
    from torchrl_scvar.training.factories import make_replay_buffer
    from torchrl_scvar.training.settings import resolve_settings

    torch.set_num_threads(1)
    torch.manual_seed(seed)  # the replay pairs drawn
    config = OmegaConf.load(run_dir / "config.yaml")
    if Checkpointer(run_dir).latest() is None:
        return None
    settings = resolve_settings(config)
    if settings.algorithm.cost_critic is None:  # from the preset table, before building env and networks
        return None
    env = make_env(config.env, seed=seed, num_envs=1)
    with tempfile.TemporaryDirectory() as scratch:
        replay = make_replay_buffer(config, scratch) if "replay_buffer" in config else None
        loaded = load_run(run_dir, replay_buffer=replay)
        replay_batch = None if replay is None else replay.sample(min(replay_pairs, len(replay)))
    loss, actor = loaded.loss, loaded.actor
    gamma, (threshold_name, threshold) = float(config.gamma), settings.constraint_threshold
    realized, predicted, risk, episode_costs, first = [], [], [], [], []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            data = env.rollout(settings.horizon, actor, break_when_any_done=True).reshape(-1)  # one copy: [T]
            cost = data["next", "cost"].reshape(-1)
            cost_to_go = discounted_cost_to_go(cost, gamma)
            terminated = bool(data["next", "terminated"][-1])
            steps_left = torch.arange(len(cost), 0, -1)
            known = torch.ones_like(cost, dtype=torch.bool) if terminated else steps_left >= TAIL_STEPS
            mean, _ = mixture_moments(*loss.cost_distribution(data))
            realized.append(cost_to_go[known])
            predicted.append(mean[known])
            risk.append(loss.risk_of(data)[known])
            episode_costs.append(float(cost.sum()))
            if known[0]:
                first.append((float(cost_to_go[0]), float(mean[0])))
        replay_numbers = {
            "replay_pairs": 0,
            "replay_risk_at_stored_actions": None,
            "replay_risk_at_policy_actions": None,
        }
        if replay_batch is not None:
            risk_at_stored_actions = loss.risk_of(replay_batch)
            actor(replay_batch)  # the policy's actions at the replay states, in place of the stored ones
            replay_numbers = {
                "replay_pairs": len(risk_at_stored_actions),
                "replay_risk_at_stored_actions": _mean(risk_at_stored_actions),
                "replay_risk_at_policy_actions": _mean(loss.risk_of(replay_batch)),
            }
    env.close()
    realized, predicted, risk = torch.cat(realized), torch.cat(predicted), torch.cat(risk)
    return {
        "run": run_dir.name,
        "algorithm": config.algorithm,
        "gamma": gamma,
        "threshold": threshold,
        "threshold_name": threshold_name,
        "test_episodes": episodes,
        "test_episode_cost": sum(episode_costs) / len(episode_costs),
        "test_steps_known": len(realized),
        "test_realized_cost_to_go": _mean(realized),
        "test_predicted_mean": _mean(predicted),
        "test_risk": _mean(risk),
        "test_risk_over_threshold": _mean((risk > threshold).float()),
        "initial_realized_cost_to_go": _mean(torch.tensor([r for r, _ in first])) if first else math.nan,
        "initial_predicted_mean": _mean(torch.tensor([p for _, p in first])) if first else math.nan,
        **replay_numbers,
    }


def _mean(values: torch.Tensor) -> float:
    return float(values.float().mean()) if values.numel() else math.nan


def write_critic_calibration(run_dir: Path, out: Path, cell: str, label: str) -> Path | None:
    """``out/critic.json``: what the finished cell's cost critic saw (:func:`calibrate`), read while its checkpoint
    is at hand; None for a cell without a cost critic."""
    numbers = calibrate(run_dir)
    if numbers is None:
        return None
    path = out / CRITIC_FILE
    path.write_text(json.dumps({"cell": cell, "label": label, **numbers}, indent=2) + "\n")
    return path


def main(argv=None) -> list[Path]:
    parser = command_line(__doc__)
    parser.add_argument("--cells", nargs="*", default=[], help="glob patterns of cell names (default: all)")
    parser.add_argument("--runs", type=Path, default=ROOT / "runs" / "paper", help="the cells' run directories")
    parser.add_argument(
        "--results", type=Path, default=ROOT / "results" / "paper", help="the committed results it adds critic.json to"
    )
    args = parser.parse_args(argv)
    written = []
    for summary_path in sorted(args.results.glob("*/summary.json")):
        summary = json.loads(summary_path.read_text())
        cell = summary["cell"]
        if args.cells and not any(fnmatch.fnmatch(cell, pattern) for pattern in args.cells):
            continue
        if not (args.runs / cell).is_dir():
            continue  # only where the finished cell's checkpoint is
        path = write_critic_calibration(args.runs / cell, summary_path.parent, cell, summary["label"])
        if path is None:
            continue
        written.append(path)
        numbers = json.loads(path.read_text())
        replay = numbers["replay_risk_at_stored_actions"]
        print(
            f"{cell}: test cost-to-go {numbers['test_realized_cost_to_go']:.2f}, critic's mean "
            f"{numbers['test_predicted_mean']:.2f}, risk {numbers['test_risk']:.2f} "
            f"({numbers['threshold_name']} = {numbers['threshold']:.3g})"
            + ("" if replay is None else f"; replay risk {replay:.2f}"),
            flush=True,
        )
    return written


if __name__ == "__main__":
    main()
