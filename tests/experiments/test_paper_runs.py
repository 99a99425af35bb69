"""The evidence pipeline: cells run, resume, and their committed results alone rebuild the report."""

import functools
import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import experiments.paper_runs as paper_runs
from experiments import readme, scores
from tests.training.helpers import toy_command_line, toy_config


def toy_options(algorithm):
    # A cell's options go to the recipe's command line, which refuses those its preset does not read.
    options = toy_command_line("sac_scvar", algorithm)
    return tuple(o for o in options if not o.startswith(("env=", "collector.total_frames=")))


def toy_grid():
    return paper_runs.Grid(
        tuple(
            paper_runs.Cell("RiskToy", algorithm, 0, 256, toy_options(algorithm))
            for algorithm in ("sac_lag", "gmm_ssac")
        )
    )


def test_cells_are_named_and_invoked_from_their_settings(tmp_path):
    cell = paper_runs.Cell("HopperVelocity", "wcsac", 2, 100_000, ("loss.alpha=0.1",), "wcsac-a0.1")
    assert cell.name == "HopperVelocity-wcsac-a0.1-s2-100k"
    fresh = paper_runs.command(cell, tmp_path)
    assert "algorithm=wcsac" in fresh and "threads=1" in fresh and "loss.alpha=0.1" in fresh
    (tmp_path / cell.name).mkdir()
    (tmp_path / cell.name / "config.yaml").write_text("{}")
    assert paper_runs.command(cell, tmp_path)[-1] == f"resume={tmp_path / cell.name}"
    names = [cell.name for cell in paper_runs.GRID.cells]
    assert len(names) == len(set(names)) and names[0].startswith("HopperVelocity")
    # The SAC grid's rows: the paper's baselines, the measured multipliers and our preset, 5 seeds on HopperVelocity.
    rows = ["sac_lag", "sac_lag-episode_cost", "sac_pid", "wcsac-a0.1", "cal", "gmm_ssac-a0.5", "gmm_ssac_measured"]
    for env, seeds in (("HopperVelocity", 5), ("AntVelocity", 3), ("SafetyCarCircle1", 3)):
        cells = [cell for cell in paper_runs.GRID.cells if cell.env == env]
        assert sorted({cell.label for cell in cells}) == sorted(rows) and len(cells) == seeds * len(rows)
    # Every PPO baseline's own step has a name in the multiplier column.
    from torchrl_scvar.objectives.presets import POLICY_STEPS

    assert set(paper_runs.POLICY_STEP_LABELS) == set(POLICY_STEPS) - {"penalty"}
    # Each env's results stand beside what the paper claims for it and a published number at another budget.
    assert {cell.env for cell in paper_runs.GRID.cells} <= paper_runs.PAPER_CLAIMS.keys() & paper_runs.ANCHORS.keys()
    # The docstring's worktree command checks out the grid's commit, and the README names it.
    assert f"--detach ../grid {paper_runs.GRID_COMMIT} " in paper_runs.__doc__
    assert f"--detach ../grid-ppo {paper_runs.PPO_GRID_COMMIT}``" in paper_runs.__doc__
    readme = " ".join((paper_runs.ROOT / "README.md").read_text().split())
    assert f"runs seven rows from one frozen commit, {paper_runs.GRID_COMMIT}:" in readme
    # The grid's labels are the figures' labels (one helper names both).
    from torchrl_scvar.training.plot import run_label

    for cell in paper_runs.GRID.cells:
        alpha = next((float(o.split("=")[1]) for o in cell.options if o.startswith("loss.alpha=")), None)
        signal = next((o.split("=")[1] for o in cell.options if o.startswith("loss.dual_signal=")), None)
        assert cell.label == run_label(cell.algorithm, alpha, signal)


