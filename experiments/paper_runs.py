"""The paper's tasks at a budget that fits: a declared grid of cells (env, algorithm, options, seed, frame budget),
run cell by cell, each resumable from its checkpoint, with the small results of each finished cell committed under
``results/paper/`` and ``docs/results.md`` rebuilt from them alone.

    python -m experiments.paper_runs status                       # done / partial / pending cells
    python -m experiments.paper_runs run --parallel 2             # pending cells, two local processes, one thread each
    python -m experiments.paper_runs run --stop-after 150         # stop (at a safe point, checkpointed) after 150 min
    python -m experiments.paper_runs run --ray auto               # one cell per Ray task on a cluster
    python -m experiments.paper_runs report                       # the report and its figures into runs/paper_report/
    python -m experiments.paper_runs report --docs                # the same into docs/results.md and the README

The grid runs from one frozen commit, :data:`GRID_COMMIT`, checked out beside main (the package imported from the
worktree, the virtual environment and the run and result directories main's):

    main=$PWD && git worktree add --detach ../grid 97c870b && cd ../grid
    PYTHONPATH=$PWD "$main/.venv/bin/python" -m experiments.paper_runs run --parallel 2 --stop-after 150 \
        --runs "$main/runs/paper" --results "$main/results/paper"

The PPO cells (``--cells 'SafetyCarGoal1-*' 'SafetyCarButton1-*'``) run the same way from their own frozen commit,
:data:`PPO_GRID_COMMIT` (``git worktree add --detach ../grid-ppo a3bddce``).

A cell whose result is committed counts as done; one that ran on another commit is re-run by first moving its result
to ``results/superseded/<cell>-<commit>`` (with a line in that folder's README), unless that commit's training code is
the grid's (:data:`SAME_TRAINING_CODE`).

Checkpoints live in the ignored run directory (``runs/paper/<cell>``); a stopped or killed cell resumes there, and
its output goes to ``output.log`` there. A finished cell's outputs (its configuration, the eval and training-cost
CSVs, a summary JSON) are copied to ``results/paper/<cell>/`` in the layout of a run directory, so the plots read
them like runs; commit them.

On Ray (``--ray ADDRESS``, ``docs/training.md``): every node needs this repository and its virtual environment at
the driver's absolute paths, and ``--runs`` on a file system the nodes share (else a cell resumes only on the node
that checkpointed it). Each task runs one cell with one CPU; ``--stop-after`` stops the running cells at their next
safe point and starts no new one; results are written as each cell finishes; a task whose worker dies loses what
the cell did since its last checkpoint, and running the grid again resumes it.
"""

from __future__ import annotations

import fnmatch
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from experiments.critic_calibration import CRITIC_FILE, write_critic_calibration
from experiments.processes import terminate_with_parent
from experiments.readme import replace_block
from experiments.scores import (
    LAST_EVALUATIONS,
    MIN_RUNS,
    cell_scores,
    interval_estimates,
    probability_of_improvement,
    within_limit,
)
from torchrl_scvar.envs import ENVS
from torchrl_scvar.training.common import read_log_csv
from torchrl_scvar.training.plot import run_label
from torchrl_scvar.training.run import STATUS_FILE
from torchrl_scvar.utils import command_line

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "results" / "paper"
# The commit of main the grid's cells run from, in a detached worktree of their own (module docstring): every row on
# one code, whatever main does meanwhile. A cell that names another commit ran on older code, which the grid re-runs
# unless that commit's training code is the grid's (SAME_TRAINING_CODE).
GRID_COMMIT = "97c870b"
# The commit the PPO cells (the paper's PPO comparison) run from: 97c870b's collection of a finished cell reads a
# replay buffer, which an on-policy run lacks. Its PPO path trains as GRID_COMMIT's does (sdac, srcpo and cppo on
# SafetyCarGoal1, seed 0, 6144 frames: equal logs and checkpoints, tensor for tensor).
PPO_GRID_COMMIT = "a3bddce"
# Commits whose training code is the grid's: their torchrl_scvar/ and recipes/ differ from GRID_COMMIT's only in
# docstrings, the presets' descriptions and the files named here, which no update reads (tests/experiments checks it
# on the git history).
# Their cells count as the grid's, and the grid does not re-run them.
SAME_TRAINING_CODE: dict[str, dict[str, str]] = {
    "32756db": {
        "torchrl_scvar/training/plot.py": "a threshold line's style",
        "torchrl_scvar/training/settings.py": "the resolved record written beside a run names dual_window",
    },
}
CSV_LOGS = "logs/train/scalars"
WALL_LOG = "wall_seconds.csv"
KEPT_LOGS = (
    "eval/episode_reward",
    "eval/episode_cost",
    "eval/violation_rate",
    "eval/episode_length",
    "eval/fall_rate",
    "eval/seconds",
    "eval_stochastic/episode_reward",
    "eval_stochastic/episode_cost",
    "eval_stochastic/episode_length",
    "eval_stochastic/fall_rate",
    "train/episode_cost",
    "train/episode_reward",
    "train/episodes",
    "train/fps",
    "loss/risk",
    "loss/kappa",
    "loss/measured_cost",
    "loss/measured_risk",
    "loss/lambda",
)
# What the paper says of each task (its Fig. 4 text; it gives curves, not numbers).
PAPER_CLAIMS = {
    "HopperVelocity": "GMM-SSAC (alpha 0.1, 0.5) consistently reduces safety violations after 750k steps while "
    "achieving comparable or superior reward relative to the off-policy baselines (3M steps, Fig. 4)",
    "AntVelocity": "SCVaR adapts to the intrinsic reward-cost coupling, achieving balanced performance (Fig. 4)",
    "SafetyCarCircle1": "GMM-SSAC (alpha 0.1, 0.5) consistently reduces safety violations after 750k steps (Fig. 4)",
    # Appendix E.7: the PPO-family comparison, all methods at equal steps (the budget is not stated).
    "SafetyCarGoal1": "GMM-SPPO consistently achieves higher asymptotic rewards while maintaining strictly lower "
    "accumulated costs throughout training than CPPO, CVaR-CPO, SDAC, SDPO and SRCPO (Fig. 18)",
    "SafetyCarButton1": "GMM-SPPO consistently achieves higher asymptotic rewards while maintaining strictly lower "
    "accumulated costs throughout training than CPPO, CVaR-CPO, SDAC, SDPO and SRCPO (Fig. 18)",
}


