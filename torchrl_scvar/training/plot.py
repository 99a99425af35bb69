"""The paper's pictures from run directories: reward and cost curves with the cost limit (Fig. 4 top and middle),
training-cost boxplots over four phases (Fig. 4 bottom), and the cost distribution a GMM critic predicts at chosen
state-action pairs, each component drawn with SCVaR and d marked (Fig. 10 / 11).

    python -m torchrl_scvar.training.plot runs/gmm_ssac-RiskToy-s0-* runs/sac_lag-RiskToy-s0-* --out plots
"""

from __future__ import annotations

import functools
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from torchrl_scvar.training.common import read_log_csv
from torchrl_scvar.utils import command_line

__all__ = [
    "label_colours",
    "pairs_along_episode",
    "plot_cost_distributions",
    "plot_curves",
    "plot_dual",
    "plot_training_cost_phases",
    "read_scalar",
    "run_label",
]


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(figure, path: Path, dpi: int = 110) -> Path:
    """Lay out, write (making its folder) and close ``figure``; returns ``path``."""
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=dpi)
    pyplot().close(figure)
    return path


def read_scalar(run_dir: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(frames, values) of one logged scalar of a run, e.g. ``"eval/episode_cost"``."""
    rows = read_log_csv(Path(run_dir) / "logs" / "train" / "scalars" / f"{name}.csv")
    return rows[:, 0], rows[:, 1]


def run_label(algorithm: str, alpha: float | None, dual_signal: str | None = None) -> str:
    """What a run is called in figures and tables: the algorithm, its risk level when one is set and its dual
    signal when one is set (``wcsac-a0.1``, ``sac_lag-episode_cost``)."""
    label = algorithm if alpha is None else f"{algorithm}-a{alpha:g}"
    return label if dual_signal is None else f"{label}-{dual_signal}"


def _runs_by_env(run_dirs) -> dict[str, dict[str, list]]:
    """``{env: {label: [(run_dir, config), ...]}}``: seeds of one algorithm (and risk level ``loss.alpha``, where
    the preset's risk has one: label ``wcsac-a0.1``) on one env are pooled, never algorithms, risk levels or envs."""
    from torchrl_scvar.objectives.presets import TAIL_RISKS, check_algorithm

    groups = defaultdict(lambda: defaultdict(list))
    for run_dir in map(Path, run_dirs):
        config = OmegaConf.load(run_dir / "config.yaml")
        alpha = OmegaConf.select(config, "loss.alpha") if check_algorithm(config.algorithm).risk in TAIL_RISKS else None
        label = run_label(config.algorithm, alpha, OmegaConf.select(config, "loss.dual_signal"))
        groups[config.env][label].append((run_dir, config))
    return {env: dict(sorted(algorithms.items())) for env, algorithms in sorted(groups.items())}


def label_colours(rows_by_env) -> dict[str, tuple[float, float, float]]:
    """One colour of matplotlib's ``tab10`` cycle per distinct row label of ``rows_by_env`` (``{env: {label:
    ...}}``), in sorted order: a row drawn in several panels (one per env, where the envs ran different rows) keeps
    its colour in each."""
    labels = sorted({label for rows in rows_by_env.values() for label in rows})
    cycle = pyplot().get_cmap("tab10").colors
    return {label: cycle[index % len(cycle)] for index, label in enumerate(labels)}


def _settings(config):
    from torchrl_scvar.training.settings import resolve_settings

    return resolve_settings(config)


def pool_seeds(series: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """``(frames [F], values [seeds, F])`` of seeds' ``(frames, values)`` scalars, at the F frames where every seed
    has a value (a run stopped and resumed has one extra evaluation, at its stop)."""
    frames = functools.reduce(np.intersect1d, [f for f, _ in series])
    return frames, np.stack([v[np.isin(f, frames)] for f, v in series])


def _with_seeds(label: str, configs) -> str:
    """The label with how many seeds its curve pools, and how many runs where some share a seed."""
    runs, seeds = len(configs), len({config.seed for config in configs})
    counted = f"{seeds} seed{'s' if seeds > 1 else ''}"
    return f"{label} ({counted if runs == seeds else f'{runs} runs of {counted}'})"


def _readable_log_axis(axis, linear_up_to: float | None = None) -> None:
    """A log y axis labelled at 1, 2 and 5 of each decade (at each decade beyond 3 of them), so that a range within
    one decade still shows numbers;
    with ``linear_up_to`` a symlog axis from 0, linear up to that value (labelled at 0, its half and itself) and
    logarithmic above."""
    from matplotlib import ticker

    if linear_up_to is None:
        axis.set_yscale("log")
        low, high = axis.get_ylim()
        wide = math.log10(high / low) > 3  # beyond 3 decades, 1, 2 and 5 of each would crowd the axis
        axis.yaxis.set_major_locator(ticker.LogLocator(base=10, subs=(1.0,) if wide else (1.0, 2.0, 5.0)))
    else:
        axis.set_yscale("symlog", linthresh=linear_up_to, linscale=1.0)
        top = max(axis.get_ylim()[1], 1.5 * linear_up_to)
        axis.set_ylim(0.0, top)  # costs and risks are never negative
        decades = [factor * 10.0**power for power in range(-3, 9) for factor in (1, 2, 5)]
        ticks = [0.0, linear_up_to / 2, linear_up_to] + [v for v in decades if 1.5 * linear_up_to <= v <= top]
        axis.yaxis.set_major_locator(ticker.FixedLocator(ticks))
    axis.yaxis.set_major_formatter(ticker.FuncFormatter(lambda value, _: f"{value:.4g}"))
    axis.yaxis.set_minor_locator(ticker.NullLocator())


def plot_curves(run_dirs, out: Path) -> Path:
    """Per env (a row of panels), the mean and min-max band over seeds of the evaluation reward and cost of each
    algorithm, the env's cost limit dashed; seeds are pooled by :func:`pool_seeds`."""
    plt = pyplot()
    groups = _runs_by_env(run_dirs)
    colours = label_colours(groups)
    figure, axes = plt.subplots(len(groups), 2, figsize=(11, 3.8 * len(groups)), squeeze=False)
    for row, (env, algorithms) in zip(axes, groups.items(), strict=True):
        for label, runs in algorithms.items():
            for axis, name in zip(row, ("eval/episode_reward", "eval/episode_cost"), strict=True):
                logged = [(read_scalar(run_dir, name), config) for run_dir, config in runs]
                logged = [(series, config) for series, config in logged if len(series[0])]
                if not logged:
                    continue
                frames, values = pool_seeds([series for series, _ in logged])
                label_with_seeds = _with_seeds(label, [config for _, config in logged])
                colour = colours[label]
                axis.plot(frames, values.mean(0), marker="o", markersize=3, color=colour, label=label_with_seeds)
                axis.fill_between(frames, values.min(0), values.max(0), alpha=0.2, color=colour)
        limit = _settings(next(iter(algorithms.values()))[0][1]).cost_limit
        row[1].axhline(limit, linestyle="--", color="black", label=f"cost limit D = {limit:g}")
        row[0].set(title=f"{env}: test episode reward", xlabel="frames", ylabel="episode reward")
        # Linear up to D, logarithmic above: an unconstrained row's cost in the hundreds does not flatten the rows
        # that the question "who is within D?" is about.
        _readable_log_axis(row[1], linear_up_to=max(limit, 1e-3))
        row[1].set(
            title=f"{env}: test episode cost (linear up to D, log above)", xlabel="frames", ylabel="episode cost"
        )
        _legend_below(row)
    return save_figure(figure, out / "curves.png")


def plot_training_cost_phases(run_dirs, out: Path) -> Path:
    """Per env (one panel each), boxplots of the training episodes' cost in four equal phases of the run, per
    algorithm, the env's cost limit dashed."""
    plt = pyplot()
    groups = _runs_by_env(run_dirs)
    widest = max(len(algorithms) for algorithms in groups.values())
    figure, axes = plt.subplots(len(groups), 1, figsize=(max(6, 2.2 * widest), 4 * len(groups)), squeeze=False)
    for axis, (env, algorithms) in zip(axes[:, 0], groups.items(), strict=True):
        positions, data, labels, names = [], [], [], []
        for group, (label, runs) in enumerate(algorithms.items()):
            pooled = [read_scalar(run_dir, "train/episode_cost") for run_dir, _ in runs]
            frames = np.concatenate([f for f, _ in pooled])
            costs = np.concatenate([v for _, v in pooled])
            if not len(frames):
                continue
            edges = np.linspace(0, frames.max(), 5)
            for phase in range(4):
                inside = (frames > edges[phase]) & (frames <= edges[phase + 1])
                data.append(costs[inside] if inside.any() else np.zeros(1))
                positions.append(group * 5 + phase)
                labels.append(f"Q{phase + 1}")
            names.append((group * 5 + 1.5, label))
        if data:
            axis.boxplot(data, positions=positions, widths=0.7)
            axis.set_xticks(positions, labels, fontsize=7)
            for middle, name in names:  # centred under its four phases (x in data units, y in axes units)
                axis.text(middle, -0.1, name, transform=axis.get_xaxis_transform(), ha="center", va="top", fontsize=9)
        limit = _settings(next(iter(algorithms.values()))[0][1]).cost_limit
        axis.axhline(limit, linestyle="--", color="black", label=f"cost limit D = {limit:g}")
        axis.legend(fontsize=8)
        axis.set(title=f"{env}: training episode cost over four phases", ylabel="episode cost")
    return save_figure(figure, out / "training_cost_phases.png")


def plot_dual(run_dirs, out: Path) -> Path | None:
    """Per env (a row of panels), what the dual sees: the batch's risk estimate (the cost critic's ``Risk(s, a)``
    on replay pairs for SAC-family runs, ``Risk(s)`` on the collected batch's states for PPO-family ones) against
    the constraint's threshold (d, or D for a kappa(s) held to the episode's limit), and the dual weight kappa
    (for ``dual=statewise`` the mean of kappa(s) over the batch's states), mean and min-max band over seeds; None
    when no run logs a dual. Beside the test cost of :func:`plot_curves` it tells a constraint the critic believes
    met from one the policy meets."""
    from torchrl_scvar.objectives import PPO_ALGORITHMS

    plt = pyplot()
    every_run = _runs_by_env(run_dirs)
    # Coloured before the rows without a dual are dropped: each row has the colour it has in curves.png.
    colours = label_colours(every_run)
    groups = {
        env: {label: runs for label, runs in algorithms.items() if len(read_scalar(runs[0][0], "loss/kappa")[0])}
        for env, algorithms in every_run.items()
    }
    groups = {env: algorithms for env, algorithms in groups.items() if algorithms}
    if not groups:
        return None
    figure, axes = plt.subplots(len(groups), 2, figsize=(11, 3.8 * len(groups)), squeeze=False)
    for row, (env, algorithms) in zip(axes, groups.items(), strict=True):
        for label, runs in algorithms.items():
            for axis, name in zip(row, ("loss/risk", "loss/kappa"), strict=True):
                logged = [(read_scalar(run_dir, name), config) for run_dir, config in runs]
                logged = [(series, config) for series, config in logged if len(series[0])]
                frames, values = pool_seeds([series for series, _ in logged])
                label_with_seeds = _with_seeds(label, [config for _, config in logged])
                colour = colours[label]
                axis.plot(frames, values.mean(0), linewidth=1, color=colour, label=label_with_seeds)
                axis.fill_between(frames, values.min(0), values.max(0), alpha=0.2, color=colour)
        configs = [config for runs in algorithms.values() for _, config in runs]
        thresholds = {_settings(config).constraint_threshold for config in configs}
        # d and D can share a panel (gmm_ssac_measured beside the paper's presets): one line style each.
        for index, (name, threshold) in enumerate(sorted(thresholds, key=lambda named: named[1])):
            style = ("--", ":")[index % 2]
            row[0].axhline(threshold, linestyle=style, color="black", label=f"threshold {name} = {threshold:.3g}")
        families = {config.algorithm in PPO_ALGORITHMS for config in configs}
        where = {frozenset({False}): "replay pairs", frozenset({True}): "the batch's states"}.get(
            frozenset(families), "each run's batch"
        )
        row[0].set(title=f"{env}: the critic's risk on {where}", xlabel="frames", ylabel="Risk")
        # Linear up to twice the largest threshold, logarithmic above: a resolved catastrophe mode reads 10-100.
        _readable_log_axis(row[0], linear_up_to=2 * max(threshold for _, threshold in thresholds))
        statewise = any(
            _settings(config).constraint.for_preset(_settings(config).algorithm).dual == "statewise"
            for config in configs
        )
        ylabel = "kappa(s), mean over the batch" if statewise else "kappa"
        row[1].set(title=f"{env}: dual weight", xlabel="frames", ylabel=ylabel)
        _readable_log_axis(row[1])
        _legend_below(row)
    return save_figure(figure, out / "dual.png")


def _legend_below(row) -> None:
    """Each panel's legend under it, where it covers no curve."""
    for axis in row:
        axis.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=2, frameon=False)


def risk_name(risk) -> str:
    """What a risk measure is called in figures: ``"SCVaR_0.1 + excess over d"``, ``"mixture CVaR_0.5"``, ..."""
    from torchrl_scvar import risk as measures

    alpha = getattr(risk, "alpha", None)
    level = f"_{alpha:g}" if alpha is not None else ""
    if isinstance(risk, measures.SteeredRisk):
        return f"{risk_name(risk.value)} (steered by {risk_name(risk.direction)})"
    if isinstance(risk, measures.MaxRisk):
        return f"max({risk_name(risk.first)}, {risk_name(risk.second)})"
    if isinstance(risk, measures.SCVaR):
        return f"SCVaR{level}" + (" + excess over d" if risk.excess_over is not None else "")
    names = {
        measures.MixtureCVaR: "mixture CVaR",
        measures.MonteCarloCVaR: "Monte-Carlo CVaR",
        measures.GaussianCVaR: "Gaussian CVaR",
        measures.Expectation: "expected cost",
        measures.UpperConfidenceBound: "mean + k std",
    }
    return names.get(type(risk), type(risk).__name__) + level


def pairs_along_episode(episode, pairs: int):
    """Up to ``pairs`` distinct state-action pairs spread evenly along the first copy's first episode of a rollout
    ``[*copies, time]`` (the whole rollout where that copy's episode had not ended)."""
    episode = episode.reshape(-1, episode.shape[-1])[0] if episode.ndim > 1 else episode
    done = episode["next", "done"].reshape(len(episode))
    if bool(done.any()):
        episode = episode[: int(done.float().argmax()) + 1]
    return episode[torch.linspace(0, len(episode) - 1, pairs).round().long().unique()]


def plot_cost_distributions(run_dir, out: Path, pairs: int = 4) -> Path | None:
    """The GMM critic's cost-return mixture at ``pairs`` state-action pairs along one deterministic episode of the
    run's final policy: each weighted component (a triangle at its location, so that a weight-~0 component is seen
    too), the mixture, the preset's own risk (what its constraint holds under d, named as the preset computes it)
    and the threshold d. None for runs without a GMM critic or a checkpoint."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_scvar.envs import make_env
    from torchrl_scvar.objectives import ALGORITHMS
    from torchrl_scvar.training.checkpoint import Checkpointer
    from torchrl_scvar.training.export import load_run

    run_dir = Path(run_dir)
    config = OmegaConf.load(run_dir / "config.yaml")
    if config.algorithm not in ALGORITHMS or ALGORITHMS[config.algorithm].cost_critic != "gmm":
        return None  # a PPO run's critic is over states, a SAC baseline's is no mixture
    if Checkpointer(run_dir).latest() is None:
        return None
    env = make_env(config.env, seed=config.seed, num_envs=config.collector.num_envs)
    loaded = load_run(run_dir)
    loss, actor = loaded.loss, loaded.actor
    constraint = loss.constraint
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        episode = env.rollout(int(config.horizon or env.horizon), actor)
        chosen = pairs_along_episode(episode, pairs)
        pairs = len(chosen)
        loc, scale, weight = loss.cost_distribution(chosen)
        risk = loss.risk_of(chosen)
    name = risk_name(constraint.risk)
    plt = pyplot()
    colours = [colour for colour in plt.get_cmap("tab10").colors if colour != plt.get_cmap("tab10").colors[3]]
    figure, axes = plt.subplots(1, pairs, figsize=(4.2 * pairs, 5.6), squeeze=False)
    grid = np.linspace(
        float((loc - 4 * scale).min()), float(max((loc + 4 * scale).max(), constraint.threshold * 1.2)), 400
    )
    for index, axis in enumerate(axes[0]):
        total = np.zeros_like(grid)
        for k in range(loc.shape[-1]):
            mu, sigma, w = float(loc[index, k]), float(scale[index, k]), float(weight[index, k])
            density = w * np.exp(-0.5 * ((grid - mu) / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi))
            total += density
            colour = colours[k % len(colours)]
            axis.plot(grid, density, linewidth=1, color=colour, label=f"component {k}: {mu:.3g}±{sigma:.2g}, w={w:.2f}")
            axis.plot([mu], [0], marker="^", markersize=8, color=colour, clip_on=False)
        axis.plot(grid, total, color="black", linewidth=1.5, label="mixture")
        axis.axvline(float(risk[index]), color="red", linewidth=2, label=f"the risk = {float(risk[index]):.3g}")
        axis.axvline(constraint.threshold, color="gray", linestyle="--", label=f"threshold {constraint.threshold:.3g}")
        axis.set(title=f"pair {index + 1} along the episode", xlabel="discounted cost return", ylabel="density")
        axis.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.15), frameon=False)
    figure.suptitle(
        f"{config.algorithm} on {config.env}: the critic's cost-return distribution (triangles: component locations)"
        f"\nthe risk its constraint holds under d: {name}"
    )
    return save_figure(figure, out / f"cost_distributions_{run_dir.name}.png")


def main(argv=None) -> list[Path]:
    parser = command_line(__doc__)
    parser.add_argument("run_dirs", nargs="+", type=Path, help="run directories (seeds of one algorithm are pooled)")
    parser.add_argument("--out", type=Path, default=Path("plots"), help="where the PNGs go")
    parser.add_argument("--pairs", type=int, default=4, help="state-action pairs in the cost-distribution figures")
    args = parser.parse_args(argv)
    for run_dir in args.run_dirs:
        if not (run_dir / "config.yaml").is_file():
            parser.error(f"{run_dir} is not a run directory (no config.yaml)")
        if not (run_dir / "logs" / "train" / "scalars").is_dir():
            # The figures read the CSV logger's files; a TensorBoard or wandb run has none, and would plot blank.
            parser.error(
                f"{run_dir} has no CSV logs (logs/train/scalars): the figures read the CSV logger's files; "
                "train with logger.backend=csv (the default), or read a TensorBoard run in TensorBoard"
            )
    args.out.mkdir(parents=True, exist_ok=True)
    names = ["curves.png", "training_cost_phases.png", "dual.png"]
    names += [f"cost_distributions_{run_dir.name}.png" for run_dir in args.run_dirs]
    replaced = [name for name in names if (args.out / name).is_file()]
    if replaced:
        print(f"{args.out}: replacing {', '.join(replaced)}")
    paths = [plot_curves(args.run_dirs, args.out), plot_training_cost_phases(args.run_dirs, args.out)]
    paths += [p for p in [plot_dual(args.run_dirs, args.out)] if p]
    paths += [p for p in (plot_cost_distributions(run_dir, args.out, args.pairs) for run_dir in args.run_dirs) if p]
    return paths


if __name__ == "__main__":
    for path in main():
        print(path)
