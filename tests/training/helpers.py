"""Small RiskToy configurations of the recipes for the tests."""

from pathlib import Path

from recipes import compose_config

RECIPES = Path(__file__).resolve().parents[2] / "recipes"

COMMON = [
    "env=RiskToy",
    "collector.num_envs=8",
    "collector.frames_per_batch=64",
    "collector.total_frames=256",
    "network.hidden_size=32",
    "loss.num_samples=32",
    "eval.interval_frames=128",
    "eval.episodes=8",
    "checkpoint.interval_frames=128",
    "progress_bar=false",
]
TOY = {
    "sac_scvar": [
        *COMMON,
        "collector.init_random_frames=64",
        "optim.batch_size=64",
        "optim.utd_ratio=0.25",
        "replay_buffer.size=2000",
    ],
    "ppo_scvar": [*COMMON, "optim.num_epochs=2", "optim.minibatch_size=32"],
}


def toy_command_line(recipe="sac_scvar", algorithm="gmm_ssac"):
    """The toy overrides a command line of ``algorithm`` may pass: the recipe refuses options its preset does not
    read, so a preset without a GMM critic gets no ``loss.num_samples``."""
    from torchrl_scvar.objectives import ALGORITHMS, PPO_ALGORITHMS

    gmm = {**ALGORITHMS, **PPO_ALGORITHMS}[algorithm].cost_critic == "gmm"
    return [o for o in TOY[recipe] if gmm or not o.startswith("loss.num_samples=")]


def toy_config(run_dir, *overrides, recipe="sac_scvar"):
    """The recipe's configuration as Hydra composes it, with the toy overrides."""
    return compose_config(recipe, [*TOY[recipe], f"run_dir={run_dir}", *overrides])