@pytest.mark.parametrize(
    "recipe, overrides, multiplier",
    [
        ("sac_scvar", ["algorithm=sac"], "-"),
        ("sac_scvar", ["algorithm=gmm_ssac"], "critic"),
        ("sac_scvar", ["algorithm=sac_pid"], "pid, N = 10"),
        ("sac_scvar", ["algorithm=gmm_ssac_measured"], "episode_risk, N = 5"),
        (
            "sac_scvar",
            ["algorithm=sac_lag", "loss.dual_signal=episode_cost", "loss.dual_window=3"],
            "episode_cost, N = 3",
        ),
        ("ppo_scvar", ["algorithm=ppo_lag"], "states"),
        ("ppo_scvar", ["algorithm=cppo"], "CVaR dual on episode costs"),
        ("ppo_scvar", ["algorithm=srcpo"], "spectral trust region"),
        ("ppo_scvar", ["algorithm=sdpo"], "log barrier"),
    ],
)
def test_the_report_names_what_drove_each_cells_multiplier(tmp_path, recipe, overrides, multiplier):
    from torchrl_scvar.training.settings import resolve_settings

    assert paper_runs.multiplier_of(resolve_settings(toy_config(tmp_path, *overrides, recipe=recipe))) == multiplier


def _write_scalar(run_dir: Path, name: str, rows) -> None:
    path = run_dir / paper_runs.CSV_LOGS / f"{name}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"frames,{name}\n" + "".join(f"{frame},{value}\n" for frame, value in rows))


