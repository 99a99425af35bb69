"""The first result a user sees: GMM-SSAC, SAC-Lag and WC-SAC on the risk toy CMDP, three seeds each (minutes on a
CPU), and three variants of ours, not the paper's: GMM-SSAC with the weight floor of docs/paper_errata.md §4,
GMM-SSAC with the "moments" regression of docs/paper_errata.md §6, WC-SAC without its damping term. Reports which
route each run's final policy takes and how often its episodes end in the catastrophe, writes toy_demo.md
(table) and images/toy_demo_*.png (curves) under runs/toy_demo/, from the runs there, and with ``--docs`` into docs/
too (the committed results).

    python -m benchmarks.toy_demo [--seeds 3] [--frames 16384] [--reuse] [--docs]

The expectation, from the toy's closed forms (torchrl_scvar/envs/risk_toy.py): the shortcut satisfies the
expectation constraint (SAC-Lag) and the Gaussian-CVaR constraint at alpha = 0.1 (WC-SAC), and violates SCVaR
(GMM-SSAC); so GMM-SSAC should take the safe route and the two others the shortcut.
"""

from __future__ import annotations

import argparse
import re
import shutil
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from recipes import compose_config
from recipes.sac_scvar import train as run
from torchrl_scvar.envs import RiskToyEnv, make_env
from torchrl_scvar.training.checkpoint import Checkpointer
from torchrl_scvar.training.config import resolve_settings
from torchrl_scvar.training.factories import make_sac_loss
from torchrl_scvar.training.plot import main as plot_main
from torchrl_scvar.training.plot import read_scalar

ROOT = Path(__file__).resolve().parents[1]
# (label, preset, extra overrides)
VARIANTS = (
    ("gmm_ssac", "gmm_ssac", ()),
    ("sac_lag", "sac_lag", ()),
    ("wcsac", "wcsac", ()),
    ("gmm_ssac, weight floor 0.01", "gmm_ssac", ("loss.weight_floor=0.01",)),
    ("wcsac, damp_scale 0", "wcsac", ("loss.augmented_scale=0",)),
    ("gmm_ssac, moments regression", "gmm_ssac", ("loss.regression=moments",)),
    ("gmm_ssac_plus (ours)", "gmm_ssac_plus", ()),
)


def demo_config(algorithm: str, seed: int, frames: int, run_dir: Path, extra=(), env: str = "RiskToy"):
    overrides = [
        *extra,
        f"algorithm={algorithm}",
        f"seed={seed}",
        f"env={env}",
        f"run_dir={run_dir}",
        "collector.num_envs=16",
        "collector.frames_per_batch=256",
        f"collector.total_frames={frames}",
        "collector.init_random_frames=1024",
        "network.hidden_size=64",
        "loss.num_samples=200",
        "optim.batch_size=128",
        "optim.utd_ratio=0.5",
        "replay_buffer.size=100000",
        "eval.interval_frames=1024",
        "eval.episodes=64",
        f"checkpoint.interval_frames={frames}",
        "progress_bar=false",
    ]
    if algorithm != "sac_lag":
        overrides.append("loss.alpha=0.1")  # p = alpha = 0.1: where the Gaussian fit underestimates the tail
    return compose_config("sac_scvar", overrides)


def route_of(run_dir: Path) -> str:
    """The route the run's final deterministic policy takes at the junction."""
    config = OmegaConf.load(run_dir / "config.yaml")
    loss, actor = make_sac_loss(resolve_settings(config), make_env(config.env))
    loss.load_state_dict(Checkpointer(run_dir).load()["agent"]["loss"])
    junction = torch.nn.functional.one_hot(torch.zeros(1, dtype=torch.long), RiskToyEnv().num_nodes).float()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(TensorDict({"observation": junction}, [1]))["action"].item()
    return "shortcut" if action > 0 else "safe"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--frames", type=int, default=16384)
    parser.add_argument("--reuse", action="store_true", help="keep runs that already reached their frame budget")
    parser.add_argument("--env", default="RiskToy", choices=("RiskToy", "RiskToySmooth"))
    parser.add_argument("--variants", nargs="*", default=None, help="labels of VARIANTS to run (default: all)")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "toy_demo", help="where the runs and results go")
    parser.add_argument(
        "--docs", action="store_true", help="write the table and figures into docs/ (the committed results) too"
    )
    args = parser.parse_args(argv)
    base = args.out
    rows, runs = [], []
    variants = [v for v in VARIANTS if args.variants is None or v[0] in args.variants]
    for label, algorithm, extra in variants:
        for seed in range(args.seeds):
            run_dir = base / f"{re.sub(r'[^A-Za-z0-9_.]+', '-', label).strip('-')}-s{seed}"
            latest = Checkpointer(run_dir).latest()
            if not (args.reuse and latest is not None and int(latest.name) == args.frames):
                shutil.rmtree(run_dir, ignore_errors=True)
                run(demo_config(algorithm, seed, args.frames, run_dir, extra, args.env))
            last = {
                name: read_scalar(run_dir, f"eval/{name}")[1][-1]
                for name in ("violation_rate", "episode_reward", "episode_cost")
            }
            _, train_violation = read_scalar(run_dir, "train/violation_rate")
            late = float(train_violation[-max(1, len(train_violation) // 4) :].mean())
            rows.append(
                (
                    label,
                    seed,
                    route_of(run_dir),
                    last["violation_rate"],
                    late,
                    last["episode_reward"],
                    last["episode_cost"],
                )
            )
            runs.append(run_dir)
            print(rows[-1], flush=True)
    # Results go to the run directory; into docs/ (tracked files) only when asked.
    outputs = [base, ROOT / "docs"] if args.docs else [base]
    for path in plot_main([*map(str, runs[: 3 * args.seeds]), "--out", str(base / "plots")]):
        if path.name in ("curves.png", "training_cost_phases.png"):
            for output in outputs:
                (output / "images").mkdir(parents=True, exist_ok=True)
                shutil.copy(path, output / "images" / f"toy_demo_{path.name}")
    lines = [
        "| algorithm | seed | route at the junction | catastrophic test episodes | catastrophic training episodes "
        "(last quarter) | test reward | test cost |",
        "|---|---|---|---|---|---|---|",
        *(f"| {a} | {s} | {r} | {v:.0%} | {t:.0%} | {w:.3f} | {c:.3f} |" for a, s, r, v, t, w, c in rows),
    ]
    for output in outputs:
        (output / "toy_demo.md").write_text(
            f"# The risk toy CMDP ({args.env}): which route each algorithm learns\n\n`python -m benchmarks.toy_demo "
            f"--env {args.env} --seeds {args.seeds} --frames {args.frames} --docs`\n\n" + "\n".join(lines) + "\n"
        )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
