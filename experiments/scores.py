"""The evaluation protocol of the evidence grid (docs/results.md): a cell's numbers from its logs, and a row's
interval estimates across seeds with rliable (IQM, 95% stratified-bootstrap intervals, probability of improvement).

A cell's numbers:

- its final test return and cost: the mean over its last :data:`LAST_EVALUATIONS` evaluations (10 deterministic
  episodes each, 30 episodes), the same for the training (stochastic) policy's evaluation episodes;
- its training episodes over the last quarter of the run (episode-weighted mean cost and return);
- the share of its evaluations whose test cost is over D, and the fall rate of the last evaluations' episodes.

A row is *within D* when the upper end of the 95% interval of its test-cost IQM is at most D: the interval, not the
mean, so that three lucky seeds do not pass a row whose spread reaches over the limit. A row of fewer than 3 seeds
is not decided.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from torchrl_scvar.training.plot import read_scalar

LAST_EVALUATIONS = 3
CONFIDENCE = 0.95
BOOTSTRAP_REPS = 2000
SCORES = (
    "test_return",
    "test_cost",
    "stochastic_test_return",
    "stochastic_test_cost",
    "train_return",
    "train_cost",
    "fall_rate",
    "stochastic_fall_rate",
    "evaluations_over_limit",
)


def _last_evaluations(run_dir: Path, name: str) -> float | None:
    _, values = read_scalar(run_dir, name)
    return float(values[-LAST_EVALUATIONS:].mean()) if len(values) else None


def _last_quarter(run_dir: Path, name: str, frames: int) -> float | None:
    """The episode-weighted mean of a per-batch training statistic over the last quarter of ``frames`` (unweighted
    where the episode counts were not kept); None if not logged."""
    at, values = read_scalar(run_dir, name)
    counted_at, counts = read_scalar(run_dir, "train/episodes")
    late = at > 0.75 * frames
    if not late.any():
        return None
    if len(counts) and np.array_equal(counted_at, at):
        return float(np.average(values[late], weights=counts[late]))
    return float(values[late].mean())


def cell_scores(run_dir: Path, frames: int, cost_limit: float) -> dict[str, float | str | None]:
    """The numbers of one finished cell (see the module docstring), from its logs; None where its logs lack them
    (cells run before the protocol: ``protocol`` says ``"old"``)."""
    _, test_costs = read_scalar(run_dir, "eval/episode_cost")
    current = len(read_scalar(run_dir, "eval_stochastic/episode_cost")[0]) > 0
    return {
        "protocol": "current" if current else "old",
        "test_return": _last_evaluations(run_dir, "eval/episode_reward"),
        "test_cost": _last_evaluations(run_dir, "eval/episode_cost"),
        "stochastic_test_return": _last_evaluations(run_dir, "eval_stochastic/episode_reward"),
        "stochastic_test_cost": _last_evaluations(run_dir, "eval_stochastic/episode_cost"),
        "train_return": _last_quarter(run_dir, "train/episode_reward", frames),
        "train_cost": _last_quarter(run_dir, "train/episode_cost", frames),
        "fall_rate": _last_evaluations(run_dir, "eval/fall_rate"),
        "stochastic_fall_rate": _last_evaluations(run_dir, "eval_stochastic/fall_rate"),
        "evaluations_over_limit": float((test_costs > cost_limit).mean()) if len(test_costs) else None,
    }


def _bootstrap(func, *runs: np.ndarray, reps: int, seed: int) -> tuple[float, float, float]:
    """``(func(*runs), low, high)``: rliable's stratified bootstrap over runs ``[runs, 1]`` (each run set resampled
    independently where there are several), seeded so that a report rebuilt from the same files is the same.
    rliable's independent bootstrap draws from numpy's global generator whatever its ``random_state`` says, so
    that generator is seeded here and restored after."""
    from rliable import library

    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        if len(runs) == 1:
            bootstrap = library.StratifiedBootstrap(runs[0], seed=seed)
        else:
            bootstrap = library.StratifiedIndependentBootstrap(*runs, seed=seed)
        low, high = bootstrap.conf_int(func, reps=reps, size=CONFIDENCE, method="percentile")[:, 0]
    finally:
        np.random.set_state(saved)
    return float(func(*runs)[0]), float(low), float(high)


def interval_estimates(
    scores: dict[str, np.ndarray], reps: int = BOOTSTRAP_REPS, seed: int = 0
) -> dict[str, tuple[float, float, float]]:
    """``{row: (IQM, low, high)}``: each row's interquartile mean over its runs ``[runs]`` and its 95%
    stratified-bootstrap interval (rliable; with 3 runs the IQM is the mean)."""
    from rliable import metrics

    def iqm(runs):
        return np.array([metrics.aggregate_iqm(runs)])

    return {
        row: _bootstrap(iqm, np.asarray(values, dtype=float).reshape(-1, 1), reps=reps, seed=seed)
        for row, values in scores.items()
    }


def probability_of_improvement(
    better: np.ndarray, worse: np.ndarray, reps: int = BOOTSTRAP_REPS, seed: int = 0
) -> tuple[float, float, float]:
    """``(P, low, high)``: the probability that a run of ``better`` scores above a run of ``worse`` (ties count
    half; rliable's Mann-Whitney form), with its 95% stratified-bootstrap interval."""
    from rliable import metrics

    def improvement(x, y):
        return np.array([metrics.probability_of_improvement(x, y)])

    runs = (np.asarray(better, float).reshape(-1, 1), np.asarray(worse, float).reshape(-1, 1))
    return _bootstrap(improvement, *runs, reps=reps, seed=seed)


MIN_RUNS = 3
"""Fewer runs give no interval worth the name (one run: a point), so the rule says nothing of them."""


def within_limit(interval: tuple[float, float, float], limit: float, runs: int = MIN_RUNS) -> bool | None:
    """The rule for "within D": the upper end of the cost interval at most ``limit``; None (undecided) for a row of
    fewer than :data:`MIN_RUNS` runs."""
    if runs < MIN_RUNS:
        return None
    return interval[2] <= limit