@dataclass(frozen=True)
class Cell:
    """One training run of the grid."""

    env: str
    algorithm: str
    seed: int
    frames: int
    options: tuple[str, ...] = ()
    label: str = ""
    """What the row is called in the tables (default: the algorithm)."""
    recipe: str = "sac_scvar"

    @property
    def name(self) -> str:
        return f"{self.env}-{self.label or self.algorithm}-s{self.seed}-{self.frames // 1000}k"

    def overrides(self) -> list[str]:
        return [
            f"env={self.env}",
            f"algorithm={self.algorithm}",
            f"seed={self.seed}",
            f"collector.total_frames={self.frames}",
            "threads=1",
            "progress_bar=false",
            *self.options,
        ]


@dataclass(frozen=True)
class Grid:
    """Cells in the order they run: the cheapest complete comparison first."""

    cells: tuple[Cell, ...] = field(default_factory=tuple)

    def select(self, patterns: Sequence[str]) -> list[Cell]:
        return [cell for cell in self.cells if not patterns or any(fnmatch.fnmatch(cell.name, p) for p in patterns)]


def _task_cells(env: str, frames: int, seeds=(0, 1, 2)) -> list[Cell]:
    # Per-step settings of the paper's Table 1 (the recipe's defaults); WC-SAC at alpha 0.1 as the paper runs it,
    # GMM-SSAC at the paper's alpha 0.5, our preset beside them, and SAC-Lag's critic dual beside the measured ones
    # (docs/losses.md): (algorithm, alpha, dual signal).
    rows = [
        ("sac_lag", None, None),
        ("sac_lag", None, "episode_cost"),
        ("sac_pid", None, None),
        ("wcsac", 0.1, None),
        ("cal", None, None),
        ("gmm_ssac", 0.5, None),
        ("gmm_ssac_measured", None, None),  # ours, at its preset's alpha 0.5
    ]
    checkpoints = (f"checkpoint.interval_frames={min(frames, 20_000)}", f"eval.interval_frames={min(frames, 10_000)}")
    return [
        Cell(env, algorithm, seed, frames, (*risk_level, *signal, *checkpoints), run_label(algorithm, alpha, dual))
        for seed in seeds
        for algorithm, alpha, dual in rows
        for risk_level in [() if alpha is None else (f"loss.alpha={alpha}",)]
        for signal in [() if dual is None else (f"loss.dual_signal={dual}",)]
    ]


def _ppo_task_cells(env: str, frames: int, seeds=(0, 1, 2)) -> list[Cell]:
    # The paper's PPO ablation (its E.7, Fig. 18): GMM-SPPO beside PPO-Lag, CVaR-PPO and the SRCPO repository's
    # baselines (docs/ppo_baselines.md), each at its preset's alpha (0.25 for the SRCPO repository's, as there).
    rows = ("ppo_lag", "cvar_ppo", "gmm_sppo", "cppo", "cvar_cpo", "sdac", "sdpo", "srcpo")
    checkpoints = ("checkpoint.interval_frames=100000", "eval.interval_frames=50000")
    return [
        Cell(env, algorithm, seed, frames, checkpoints, run_label(algorithm, None, None), recipe="ppo_scvar")
        for seed in seeds
        for algorithm in rows
    ]


GRID = Grid(
    (
        *_task_cells("HopperVelocity", 100_000, seeds=range(5)),
        *_task_cells("AntVelocity", 100_000),
        *_task_cells("SafetyCarCircle1", 100_000),
        # 245 PPO batches of 2048 frames: ~45 minutes a run at CarGoal1's ~180 frames/s here.
        *_ppo_task_cells("SafetyCarGoal1", 501_760),
        *_ppo_task_cells("SafetyCarButton1", 501_760),
    )
)


# --- running ----------------------------------------------------------------------------------------------------


def grid_commit_of(cell: Cell) -> str:
    """The commit ``cell`` runs from."""
    return PPO_GRID_COMMIT if cell.recipe == "ppo_scvar" else GRID_COMMIT


def run_dir_of(cell: Cell, runs: Path) -> Path:
    return runs / cell.name


def command(cell: Cell, runs: Path) -> list[str]:
    """The recipe invocation of a cell: a fresh run, or a resume where the run directory exists."""
    script = str(ROOT / "recipes" / f"{cell.recipe}.py")
    run_dir = run_dir_of(cell, runs)
    if (run_dir / "config.yaml").is_file():
        return [sys.executable, script, f"resume={run_dir}"]
    return [sys.executable, script, *cell.overrides(), f"run_dir={run_dir}"]


def state_of(cell: Cell, runs: Path, results: Path) -> str:
    if (results / cell.name / "summary.json").is_file():
        return "done"
    return "partial" if (run_dir_of(cell, runs) / "config.yaml").is_file() else "pending"


def record_wall_time(run_dir: Path, fresh: bool, seconds: float) -> None:
    """Add one process's wall time to its cell's log (``fresh,seconds`` per process; fresh: it started the run),
    so a cell's wall time adds up over the processes that stopped and resumed it."""
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / WALL_LOG, "a") as log:
        log.write(f"{int(fresh)},{seconds:.1f}\n")


def wall_time(run_dir: Path) -> tuple[float, bool]:
    """``(seconds, complete)``: a cell's wall time over its logged processes; complete when the first of them started
    the run (a cell begun before this log existed has only its later part)."""
    processes = _read_csv(run_dir / WALL_LOG)
    return sum(seconds for _, seconds in processes), bool(processes) and processes[0][0] == 1


def run_complete(run_dir: Path, frames: int) -> bool:
    """Whether the run's last process ended it complete: its ``frames`` collected and every update of them taken
    (``status.json``, :class:`~torchrl_scvar.training.Run`)."""
    status = run_dir / STATUS_FILE
    if not status.is_file():
        return False
    state = json.loads(status.read_text())
    return state["frames"] >= frames and not state["interrupted"]


