"""What went with the late return drops of ``gmm_ssac_measured`` on AntVelocity: two of its three grid seeds lost
800-1000 of test return at their last evaluation. Beside ``sac_lag``'s seeds (TorchRL's entropy target), a figure
of what the runs' full logs hold and the grid's committed results leave out: the reward critic's loss, the policy's
entropy, the cost critic's loss and risk reading, the largest state-wise multiplier and the dead components.

    python -m experiments.late_drops [--runs runs/paper]

With ``--runs``, the series are first copied from the grid's run directories to results/late_drops/<cell> (the
run-directory layout, so :func:`~torchrl_scvar.training.plot.read_scalar` reads both); the figure,
docs/images/late_drops.png, is always drawn from results/late_drops, so it regenerates without the runs.
"""

from __future__ import annotations

from pathlib import Path

from experiments.paper_runs import CSV_LOGS, GRID
from torchrl_scvar.training.plot import label_colours, pyplot, read_scalar, save_figure
from torchrl_scvar.utils import command_line

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results" / "late_drops"
CELLS = {  # cell: (row label, seed)
    "AntVelocity-gmm_ssac_measured-s1-100k": ("gmm_ssac_measured", 1),
    "AntVelocity-gmm_ssac_measured-s2-100k": ("gmm_ssac_measured", 2),
    "AntVelocity-sac_lag-s0-100k": ("sac_lag", 0),
    "AntVelocity-sac_lag-s1-100k": ("sac_lag", 1),
}
PANELS = (  # scalar, title, y scale
    ("eval/episode_reward", "test return (deterministic policy)", "linear"),
    ("eval/fall_rate", "test episodes that fell", "linear"),
    ("loss/loss_qvalue", "reward critic's loss", "log"),
    ("loss/entropy", "policy entropy (target: dotted)", "linear"),
    ("loss/loss_cost_critic", "cost critic's loss", "log"),
    ("loss/risk", "cost critic's risk at the batch's actions", "symlog"),
    ("loss/kappa_max", "largest state-wise multiplier kappa(s)", "log"),
    ("loss/dead_cvar_max", "largest CVaR of a dead component", "symlog"),
    ("loss/risk_argmax_dead", "share of states whose largest CVaR is a dead component's", "linear"),
)
KEPT = (*(name for name, _, _ in PANELS), "loss/kappa", "loss/lambda", "train/episode_reward", "train/episode_cost")
"""What results/late_drops keeps of each run: the panels' scalars and what docs/losses.md quotes beside them."""
ENTROPY_TARGETS = {"gmm_ssac_measured": -16.0, "sac_lag": -8.0}
"""-2 and TorchRL's -1 per action dimension, Ant's 8."""


def copy_series(runs: Path, results: Path = RESULTS) -> list[Path]:
    """Copy each cell's :data:`KEPT` scalars from ``runs/<cell>`` to ``results/<cell>``; a scalar a run never logged
    (``sac_lag`` has no state-wise multiplier) is left out. Returns the files written."""
    missing = [cell for cell in CELLS if not (runs / cell / CSV_LOGS).is_dir()]
    if missing:
        raise FileNotFoundError(f"--runs {runs}: no logs of {', '.join(missing)} (under <cell>/{CSV_LOGS})")
    written = []
    for cell in CELLS:
        for name in KEPT:
            source = runs / cell / CSV_LOGS / f"{name}.csv"
            if source.is_file():
                target = results / cell / CSV_LOGS / f"{name}.csv"
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_text(source.read_text())
                written.append(target)
    return written


def plot(results: Path, path: Path) -> Path:
    """One panel per scalar of :data:`PANELS`, one line per cell: its row's colour, dashed for the second seed."""
    plt = pyplot()
    figure, axes = plt.subplots(3, 3, figsize=(15, 10))
    # The grid's rows, not only the ones drawn here, so each row keeps its colour of docs/results.md's figures.
    colours = label_colours(
        {"AntVelocity": {cell.label or cell.algorithm for cell in GRID.cells if cell.env == "AntVelocity"}}
    )
    seeds = {label: sorted(seed for row, seed in CELLS.values() if row == label) for label, _ in CELLS.values()}
    for axis, (name, title, scale) in zip(axes.flat, PANELS, strict=True):
        for cell, (label, seed) in CELLS.items():
            frames, values = read_scalar(results / cell, name)
            if len(frames):
                style = "-" if seed == seeds[label][0] else "--"
                axis.plot(frames, values, style, color=colours[label], label=f"{label} seed {seed}", linewidth=1.2)
        if name == "loss/entropy":
            for label, target in ENTROPY_TARGETS.items():
                axis.axhline(target, color=colours[label], linestyle=":", linewidth=1)
        axis.set(title=title, xlabel="frames")
        axis.set_yscale(scale, **({"linthresh": 1.0} if scale == "symlog" else {}))
        if axis.get_legend_handles_labels()[0]:  # a scalar no cell logged leaves its panel empty
            axis.legend(fontsize=7)
    figure.suptitle("AntVelocity, the grid's commit 97c870b: two late drops of gmm_ssac_measured beside sac_lag")
    return save_figure(figure, path, dpi=80)


def main(argv=None) -> None:
    parser = command_line(__doc__)
    parser.add_argument("--runs", type=Path, help="the grid's run directories, to copy the series from first")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images" / "late_drops.png", help="the figure")
    args = parser.parse_args(argv)
    if args.runs is not None:
        print(f"copied {len(copy_series(args.runs))} series to {RESULTS}")
    print(plot(RESULTS, args.out))


if __name__ == "__main__":
    main()
