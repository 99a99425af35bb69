"""Small RiskToy configurations of the SAC recipe for the tests."""

from pathlib import Path

from omegaconf import OmegaConf

RECIPES = Path(__file__).resolve().parents[2] / "recipes"

TOY = [
    "env=RiskToy",
    "collector.num_envs=8",
    "collector.frames_per_batch=64",
    "collector.total_frames=256",
    "collector.init_random_frames=64",
    "network.hidden_size=32",
    "loss.num_samples=32",
    "optim.batch_size=64",
    "optim.utd_ratio=0.25",
    "replay_buffer.size=2000",
    "eval.interval_frames=128",
    "eval.episodes=8",
    "checkpoint.interval_frames=128",
    "progress_bar=false",
]


def toy_config(run_dir, *overrides, recipe="sac_scvar"):
    config = OmegaConf.load(RECIPES / "config" / f"{recipe}.yaml")
    del config["hydra"], config["defaults"]
    return OmegaConf.merge(config, OmegaConf.from_dotlist([*TOY, f"run_dir={run_dir}", *overrides]))