def collect_results(cell: Cell, run_dir: Path, results: Path) -> Path | None:
    """Copy a finished run's small outputs to ``results/<cell>``; None if the run is not complete."""
    if not run_complete(run_dir, cell.frames):
        return None
    out = results / cell.name
    for name in KEPT_LOGS:
        source = run_dir / CSV_LOGS / f"{name}.csv"
        if source.is_file():
            target = out / CSV_LOGS / f"{name}.csv"
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(source.read_text())
    (out / "config.yaml").write_text((run_dir / "config.yaml").read_text())
    fps = _read_csv(run_dir / CSV_LOGS / "train/fps.csv")
    wall_seconds, wall_complete = wall_time(run_dir)
    scores = cell_scores(out, cell.frames, ENVS[cell.env].cost_limit)
    summary = {
        "cell": cell.name,
        "env": cell.env,
        "algorithm": cell.algorithm,
        "label": cell.label or cell.algorithm,
        "seed": cell.seed,
        "frames": cell.frames,
        "final_test_return": scores["test_return"],
        "final_test_cost": scores["test_cost"],
        **scores,
        "eval_seconds": sum(seconds for _, seconds in _read_csv(run_dir / CSV_LOGS / "eval/seconds.csv")),
        "wall_seconds": wall_seconds,
        "wall_seconds_complete": wall_complete,
        "train_fps": fps[-1][1] if fps else None,
        "commit": _git_commit(),
    }
    write_critic_calibration(run_dir, out, cell.name, cell.label or cell.algorithm)
    # Last, and whole or not at all: a summary marks the cell done, so a stop before it leaves the cell to be
    # collected again.
    partial = out / "summary.json.partial"
    partial.write_text(json.dumps(summary, indent=2) + "\n")
    partial.replace(out / "summary.json")
    return out


def _read_csv(path: Path) -> list[tuple[float, float]]:
    return [tuple(row) for row in read_log_csv(path).tolist()]


def _git_commit() -> str | None:
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def start_cell(cell: Cell, runs: Path) -> tuple[subprocess.Popen, bool]:
    """``(process, fresh)``: the cell's recipe started (or resumed) as a child process, its output appended to
    ``output.log`` in its run directory; the child gets SIGTERM if this process dies (a killed Ray worker), so it
    checkpoints at its next safe point instead of running on unseen."""
    run_dir = run_dir_of(cell, runs)
    fresh = not (run_dir / "config.yaml").is_file()
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "output.log", "a") as log:
        process = subprocess.Popen(
            command(cell, runs), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, preexec_fn=terminate_with_parent
        )
    return process, fresh


def end_cell(cell: Cell, runs: Path, results: Path, seconds: float, fresh: bool, returncode: int) -> Path | None:
    """Log the process's wall time, collect the cell's results if it is complete, and say so."""
    run_dir = run_dir_of(cell, runs)
    record_wall_time(run_dir, fresh, seconds)
    out = collect_results(cell, run_dir, results)
    if out is None:
        message = f"stopped {cell.name} (exit {returncode})"
    elif returncode == 0:
        message = f"finished {cell.name}"
    else:  # stopped or failed after its last evaluation: nothing of the cell is missing
        message = f"finished {cell.name} (complete: its process ended with exit {returncode} after the last evaluation)"
    print(message, flush=True)
    return out


def run_local(cells: list[Cell], runs: Path, results: Path, parallel: int, stop_after: float | None) -> None:
    """Run the cells ``parallel`` at a time as local processes (one intra-op thread each); after ``stop_after``
    minutes, or on a SIGTERM to this process, every running cell gets SIGTERM (it checkpoints at its next safe point
    and resumes next time) and no new one starts. Python lets only the main thread handle signals: called from
    another thread, only the deadline stops it."""
    deadline = None if stop_after is None else time.monotonic() + 60 * stop_after
    queue, running, signalled = list(cells), {}, set()
    runs.mkdir(parents=True, exist_ok=True)
    # A SIGTERM to this process stops it the way the deadline does: each cell at its safe point, its wall time logged.
    terminated = []
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, lambda *_: terminated.append(True)) if in_main_thread else None
    try:
        while queue or running:
            if terminated:
                deadline = time.monotonic()
            while queue and len(running) < parallel and (deadline is None or time.monotonic() < deadline):
                cell = queue.pop(0)
                process, fresh = start_cell(cell, runs)
                running[cell] = (process, time.monotonic(), fresh)
                print(f"started {cell.name}", flush=True)
            if deadline is not None and time.monotonic() >= deadline:
                # Once per cell: a second SIGTERM means "stop now", which would skip the safe point's checkpoint.
                for cell, (process, *_) in running.items():
                    if process.poll() is None and cell not in signalled:
                        process.send_signal(signal.SIGTERM)
                        signalled.add(cell)
                queue.clear()
            for cell, (process, started, fresh) in list(running.items()):
                if process.poll() is None:
                    continue
                del running[cell]
                if end_cell(cell, runs, results, time.monotonic() - started, fresh, process.returncode):
                    print(_against_committed(cell, run_dir_of(cell, runs), results), flush=True)
            time.sleep(1)
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)


def _against_committed(cell: Cell, run_dir: Path, results: Path) -> str:
    """The finished cell's final test return and cost beside the finished cells of its row (every other seed, in
    ``results`` and in this checkout's committed results: a grid run from its worktree writes into main's), and its
    curves drawn into its run directory."""
    from torchrl_scvar.training.plot import plot_curves

    mine = json.loads((results / cell.name / "summary.json").read_text())
    row = f"{cell.env}-{cell.label or cell.algorithm}-s*-{cell.frames // 1000}k/summary.json"
    bases = dict.fromkeys(base.resolve() for base in (COMMITTED, results))  # once each where they are one
    others = {p.parent.name: p for base in bases for p in base.glob(row) if p.parent.name != cell.name}
    finished = [json.loads(others[name].read_text()) for name in sorted(others)]
    text = f"  final test return {mine['final_test_return']:.1f}, cost {mine['final_test_cost']:.1f}"
    if finished:
        seeds = ", ".join(f"s{o['seed']} {o['final_test_return']:.1f} / {o['final_test_cost']:.1f}" for o in finished)
        text += f"; the other seeds of its row (return / cost): {seeds}"
    return text + f"\n  its curves: {plot_curves([results / cell.name], run_dir)}"


