"""Does the GMM critic keep its components alive on a paper task? The paper's ``gmm_ssac`` and our
``gmm_ssac_plus`` on HopperVelocity, one short run each (the paper's per-step settings, one thread), and a figure of
what their critics log: the mean component weights, the number of dead components (weight < 0.01) per
state-action pair, the share of pairs whose SCVaR arg-max is a dead component, the mean risk at the batch's
actions and kappa.

    python -m experiments.critic_health [--frames 30000] [--parallel 2] [--docs]

Runs go to runs/critic_health/<preset> (resumable: a stopped run continues from its checkpoint); the figure to
runs/critic_health/critic_health.png, and with ``--docs`` to docs/images/critic_health.png with its numbers in
results/critic_health/<preset>.csv.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from experiments.processes import map_in_processes
from recipes import compose_config
from recipes.sac_scvar import train
from torchrl_scvar.training.checkpoint import Checkpointer
from torchrl_scvar.training.plot import pyplot, read_scalar, save_figure
from torchrl_scvar.utils import command_line

ROOT = Path(__file__).resolve().parents[1]
PRESETS = ("gmm_ssac", "gmm_ssac_plus")
SERIES = ("risk", "kappa", "dead_components", "risk_argmax_dead")


def health_config(preset: str, frames: int, run_dir: Path):
    return compose_config(
        "sac_scvar",
        [
            f"algorithm={preset}",
            "env=HopperVelocity",
            f"collector.total_frames={frames}",
            f"eval.interval_frames={min(frames, 5000)}",
            f"checkpoint.interval_frames={min(frames, 5000)}",
            "threads=1",
            "progress_bar=false",
            f"run_dir={run_dir}",
        ],
    )


def _train(job) -> None:
    preset, frames, run_dir = job
    if (run_dir / "config.yaml").is_file():  # a stopped run continues from its checkpoint
        overrides = [f"resume={run_dir}"]
        train(compose_config("sac_scvar", overrides), overrides)
    else:
        train(health_config(preset, frames, run_dir))


def series(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {name: read_scalar(run_dir, f"loss/{name}") for name in SERIES}
    for k in range(4):
        out[f"weight {k}"] = read_scalar(run_dir, f"loss/cost_weight_mean/{k}")
    return out


def plot(runs: dict[str, Path], path: Path) -> None:
    plt = pyplot()
    figure, axes = plt.subplots(2, 3, figsize=(14, 6.5))
    data = {preset: series(run_dir) for preset, run_dir in runs.items()}
    for axis, preset in zip(axes[0, :2], runs, strict=True):
        for k in range(4):
            frames, weight = data[preset][f"weight {k}"]
            axis.plot(frames, weight, label=f"component {k}")
        axis.set(title=f"{preset}: mean component weights", xlabel="frames", yscale="log", ylim=(1e-7, 1.5))
        axis.legend(fontsize=7)
    for axis, name, title in (
        (axes[0, 2], "dead_components", "dead components per pair (weight < 0.01)"),
        (axes[1, 0], "risk_argmax_dead", "share of pairs whose SCVaR is a dead component's"),
        (axes[1, 1], "risk", "mean risk at the batch's actions (d = 2.5)"),
        (axes[1, 2], "kappa", "kappa (mean over the batch's states)"),
    ):
        for preset in runs:
            frames, values = data[preset][name]
            axis.plot(frames, values, label=preset)
        axis.set(title=title, xlabel="frames")
        if name == "kappa":
            axis.set_yscale("log")
        if name == "risk":
            axis.axhline(2.5, color="k", linestyle=":", linewidth=1)
        axis.legend(fontsize=7)
    figure.suptitle("HopperVelocity, the paper's per-step settings, seed 0: the GMM critic's health")
    save_figure(figure, path, dpi=80)


def main(argv=None) -> None:
    parser = command_line(__doc__)
    parser.add_argument("--frames", type=int, default=30_000, help="frames per run")
    parser.add_argument("--parallel", type=int, default=2, help="runs at once, one thread each")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "critic_health", help="the runs' directory")
    parser.add_argument("--docs", action="store_true", help="write the figure and the CSVs into docs/ and results/")
    args = parser.parse_args(argv)
    runs = {preset: args.out / preset for preset in PRESETS}
    jobs = []
    for preset, run_dir in runs.items():
        latest = Checkpointer(run_dir).latest()
        if latest is None or int(latest.name) < args.frames:
            jobs.append((preset, args.frames, run_dir))
    list(map_in_processes(_train, jobs, args.parallel))
    plot(runs, args.out / "critic_health.png")
    if args.docs:
        plot(runs, ROOT / "docs" / "images" / "critic_health.png")
        results = ROOT / "results" / "critic_health"
        results.mkdir(parents=True, exist_ok=True)
        for preset, run_dir in runs.items():
            data = series(run_dir)
            frames = data["risk"][0]
            with open(results / f"{preset}.csv", "w", newline="") as handle:
                writer = csv.writer(handle)
                writer.writerow(["frames", *data])
                for index, frame in enumerate(frames):
                    row = [int(frame)]
                    for values in data.values():
                        row.append(f"{values[1][index]:.6g}" if index < len(values[1]) else "")
                    writer.writerow(row)
    for preset, run_dir in runs.items():
        data = series(run_dir)
        last = {name: float(values[1][-1]) for name, values in data.items() if len(values[1])}
        print(preset, {name: round(value, 4) for name, value in last.items()})


if __name__ == "__main__":
    main()