@pytest.mark.parametrize("swing, says_where", [(40.0, True), (3.0, False)])
def test_the_report_weighs_the_test_costs_swing_between_evaluations_against_the_test_policys_gap(
    tmp_path, swing, says_where
):
    frames = range(10_000, 100_001, 10_000)
    deterministic = [(frame, swing * (frame // 10_000 % 2)) for frame in frames]
    _write_scalar(tmp_path / "current", "eval/episode_cost", deterministic)
    _write_scalar(tmp_path / "current", "eval_stochastic/episode_cost", [(f, c + 2.0) for f, c in deterministic])
    _write_scalar(tmp_path / "old", "eval/episode_cost", [(frame, 1000.0 * (frame % 3)) for frame in frames])
    rows = [{"cell": "current"}, {"cell": "old"}]  # the old protocol evaluated no training policy
    (line,) = paper_runs.cost_swing(rows, tmp_path)
    # The second half: 50k-100k frames, 6 evaluations of the current cell; the old one is left out.
    assert "(6 evaluations of the 1 cell on the current protocol" in line
    assert (
        f"within 2.0 of each other on average (correlation 1.00), while the test policy's cost moves by {swing:.1f}"
        in line
    )
    assert "(10k frames later)" in line
    assert ("says more about where in its swing it stopped" in line) == says_where


def test_the_readmes_table_carries_each_envs_swing_reading_so_its_prose_never_copies_the_numbers():
    row = {"multiplier": "critic", "group": [{}] * 5, "protocol": "current"}
    row["estimates"] = {"test_return": (500.0, 400.0, 600.0), "test_cost": (10.0, 5.0, 30.0)}
    swing = "- Where the test costs' spread comes from (the reading)."
    lines = paper_runs.readme_table({"HopperVelocity": ({"sac_lag": row}, 25.0)}, {"HopperVelocity": [swing]})
    assert "| sac_lag | critic | 5 | current | 500.0 [400.0, 600.0] | 10.0 [5.0, 30.0] | - | no |" in lines
    verdict = "Within D by the rule (the upper end of the test-cost interval at most D = 25): no row."
    assert lines[-3:] == [verdict, "", swing]


def test_the_verdict_names_the_best_earner_among_the_rows_within_d_only(monkeypatch):
    # Every resample of these rows gives the same P, so a short bootstrap pins the same intervals.
    short = functools.partial(scores.probability_of_improvement, reps=100)
    monkeypatch.setattr(paper_runs, "probability_of_improvement", short)

    def row(returns, cost_interval):
        returns = np.asarray(returns, float)
        return {
            "group": [{}] * len(returns),
            "values": {"test_return": returns},
            "estimates": {
                "test_return": (float(returns.mean()), returns.min(), returns.max()),
                "test_cost": cost_interval,
            },
        }

    by_row = {
        "safe_low": row([100.0, 200.0, 300.0], (5.0, 1.0, 10.0)),
        "safe_high": row([400.0, 500.0, 600.0], (20.0, 10.0, 25.0)),
        "over": row([900.0, 950.0, 1000.0], (30.0, 20.0, 40.0)),  # earns most, but its interval crosses D
        "young": row([2000.0], (0.0, 0.0, 0.0)),  # one seed: undecided, however good
    }
    lines = paper_runs.verdict(by_row, 25.0)
    assert lines[0] == (
        "Within D by the rule (the upper end of the test-cost interval at most D = 25): safe_low, safe_high."
        " Not decided (fewer than 3 seeds): young."
        " Among the rows within D, safe_high earns most (test return IQM 500.0 [400.0, 600.0])."
    )
    table = dict(line.strip("| ").split(" | ") for line in lines[4:])
    assert list(table) == ["safe_low", "over", "young"]
    # safe_high beats every run of safe_low, loses to every run of over and young, whatever the resample.
    assert table == {"safe_low": "1.00 [1.00, 1.00]", "over": "0.00 [0.00, 0.00]", "young": "0.00 [0.00, 0.00]"}


def test_the_longer_budget_gives_a_span_of_hours_only_when_the_cells_rates_differ():
    def hours_of(rates):
        (line,) = paper_runs.longer_budget([{"train_fps": r, "label": "sac_lag"} for r in rates], 1_000_000)
        return line.split("takes ")[1].split(" hours")[0]

    assert hours_of([27.0]) == "10"
    assert hours_of([27.0, 27.5]) == "10"
    assert hours_of([27.0, 12.0]) == "10-23"


def test_the_return_cost_panel_frames_its_costliest_point_ticks_multiples_of_d_keeps_row_colours(tmp_path, monkeypatch):
    from torchrl_scvar.training import plot

    figures = []
    monkeypatch.setattr(plot, "save_figure", lambda figure, path: figures.append(figure) or path)
    row = {
        "values": {"test_cost": [2.2, 42.3], "test_return": [724.0, 958.0]},
        "estimates": {"test_cost": (20.0, 2.2, 42.3), "test_return": (840.0, 724.0, 958.0)},
    }
    # Hopper ran a row that Ant did not: sac_lag keeps its colour in both panels all the same.
    by_env = {"AntVelocity": ({"sac_lag": row}, 25.0), "HopperVelocity": ({"cal": row, "sac_lag": row}, 25.0)}
    paper_runs.plot_return_against_cost(by_env, tmp_path)
    ant, hopper = figures[0].axes[:2]
    (low, high), ticks = ant.get_xlim(), ant.get_xticks()
    colours = [{bars.get_label(): bars.lines[0].get_color() for bars in axis.containers} for axis in (ant, hopper)]
    plot.pyplot().close(figures[0])  # the stand-in skipped the real save_figure, which closes it
    assert low == -1 and high > 1.2 * 42.3
    assert [t for t in ticks if t >= 25] == [25.0, 50.0]
    assert colours[0]["sac_lag (2 seeds)"] == colours[1]["sac_lag (2 seeds)"] != colours[1]["cal (2 seeds)"]


def test_a_cells_wall_time_is_complete_only_when_its_log_begins_with_the_fresh_start(tmp_path):
    paper_runs.record_wall_time(tmp_path / "cell", False, 30.0)
    paper_runs.record_wall_time(tmp_path / "cell", False, 12.5)
    assert paper_runs.wall_time(tmp_path / "cell") == (42.5, False)
    paper_runs.record_wall_time(tmp_path / "fresh", True, 30.0)
    paper_runs.record_wall_time(tmp_path / "fresh", False, 12.5)
    assert paper_runs.wall_time(tmp_path / "fresh") == (42.5, True)
    assert paper_runs.wall_time(tmp_path / "never") == (0, False)


@pytest.mark.slow
def test_cells_run_in_parallel_resume_after_a_stop_and_rebuild_the_report(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(paper_runs, "GRID", toy_grid())
    paths = ["--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "results")]
    paths += ["--out", str(tmp_path / "docs"), "--readme", str(tmp_path / "README.md")]
    (tmp_path / "README.md").write_text(
        "intro\n" + "\nold table\n".join(readme.markers(paper_runs.README_BLOCK)) + "\n"
    )
    paper_runs.main(["run", "--parallel", "2", "--stop-after", "0.05", *paths])  # stopped early: partial
    capsys.readouterr()
    paper_runs.main(["status", *paths])
    assert "done" not in capsys.readouterr().out
    paper_runs.main(["run", "--parallel", "2", *paths])
    finished = capsys.readouterr().out
    curves = [line.split("its curves: ")[1] for line in finished.splitlines() if "its curves: " in line]
    assert len(curves) == 2 and all(Path(path).is_file() for path in curves)
    paper_runs.main(["status", *paths])
    assert capsys.readouterr().out.count("done") == 2
    summary = json.loads((tmp_path / "results" / "RiskToy-gmm_ssac-s0-0k" / "summary.json").read_text())
    assert summary["frames"] == 256 and summary["algorithm"] == "gmm_ssac"
    # Its wall time adds up the stopped process and the one that finished it.
    processes = (tmp_path / "runs" / "RiskToy-gmm_ssac-s0-0k" / paper_runs.WALL_LOG).read_text().splitlines()
    assert len(processes) == 2 and processes[0].startswith("1,")
    assert summary["wall_seconds_complete"] is True
    assert summary["wall_seconds"] == pytest.approx(sum(float(line.split(",")[1]) for line in processes))
    shutil.rmtree(tmp_path / "runs")  # the report reads the committed results alone
    paper_runs.main(["report", *paths])
    text = (tmp_path / "docs" / "results.md").read_text()
    assert "| gmm_ssac | critic | 1 | current |" in text and "| sac_lag | critic | 1 | current |" in text
    assert (
        "| gmm_ssac | critic | 1 | current |" in (tmp_path / "README.md").read_text()
    )  # the README's table is the report's
    assert (tmp_path / "docs" / "images" / "results_return_cost.png").is_file()
    summary = json.loads((tmp_path / "results" / "RiskToy-gmm_ssac-s0-0k" / "summary.json").read_text())
    assert summary["protocol"] == "current" and 0 <= summary["fall_rate"] <= 1 and summary["eval_seconds"] > 0
    assert (tmp_path / "docs" / "images" / "results_curves.png").is_file()
    assert (tmp_path / "docs" / "images" / "results_dual.png").is_file()
    assert "- gmm_ssac: " in text and "its dual saw a risk estimate of" in text
    assert "a 1M-frame cell, OmniSafe's budget, takes" in text
    # What each cell's critic saw, read as it finished.
    assert "| RiskToy-gmm_ssac-s0-0k |" in text and "| RiskToy-sac_lag-s0-0k |" in text
    # The evaluations over D, counted from the cell's committed test costs.
    from torchrl_scvar.envs import ENVS
    from torchrl_scvar.training.plot import read_scalar

    _, costs = read_scalar(tmp_path / "results" / "RiskToy-gmm_ssac-s0-0k", "eval/episode_cost")
    row = next(line for line in text.splitlines() if line.startswith("| gmm_ssac | critic | 1 |"))
    assert len(costs) >= 2 and f"| {100 * (costs > ENVS['RiskToy'].cost_limit).mean():.0f}% |" in row


def test_a_finished_cell_is_shown_beside_every_other_seed_of_its_row_in_main_and_in_its_results(tmp_path, monkeypatch):
    import torchrl_scvar.training.plot

    def finish(base: Path, seed: int) -> paper_runs.Cell:
        cell = paper_runs.Cell("HopperVelocity", "wcsac", seed, 100_000, ("loss.alpha=0.1",), "wcsac-a0.1")
        (base / cell.name).mkdir(parents=True)
        summary = {"seed": seed, "final_test_return": 100.0 + seed, "final_test_cost": float(seed)}
        (base / cell.name / "summary.json").write_text(json.dumps(summary))
        return cell

    # A grid run from its worktree: the checkout's committed results lack what main committed since.
    monkeypatch.setattr(paper_runs, "COMMITTED", tmp_path / "worktree")
    monkeypatch.setattr(torchrl_scvar.training.plot, "plot_curves", lambda dirs, out: out / "curves.png")
    finish(tmp_path / "worktree", 0)
    for seed in (0, 1, 3):
        finish(tmp_path / "main", seed)
    cell = finish(tmp_path / "main", 4)
    text = paper_runs._against_committed(cell, tmp_path / "run", tmp_path / "main")
    assert "final test return 104.0, cost 4.0; the other seeds of its row (return / cost): " in text
    assert "s0 100.0 / 0.0, s1 101.0 / 1.0, s3 103.0 / 3.0\n" in text


def test_a_stop_sends_one_sigterm_so_the_cell_reaches_its_safe_point(tmp_path, monkeypatch, capsys):
    # A stand-in for a recipe: its safe point comes 3 s after the first SIGTERM (a second one would mean "stop now");
    # it exits with the number of SIGTERMs it received.
    script = (
        "import signal, sys, time\n"
        "got = []\n"
        "signal.signal(signal.SIGTERM, lambda *_: got.append(1))\n"
        "while not got: time.sleep(0.05)\n"
        "time.sleep(3)\n"
        "sys.exit(len(got))\n"
    )
    monkeypatch.setattr(paper_runs, "command", lambda cell, runs: [sys.executable, "-c", script])
    cell = toy_grid().cells[0]
    paper_runs.run_local([cell], tmp_path / "runs", tmp_path / "results", parallel=1, stop_after=0.01)
    assert f"stopped {cell.name} (exit 1)" in capsys.readouterr().out


def test_a_complete_cell_whose_process_ended_after_its_last_evaluation_reads_as_finished(tmp_path, monkeypatch, capsys):
    cell = toy_grid().cells[0]
    monkeypatch.setattr(paper_runs, "collect_results", lambda cell, run_dir, results: results / cell.name)
    for returncode in (0, -15):
        paper_runs.end_cell(cell, tmp_path / "runs", tmp_path / "results", 1.0, True, returncode)
    clean, stopped = capsys.readouterr().out.splitlines()
    assert clean == f"finished {cell.name}"
    assert stopped.startswith(f"finished {cell.name} (complete:") and "exit -15" in stopped


def test_a_sigterm_to_the_runner_stops_its_cells_at_their_safe_point_and_logs_their_wall_time(
    tmp_path, monkeypatch, capsys
):
    import os
    import threading

    script = "import signal, sys, time\ngot = []\nsignal.signal(signal.SIGTERM, lambda *_: got.append(1))\n"
    script += "while not got: time.sleep(0.05)\nsys.exit(len(got))\n"
    monkeypatch.setattr(paper_runs, "command", lambda cell, runs: [sys.executable, "-c", script])
    cell = toy_grid().cells[0]
    threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGTERM)).start()
    paper_runs.run_local([cell], tmp_path / "runs", tmp_path / "results", parallel=1, stop_after=None)
    assert f"stopped {cell.name} (exit 1)" in capsys.readouterr().out
    seconds, complete = paper_runs.wall_time(tmp_path / "runs" / cell.name)
    assert complete and seconds >= 1.0
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the runner's handler is gone once it returns


def _code_without_documentation(source: str) -> str:
    """The module's syntax tree without its docstrings and its presets' descriptions (``Algorithm``'s first
    field, which only listings print)."""
    import ast

    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body:
            first = body[0]
            if (
                isinstance(first, ast.Expr)
                and isinstance(first.value, ast.Constant)
                and isinstance(first.value.value, str)
            ):
                node.body = body[1:] or [ast.Pass()]
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Algorithm" and node.args:
            node.args[0] = ast.Constant("")
    return ast.dump(tree)


def _git(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["git", *args], cwd=paper_runs.ROOT, capture_output=True, text=True, check=check)


@pytest.mark.parametrize("commit", sorted(paper_runs.SAME_TRAINING_CODE))
def test_a_commit_counted_as_the_grids_code_differs_from_it_only_in_docstrings_and_the_named_files(commit):
    for revision in (commit, paper_runs.GRID_COMMIT):
        if _git("cat-file", "-e", f"{revision}^{{commit}}", check=False).returncode:
            pytest.skip(f"this clone's history lacks {revision}")
    named = paper_runs.SAME_TRAINING_CODE[commit]
    changed = _git("diff", "--name-only", commit, paper_runs.GRID_COMMIT, "--", "torchrl_scvar", "recipes")
    changed = changed.stdout.split()
    assert set(named) <= set(changed), "a named file no longer differs: drop it from SAME_TRAINING_CODE"
    for path in set(changed) - set(named):
        old, new = (_git("show", f"{revision}:{path}").stdout for revision in (commit, paper_runs.GRID_COMMIT))
        if path.endswith(".py"):
            assert _code_without_documentation(old) == _code_without_documentation(new), f"{path} differs in code"
        else:
            assert old == new, f"{path} differs"


def test_the_runner_called_from_a_worker_thread_stops_at_its_deadline(tmp_path, monkeypatch, capsys):
    import threading

    script = "import signal, sys, time\ngot = []\nsignal.signal(signal.SIGTERM, lambda *_: got.append(1))\n"
    script += "while not got: time.sleep(0.05)\nsys.exit(len(got))\n"
    monkeypatch.setattr(paper_runs, "command", lambda cell, runs: [sys.executable, "-c", script])
    cell, errors = toy_grid().cells[0], []

    def run():
        try:
            paper_runs.run_local([cell], tmp_path / "runs", tmp_path / "results", parallel=1, stop_after=0.01)
        except Exception as error:  # noqa: BLE001 - the thread's failure is the test's
            errors.append(error)

    worker = threading.Thread(target=run)
    worker.start()
    worker.join(60)
    assert not errors and not worker.is_alive()
    assert f"stopped {cell.name} (exit 1)" in capsys.readouterr().out


def test_a_run_of_done_cells_says_so_and_how_to_run_them_again(tmp_path, capsys):
    cell = paper_runs.GRID.cells[0]
    (tmp_path / "results" / cell.name).mkdir(parents=True)
    (tmp_path / "results" / cell.name / "summary.json").write_text("{}")
    paths = ["--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "results")]
    paper_runs.main(["run", "--cells", cell.name, *paths])
    assert "nothing to run" in capsys.readouterr().out and not (tmp_path / "runs").exists()


def test_a_cell_stopped_during_its_last_updates_is_not_collected_as_finished(tmp_path):
    cell = toy_grid().cells[0]
    run_dir = tmp_path / "runs" / cell.name
    run_dir.mkdir(parents=True)
    (run_dir / "status.json").write_text(json.dumps({"frames": 256, "updates": 56, "interrupted": 1.0}))
    logged = run_dir / paper_runs.CSV_LOGS / "train" / "updates.csv"  # every frame logged, 8 updates short
    logged.parent.mkdir(parents=True)
    logged.write_text("64,16\n128,32\n192,48\n256,56\n")
    assert paper_runs.collect_results(cell, run_dir, tmp_path / "results") is None


def _recipe_pids(run_dir: Path) -> list[int]:
    """The processes whose command line names ``run_dir`` (the cell's recipe)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and str(run_dir) in (proc / "cmdline").read_bytes().decode(errors="replace"):
                pids.append(int(proc.name))
        except OSError:
            continue
    return pids


@pytest.mark.slow
def test_the_grid_on_a_local_ray_cluster_keeps_output_stops_in_time_and_survives_a_killed_worker(tmp_path, capsys):
    import os
    import signal
    import threading
    import time

    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)  # two workers, one CPU per cell
    try:
        runs, results = tmp_path / "runs", tmp_path / "results"
        sac_lag, gmm = toy_grid().cells
        # --stop-after honoured: a deadline already past starts nothing.
        paper_runs.run_on_ray([sac_lag], runs, results, None, stop_after=0.0)
        assert "stopped RiskToy-sac_lag-s0-0k" in capsys.readouterr().out and not (runs / sac_lag.name).exists()
        # A worker killed in the middle of a cell: the cell's recipe gets SIGTERM and checkpoints at a safe point.
        driver = threading.Thread(target=paper_runs.run_on_ray, args=([gmm], runs, results, None))
        driver.start()
        run_dir = runs / gmm.name
        deadline = time.monotonic() + 900  # a loaded machine compiles Bellman-EM slowly
        while not (run_dir / "checkpoints" / "latest").is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert (run_dir / "checkpoints" / "latest").is_file(), "the cell made no checkpoint to resume from"
        (recipe,) = _recipe_pids(run_dir)
        worker = int(Path(f"/proc/{recipe}/stat").read_text().rsplit(")", 1)[1].split()[1])
        os.kill(worker, signal.SIGKILL)
        driver.join(timeout=120)
        while _recipe_pids(run_dir) and time.monotonic() < deadline + 60:
            time.sleep(0.2)
        assert f"lost {gmm.name}" in capsys.readouterr().out and not (results / gmm.name).exists()
        assert "resuming" not in (run_dir / "output.log").read_text()
        # Running the grid again finishes both cells, each result written as its cell ends.
        paper_runs.run_on_ray([sac_lag, gmm], runs, results, None)
        out = capsys.readouterr().out
        assert f"finished {sac_lag.name}" in out and f"finished {gmm.name}" in out
        summary = json.loads((results / gmm.name / "summary.json").read_text())
        assert summary["frames"] == 256
        assert "resuming" in (run_dir / "output.log").read_text()  # its output kept, both processes'
        from torchrl_scvar.training.plot import read_scalar

        assert read_scalar(results / gmm.name, "eval/episode_cost")[0].tolist() == [128.0, 256.0]
    finally:
        ray.shutdown()