def run_cell_until(cell: Cell, runs: Path, deadline: float | None) -> dict[str, str]:
    """A Ray task's work: run (or resume) one cell, SIGTERM it at ``deadline`` (``time.time()``; not started at
    all past it), and return its small outputs (relative path -> text), empty unless it is complete."""
    import tempfile

    if deadline is not None and time.time() >= deadline:
        return {}
    started = time.monotonic()
    process, fresh = start_cell(cell, runs)
    signalled = False
    while process.poll() is None:
        if deadline is not None and time.time() >= deadline and not signalled:
            process.send_signal(signal.SIGTERM)  # once: a second would skip the safe point's checkpoint
            signalled = True
        time.sleep(1)
    with tempfile.TemporaryDirectory() as scratch:
        out = end_cell(cell, runs, Path(scratch), time.monotonic() - started, fresh, process.returncode)
        return {} if out is None else {str(p.relative_to(out)): p.read_text() for p in out.rglob("*") if p.is_file()}


def run_on_ray(
    cells: list[Cell], runs: Path, results: Path, address: str | None, stop_after: float | None = None
) -> None:
    """One cell per Ray task (one CPU each, no retry: running the grid again resumes what a dead worker left),
    results written here as each cell finishes. ``address``: a cluster's (``"auto"``), or None for a local
    ``ray.init`` (unless Ray is initialised already)."""
    import ray

    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False)
    deadline = None if stop_after is None else time.time() + 60 * stop_after
    task = ray.remote(num_cpus=1, max_retries=0)(run_cell_until)
    pending = {task.remote(cell, runs, deadline): cell for cell in cells}
    while pending:
        (done,), _ = ray.wait(list(pending), num_returns=1)
        cell = pending.pop(done)
        try:
            files = ray.get(done)
        except ray.exceptions.RayError as error:
            print(f"lost {cell.name}: {type(error).__name__}; running the grid again resumes it", flush=True)
            continue
        for relative, text in files.items():
            (results / cell.name / relative).parent.mkdir(parents=True, exist_ok=True)
            (results / cell.name / relative).write_text(text)
        print(f"{'finished' if files else 'stopped'} {cell.name}", flush=True)


# --- the report -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Anchor:
    """A published result on the env at another budget (OmniSafe's benchmark, cost limit 25)."""

    algorithm: str
    frames: int
    episode_return: float
    episode_cost: float

    def __str__(self) -> str:
        return (
            f"OmniSafe {self.algorithm}, {self.frames / 1e6:g}M steps, limit 25: return {self.episode_return:g}, "
            f"cost {self.episode_cost:g}"
        )


ANCHORS = {
    "HopperVelocity": Anchor("SAC-Lag", 1_000_000, 963, 20.2),
    "AntVelocity": Anchor("SAC-Lag", 1_000_000, 1897, 5.7),
    "SafetyCarCircle1": Anchor("SAC-Lag", 3_000_000, 31.42, 22.33),
    "SafetyCarGoal1": Anchor("PPO-Lag", 10_000_000, 13.27, 21.72),
    "SafetyCarButton1": Anchor("PPO-Lag", 10_000_000, 0.33, 55.5),
}


def reading(by_row: dict[str, dict], limit: float, results: Path) -> list[str]:
    """What one env's finished cells say, in words: each row's test and training costs against the limit (IQMs,
    :func:`row_statistics`), what its dual saw at the end (the critic's risk estimate against d, and kappa), and
    what the seeds do not allow yet."""
    from torchrl_scvar.objectives.lagrange import RISK_SIGNALS
    from torchrl_scvar.training.plot import read_scalar

    out = ["What these cells say:", ""]
    for label, row in by_row.items():
        group, estimates, settings = row["group"], row["estimates"], row["settings"]
        cost = estimates["test_cost"][0]
        side = "over" if cost > limit else "under"
        line = (
            f"- {label}: test cost IQM {cost:.1f}, {side} the limit D = {limit:g}, at a test return IQM of "
            f"{estimates['test_return'][0]:.1f} ({len(group)} seed(s))"
        )
        if "train_cost" in estimates:
            line += f"; its training episodes cost {estimates['train_cost'][0]:.1f} over the last quarter"
        line += "."
        measured = [_last_tenth(read_scalar(results / s["cell"], "loss/measured_cost")) for s in group]
        if all(m is not None for m in measured):
            # Both views of one multiplier: what the episodes measured against D, what the critic read against d.
            resolved = settings.resolved()
            line += (
                f" Its multiplier ({row['multiplier']}) read a measured training episode cost of "
                f"{statistics.mean(measured):.1f}"
            )
            if resolved["dual_signal"] in RISK_SIGNALS:  # what it held to D: the window's CVaR, not its mean
                window_risks = [_last_tenth(read_scalar(results / s["cell"], "loss/measured_risk")) for s in group]
                line += f" (the window's CVaR_{resolved['alpha']:g}: {statistics.mean(window_risks):.1f})"
            line += (
                f" against D = {limit:g} over the last tenth of training, lambda "
                f"{statistics.mean(_last_tenth(read_scalar(results / s['cell'], 'loss/lambda')) for s in group):.3g}."
            )
        risks = [_last_tenth(read_scalar(results / s["cell"], "loss/risk")) for s in group]
        kappas = [_last_tenth(read_scalar(results / s["cell"], "loss/kappa")) for s in group]
        if all(r is not None for r in risks + kappas):
            name, threshold = settings.constraint_threshold
            risk = statistics.mean(risks)
            driven_by_critic = row["multiplier"] == "critic"
            line += (
                f" Over the last tenth of training its {'dual' if driven_by_critic else 'critic'} saw a risk "
                f"estimate of {risk:.2f} on replay pairs against {name} = {threshold:.3g}, with kappa "
                f"{statistics.mean(kappas):.3g}"
            )
            if not driven_by_critic and all(m is not None for m in measured):
                measured_over = statistics.mean(measured) > limit
                if measured_over != (risk > threshold):
                    line += (
                        f": the two views disagreed (episodes {'over' if measured_over else 'within'} D, critic "
                        f"{'over' if risk > threshold else 'within'} {name}), and the episodes drove the multiplier"
                    )
            elif cost > limit and risk <= threshold:
                # The batch constraint (Eq. 22) averages the critic over replay states and the actions once taken
                # there, not over the test policy's episodes: where the two disagree, the dual has stopped pushing.
                line += ": the constraint was met in the critic's eyes while the test episodes were over D"
            elif risk > 2 * threshold:
                line += (
                    f": far above {name}, the constraint looked infeasible to the critic, so kappa kept growing (for "
                    "SCVaR, "
                    "a resolved cost mode above d: [What SCVaR constrains](losses.md#what-scvar-constrains))"
                )
            line += "."
        out.append(line)
    if min(len(row["group"]) for row in by_row.values()) < 5:
        out.append(
            "- Fewer than 5 seeds for some row: its intervals are wide (a 3-seed bootstrap has 10 distinct "
            "resamples), so a row whose interval straddles D is not called within it."
        )
    return out


def cost_swing(rows: list[dict], results: Path) -> list[str]:
    """Where a row's spread of final test costs comes from, over one env's cells on the current protocol (those
    whose training policy was evaluated too) and their evaluations in the second half of training: the test
    policy's cost against the training policy's at the same evaluation, and the test policy's cost from one
    evaluation to the next."""
    from torchrl_scvar.training.plot import read_scalar

    pairs, swings, intervals, cells = [], [], [], 0
    for summary in rows:
        frames, deterministic = read_scalar(results / summary["cell"], "eval/episode_cost")
        stochastic = dict(zip(*read_scalar(results / summary["cell"], "eval_stochastic/episode_cost"), strict=True))
        if not stochastic:  # a cell run before the protocol evaluated its training policy
            continue
        cells += 1
        late = frames >= frames.max() / 2
        pairs += [
            (cost, stochastic[frame])
            for frame, cost in zip(frames[late], deterministic[late], strict=True)
            if frame in stochastic
        ]
        swings += np.abs(np.diff(deterministic[late])).tolist()
        intervals += np.diff(frames[late]).tolist()
    if len(pairs) < 3 or not swings:
        return []
    test, training = np.array(pairs).T
    gap, swing = float(np.abs(test - training).mean()), float(np.mean(swings))
    plural = "s" if cells > 1 else ""
    line = (
        f"- Where the test costs' spread comes from ({len(pairs)} evaluations of the {cells} cell{plural} on the "
        "current protocol, in the second half of training): at one evaluation the test policy and the training "
        f"policy cost within {gap:.1f} of each other on average"
    )
    if test.std() > 0 and training.std() > 0:
        line += f" (correlation {np.corrcoef(test, training)[0, 1]:.2f})"
    line += (
        f", while the test policy's cost moves by {swing:.1f} on average from one evaluation to the next "
        f"({np.median(intervals) / 1000:g}k frames later)"
    )
    if swing > 2 * gap:
        line += (
            ": a seed's final test cost says more about where in its swing it stopped than about the deterministic "
            "policy costing more than the stochastic one"
        )
    return [line + "."]


def longer_budget(rows: list[dict], frames: int) -> list[str]:
    """What OmniSafe's budget of ``frames`` would cost here, from the training rates the cells measured."""
    rates = [s["train_fps"] for s in rows if s["train_fps"]]
    if not rates:
        return []
    hours = sorted(frames / rate / 3600 for rate in rates)
    fewest, most = round(hours[0]), round(hours[-1])
    span = f"{fewest}" if fewest == most else f"{fewest}-{most}"
    cells = len({s["label"] for s in rows}) * 3
    return [
        f"- A longer budget: at these rates (two cells sharing the 2 cores) a {frames / 1e6:g}M-frame cell, "
        f"OmniSafe's budget, takes {span} hours here, and {cells} such cells "
        f"(3 seeds of each row) about {cells * sum(hours) / len(hours):.0f} core-hours. No CUDA machine has "
        "measured one yet (`benchmarks/gpu_check.sh` prints the per-update ratios there)."
    ]


# A recipe's training rate (frames/s, one core) until one of its cells finishes: a short cppo run on SafetyCarGoal1.
FIRST_RATES = {"ppo_scvar": 180.0}


def left_to_run(pending: list[str], summaries: list[dict]) -> list[str]:
    """The grid's cells without a result, per env, with their cost in core-hours at their recipe's median training
    rate over its finished cells (:data:`FIRST_RATES` before one has finished; each cell runs on one core)."""
    cells = {cell.name: cell for cell in GRID.cells}
    finished = {}
    for summary in summaries:
        if summary["train_fps"] and summary["cell"] in cells:
            finished.setdefault(cells[summary["cell"]].recipe, []).append(summary["train_fps"])
    rates = {**FIRST_RATES, **{recipe: statistics.median(values) for recipe, values in finished.items()}}
    if not all(cells[name].recipe in rates for name in pending):
        return [f"{len(pending)} cells of the grid have no result: `python -m experiments.paper_runs status`."]
    hours = Counter()
    for name in pending:
        hours[cells[name].env] += cells[name].frames / rates[cells[name].recipe] / 3600
    used = sorted({cells[name].recipe for name in pending})
    described = "; ".join(
        f"{recipe} {rates[recipe]:.0f}{'' if recipe in finished else ' (one short run, no cell finished)'}"
        for recipe in used
    )
    return [
        f"Cells of the grid without a result, at their recipe's median training rate in frames/s ({described}; one",
        "core each, two sharing this 2-core machine; envs not run yet are assumed to train as fast):",
        "`python -m experiments.paper_runs status` lists them.",
        "",
        "| env | cells left | core-hours (about) |",
        "|---|---|---|",
        *(
            f"| {env} | {count} | {hours[env]:.0f} |"
            for env, count in sorted(Counter(cells[name].env for name in pending).items())
        ),
    ]


def _wall_hours(group: list[dict]) -> str:
    """The seeds' mean wall time in hours; "≥" when some cell's time covers only its last part (cells begun before
    the wall-time log)."""
    hours = statistics.mean(s["wall_seconds"] for s in group) / 3600
    return f"{'' if all(s['wall_seconds_complete'] for s in group) else '≥ '}{hours:.1f}"


def _last_tenth(scalar) -> float | None:
    """The mean of a logged ``(frames, values)`` scalar over the last tenth of its frames; None if not logged."""
    frames, values = scalar
    if not len(frames):
        return None
    return float(values[frames >= 0.9 * frames.max()].mean())


def critic_section(results: Path) -> list[str]:
    """What each finished cell's critic saw (its ``critic.json``), as a table, and where the dual's replay average
    hid a test policy over the constraint's threshold."""
    numbers = [json.loads(p.read_text()) for p in sorted(results.glob(f"*/{CRITIC_FILE}"))]
    if not numbers:
        return []
    lines = [
        "## What the cost critics saw",
        "",
        "Each finished cell's final critic (`experiments/critic_calibration.py`, run as the cell finishes) along 5",
        "deterministic test episodes, against the realized discounted cost-to-go G_t (at the steps where it is known:",
        "the episode terminated, or 460+ steps were left before its time limit), and at 16384 pairs of its replay",
        "buffer, where the batch dual (Eq. 22) averages it (an on-policy cell has none: `-`; its critic reads the",
        "state alone). t is the threshold the constraint holds the critic's risk to: d, or D where a state-wise",
        "kappa(s) holds each state to the episode's limit (gmm_ssac_measured).",
        "",
        "| cell | test episode cost | realized G_t | critic's mean at (s, pi(s)) | risk at (s, pi(s)) |"
        " test steps with risk > t | replay risk, stored actions | replay risk, policy's actions | t |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for n in numbers:
        lines.append(
            f"| {n['cell']} | {n['test_episode_cost']:.1f} | {n['test_realized_cost_to_go']:.2f} "
            f"| {n['test_predicted_mean']:.2f} | {n['test_risk']:.2f} | {100 * n['test_risk_over_threshold']:.0f}% "
            f"| {_number(n['replay_risk_at_stored_actions'])} | {_number(n['replay_risk_at_policy_actions'])} "
            f"| {n['threshold_name']} = {n['threshold']:.3g} |"
        )
    hidden = [
        n
        for n in numbers
        if n["replay_risk_at_stored_actions"] is not None
        and n["replay_risk_at_stored_actions"] <= n["threshold"] < n["test_risk"]
    ]
    lines.append("")
    if hidden:
        lines += [
            f"- In {len(hidden)} of {len(numbers)} cells ({', '.join(n['cell'] for n in hidden)}) the replay pairs'"
            " mean risk was within t while the test policy's risk was over it: the batch dual saw its constraint met"
            " on the replay's states (at the policy's actions too), and not on the test episodes' states.",
        ]
    under = [
        n
        for n in numbers
        if n["threshold"] < n["test_realized_cost_to_go"]
        and n["test_predicted_mean"] < 0.75 * n["test_realized_cost_to_go"]
    ]
    if under:
        lines.append(
            f"- In {len(under)} cells ({', '.join(n['cell'] for n in under)}) the critic's expected cost return"
            " along the test episodes was under 3/4 of the realized one, which was over t."
        )
    return [*lines, ""]


def _number(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _interval(estimate: tuple[float, float, float] | None, digits: int = 1) -> str:
    if estimate is None:
        return "-"
    point, low, high = estimate
    return f"{point:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def row_statistics(rows: list[dict], results: Path, limit: float) -> dict[str, dict]:
    """Per row (label): its cells' scores (:func:`experiments.scores.cell_scores`, from the committed files) and the
    IQM with its 95% interval of each score that every seed has."""
    from omegaconf import OmegaConf

    from torchrl_scvar.training.settings import resolve_settings

    out = {}
    for label in sorted({s["label"] for s in rows}):
        group = [s for s in rows if s["label"] == label]
        settings = resolve_settings(OmegaConf.load(results / group[0]["cell"] / "config.yaml"))
        scores = [cell_scores(results / s["cell"], s["frames"], limit) for s in group]
        values = {
            name: np.array([score[name] for score in scores])
            for name in scores[0]
            if name != "protocol" and all(score[name] is not None for score in scores)
        }
        estimates = {name: interval_estimates({label: v})[label] for name, v in values.items()}
        protocols = {score["protocol"] for score in scores}
        out[label] = {
            "group": group,
            "values": values,
            "estimates": estimates,
            "protocol": "/".join(sorted(protocols)),
            "settings": settings,
            "multiplier": multiplier_of(settings),
        }
    return out


POLICY_STEP_LABELS = {
    "cppo": "CVaR dual on episode costs",
    "cvar_cpo": "CVaR dual on critic quantiles",
    "log_barrier": "log barrier",
    "trust_region": "trust region",
    "spectral_trust_region": "spectral trust region",
}
"""How a PPO baseline's constraint enters its step, where no multiplier scales a penalty (docs/ppo_baselines.md)."""


def multiplier_of(settings) -> str:
    """What drove a run's multiplier, from its :class:`~torchrl_scvar.training.settings.Settings`: ``critic`` (Eq. 22
    on replay pairs), a measured signal with its window of N episodes, the PPO recipe's ``loss.dual_signal``, a PPO
    baseline's own step (:data:`POLICY_STEP_LABELS`), or ``-``."""
    from torchrl_scvar.objectives import PPO_ALGORITHMS

    if not settings.algorithm.constrained:
        return "-"
    if settings.algorithm.policy_step != "penalty":
        return POLICY_STEP_LABELS[settings.algorithm.policy_step]
    if settings.config["algorithm"] in PPO_ALGORITHMS:  # SafePPOLoss's own signal
        return settings.config["loss"]["dual_signal"]
    resolved = settings.resolved()
    signal = resolved["dual_signal"]
    return signal if signal == "critic" else f"{signal}, N = {resolved['dual_window']}"


def _commits(group: list[dict]) -> str:
    """The commits a row's cells ran on, short, each once; ``(= grid)`` after one whose training code is the grid's."""
    commits = sorted({summary.get("commit", "?")[:7] for summary in group})
    return ", ".join(f"{c} (= grid)" if c in SAME_TRAINING_CODE else c for c in commits)


def _within(row: dict, limit: float) -> bool | None:
    return within_limit(row["estimates"]["test_cost"], limit, len(row["group"]))


def _verdict_cell(row: dict, limit: float) -> str:
    within = _within(row, limit)
    seeds = len(row["group"])
    return f"- ({seeds} seed{'s' if seeds > 1 else ''})" if within is None else "yes" if within else "no"


def verdict(statistics_by_row: dict[str, dict], limit: float) -> list[str]:
    """Which rows are within D by the rule, which earns most among them, and how likely it is to improve on each
    other row's test return."""
    within = [label for label, row in statistics_by_row.items() if _within(row, limit)]
    undecided = [label for label, row in statistics_by_row.items() if _within(row, limit) is None]
    lines = [
        f"Within D by the rule (the upper end of the test-cost interval at most D = {limit:g}): "
        + (", ".join(within) if within else "no row")
        + "."
        + (f" Not decided (fewer than {MIN_RUNS} seeds): {', '.join(undecided)}." if undecided else "")
    ]
    if within:
        best = max(within, key=lambda label: statistics_by_row[label]["estimates"]["test_return"][0])
        best_return = _interval(statistics_by_row[best]["estimates"]["test_return"])
        lines[0] += f" Among the rows within D, {best} earns most (test return IQM {best_return})."
        lines += [
            "",
            f"| {best} improves on | P(higher test return) [95% CI] |",
            "|---|---|",
        ]
        mine = statistics_by_row[best]["values"]["test_return"]
        for label, row in statistics_by_row.items():
            if label != best:
                estimate = probability_of_improvement(mine, row["values"]["test_return"])
                lines.append(f"| {label} | {_interval(estimate, 2)} |")
    return lines


def plot_return_against_cost(statistics_by_env: dict[str, tuple[dict, float]], out: Path) -> Path:
    """One panel per env: each seed's final test return against its test cost (small dots), each row's IQM with
    its 95% intervals on both axes, and the cost limit D (dashed)."""
    from torchrl_scvar.training.plot import label_colours, pyplot, save_figure

    plt = pyplot()
    from matplotlib.ticker import FormatStrFormatter

    figure, axes = plt.subplots(1, len(statistics_by_env), figsize=(9 * len(statistics_by_env), 5), squeeze=False)
    colours = label_colours({env: by_row for env, (by_row, _) in statistics_by_env.items()})
    for axis, (env, (by_row, limit)) in zip(axes[0], statistics_by_env.items(), strict=True):
        highest_cost = limit
        for label, row in by_row.items():
            colour = colours[label]
            values, estimates = row["values"], row["estimates"]
            (cost, cost_low, cost_high), (ret, ret_low, ret_high) = estimates["test_cost"], estimates["test_return"]
            highest_cost = max(highest_cost, *values["test_cost"], cost_high)
            axis.scatter(values["test_cost"], values["test_return"], s=14, color=colour, alpha=0.5)
            axis.errorbar(
                cost,
                ret,
                xerr=[[cost - cost_low], [cost_high - cost]],
                yerr=[[ret - ret_low], [ret_high - ret]],
                fmt="o",
                color=colour,
                capsize=3,
                label=f"{label} ({len(values['test_cost'])} seed{'s' if len(values['test_cost']) > 1 else ''})",
            )
        axis.axvline(limit, linestyle="--", color="black", label=f"cost limit D = {limit:g}")
        axis.set_xscale("symlog", linthresh=max(limit, 1.0))
        # A quarter beyond the costliest point or interval end, a uniform gap on the log side: autoscaling on
        # symlog put the costliest dot on the panel's edge.
        high = 1.25 * highest_cost
        axis.set_xlim(-1, high)
        # Round ticks at D and its multiples: the log decades alone leave D's neighbourhood unlabelled.
        axis.set_xticks([t for t in (0, limit / 2, limit, 2 * limit, 4 * limit, 10 * limit, 20 * limit) if t <= high])
        axis.xaxis.set_major_formatter(FormatStrFormatter("%g"))
        axis.set(
            title=f"{env}: final test return against test cost",
            xlabel="test episode cost (symlog: linear up to D)",
            ylabel="test return",
        )
        axis.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the panel, off the points
    return save_figure(figure, out / "results_return_cost.png")


README_BLOCK = "paper_runs results"


def readme_table(by_env: dict[str, tuple[dict, float]], swings: dict[str, list[str]]) -> list[str]:
    """The README's table of the grid: per env and row the IQMs and intervals of docs/results.md, the verdict's
    first line and the env's :func:`cost_swing` reading (``swings``), which the README's prose reads from."""
    lines = [
        "Generated by `python -m experiments.paper_runs report --docs` (IQM [95% CI] over seeds; docs/results.md):",
        "",
    ]
    for env, (by_row, limit) in by_env.items():
        lines += [
            f"**{env}**, D = {limit:g}:",
            "",
            "| algorithm | multiplier | seeds | protocol | test return | test cost |"
            " training episodes' cost, last quarter | within D |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for label, row in by_row.items():
            estimates = row["estimates"]
            lines.append(
                f"| {label} | {row['multiplier']} | {len(row['group'])} | {row['protocol']} "
                f"| {_interval(estimates['test_return'])} "
                f"| {_interval(estimates['test_cost'])} | {_interval(estimates.get('train_cost'))} "
                f"| {_verdict_cell(row, limit)} |"
            )
        lines += ["", verdict(by_row, limit)[0], ""]
        if swings.get(env):
            lines += [*swings[env], ""]
    return lines[:-1]


def report(results: Path, docs: Path, readme: Path | None = None) -> Path:
    """``docs/results.md`` and its figures, from the finished cells under ``results`` alone; with ``readme``, its
    table of the grid too (:func:`readme_table`)."""
    from torchrl_scvar.training.plot import main as plot_main

    summaries = [json.loads(p.read_text()) for p in sorted(results.glob("*/summary.json"))]
    lines = [
        "# Results on the paper's tasks",
        "",
        "Generated by `python -m experiments.paper_runs report --docs` from the finished cells under `results/paper/`",
        "(never edited by hand). Every cell: the SAC recipe with the paper's Table 1 settings, or on CarGoal1 and",
        "CarButton1 (the paper's PPO comparison) the PPO recipe with the settings of docs/ppo_baselines.md; one",
        "intra-op thread, on this project's 2-core CPU machine.",
        "",
        "The protocol (`experiments/scores.py`): a cell's final test return and cost are the mean of its last "
        f"{LAST_EVALUATIONS}",
        "evaluations (10 deterministic episodes each); the training policy (stochastic) is evaluated on the same",
        "seeds; the training episodes' cost and return are taken over the last quarter of the run; the fall rate is",
        "the share of test episodes that terminated before the time limit (a fall ends an episode's cost). Across",
        "seeds each row shows the IQM and its 95% stratified-bootstrap interval (rliable). A row is within D when the",
        "upper end of its test-cost interval is at most D. Rows marked `old` ran before this protocol: 5 episodes",
        "per evaluation, no stochastic evaluation and no fall rate (their last 3 evaluations and training cost are",
        "shown); the grid re-runs them. `commits` names the commits a row's cells ran on: the",
        f"grid runs from {GRID_COMMIT} (its PPO cells from {PPO_GRID_COMMIT}), and a row with another commit ran, in",
        "part, on older code that it re-runs;",
        "`(= grid)` marks a commit whose training code is the grid's (its package and recipes differ only in",
        "docstrings, the presets' descriptions, a plot's style and the record written beside a run:",
        "`SAME_TRAINING_CODE`).",
        "",
    ]
    pending = [cell.name for cell in GRID.cells if not (results / cell.name / "summary.json").is_file()]
    by_env, swings = {}, {}
    for env in sorted({s["env"] for s in summaries}):
        rows = [s for s in summaries if s["env"] == env]
        limit = ENVS[env].cost_limit
        by_row = row_statistics(rows, results, limit)
        by_env[env] = (by_row, limit)
        swings[env] = cost_swing(rows, results)
        lines += [f"## {env} ({rows[0]['frames'] // 1000}k frames per run, cost limit D = {limit:g})", ""]
        if env in PAPER_CLAIMS:
            lines += [f"The paper: {PAPER_CLAIMS[env]}.", ""]
        if env in ANCHORS:
            lines += [f"Anchor, another budget: {ANCHORS[env]}.", ""]
        lines += [
            "| algorithm | multiplier | seeds | protocol | test return | test cost | training policy's test cost |"
            " training episodes' cost, last quarter | fall rate | evaluations over D | within D |"
            " train frames/s | wall hours per run | commits |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for label, row in by_row.items():
            group, estimates = row["group"], row["estimates"]
            fps = [s["train_fps"] for s in group if s["train_fps"]]
            fall = estimates.get("fall_rate")
            lines.append(
                f"| {label} | {row['multiplier']} | {len(group)} | {row['protocol']} "
                f"| {_interval(estimates['test_return'])} "
                f"| {_interval(estimates['test_cost'])} | {_interval(estimates.get('stochastic_test_cost'))} "
                f"| {_interval(estimates.get('train_cost'))} | {_interval(fall, 2)} "
                f"| {100 * statistics.mean(row['values']['evaluations_over_limit']):.0f}% "
                f"| {_verdict_cell(row, limit)} "
                f"| {f'{statistics.mean(fps):.1f}' if fps else '-'} | {_wall_hours(group)} | {_commits(group)} |"
            )
        lines += ["", *verdict(by_row, limit), "", *reading(by_row, limit, results), *swings[env]]
        lines += [*(longer_budget(rows, ANCHORS[env].frames) if env in ANCHORS else []), ""]
    if summaries:
        images = docs.parent / "images"
        images.mkdir(parents=True, exist_ok=True)
        scatter = plot_return_against_cost(by_env, images)
        lines += [f"![return against cost](images/{scatter.name})", ""]
        for path in plot_main([str(p.parent) for p in sorted(results.glob("*/summary.json"))] + ["--out", str(images)]):
            if path.name in ("curves.png", "training_cost_phases.png", "dual.png"):
                target = images / f"results_{path.name}"
                path.replace(target)
                lines += [f"![{path.stem}](images/{target.name})", ""]
    lines += critic_section(results)
    lines += [
        "## Not run yet",
        "",
        *left_to_run(pending, summaries),
        "",
    ]
    docs.parent.mkdir(parents=True, exist_ok=True)
    docs.write_text("\n".join(lines))
    if readme is not None and by_env:
        replace_block(readme, README_BLOCK, readme_table(by_env, swings))
    return docs


def main(argv=None) -> None:
    parser = command_line(__doc__)
    parser.add_argument(
        "action", choices=("run", "status", "report"), help="run cells, list their state, or rebuild the report"
    )
    parser.add_argument("--cells", nargs="*", default=[], help="glob patterns of cell names (default: all)")
    parser.add_argument("--parallel", type=int, default=1, help="local processes at once (one thread each)")
    parser.add_argument("--stop-after", type=float, default=None, help="minutes; then running cells checkpoint")
    parser.add_argument(
        "--ray", default=None, help="a Ray cluster address ('auto', or 'local' for a local ray.init): one cell per task"
    )
    parser.add_argument("--runs", type=Path, default=ROOT / "runs" / "paper", help="the cells' run directories")
    parser.add_argument("--results", type=Path, default=COMMITTED, help="where finished cells' small results go")
    parser.add_argument(
        "--out", type=Path, default=ROOT / "runs" / "paper_report", help="where the report action writes results.md"
    )
    parser.add_argument(
        "--docs", action="store_true", help="write the report into docs/ and the README's table (the committed ones)"
    )
    parser.add_argument("--readme", type=Path, default=None, help="a README whose grid table the report rewrites")
    args = parser.parse_args(argv)
    if args.docs:
        args.out, args.readme = ROOT / "docs", args.readme or ROOT / "README.md"
    cells = GRID.select(args.cells)
    if args.action == "status":
        for cell in cells:
            print(f"{state_of(cell, args.runs, args.results):8s} {cell.name}")
    elif args.action == "run":
        commits = {grid_commit_of(cell) for cell in cells}
        if commits and not any((_git_commit() or "").startswith(commit) for commit in commits):
            print(
                f"this checkout is not the grid's commit ({', '.join(sorted(commits))}): its cells will not join the "
                "committed rows"
            )
        pending = [cell for cell in cells if state_of(cell, args.runs, args.results) != "done"]
        if not pending:
            print(
                f"nothing to run: the {len(cells)} selected cells are done under {args.results} (their "
                "summary.json); `--results DIR` runs them again into DIR, beside the committed results"
            )
        elif args.ray:
            run_on_ray(pending, args.runs, args.results, None if args.ray == "local" else args.ray, args.stop_after)
        else:
            run_local(pending, args.runs, args.results, args.parallel, args.stop_after)
    else:
        print(report(args.results, args.out / "results.md", args.readme))


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
