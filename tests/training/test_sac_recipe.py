import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from recipes.sac_scvar import train as run
from tests.training.helpers import RECIPES, toy_command_line, toy_config
from torchrl_scvar.objectives import ALGORITHMS
from torchrl_scvar.training.config import ConfigError
from torchrl_scvar.training.plot import read_scalar

# The baselines and the paper's method in the default suite, every other preset with --run-slow.
FAST_PRESETS = ("sac", "sac_lag", "sac_pid", "wcsac", "cal", "gmm_ssac", "gmm_ssac_plus", "gmm_ssac_measured")


@pytest.mark.parametrize(
    "algorithm", [pytest.param(a, marks=[] if a in FAST_PRESETS else pytest.mark.slow) for a in sorted(ALGORITHMS)]
)
def test_every_preset_trains_on_the_toy_env(algorithm, tmp_path):
    summary = run(toy_config(tmp_path / "run", f"algorithm={algorithm}"))
    assert summary["frames"] == 256
    assert 0 <= summary["violation_rate"] <= 1
    _, updates = read_scalar(tmp_path / "run", "train/updates")
    # As TorchRL's SAC: updates from the batch that reaches init_random_frames (64) on, a quarter update per frame.
    assert updates.tolist() == [16, 32, 48, 64]
    frames, costs = read_scalar(tmp_path / "run", "eval/episode_cost")
    assert frames.tolist() == [128.0, 256.0] and np.isfinite(costs).all()
    if ALGORITHMS[algorithm].constrained:
        _, kappa = read_scalar(tmp_path / "run", "loss/kappa")
        assert len(kappa) and (kappa >= 0).all()
    assert (tmp_path / "run" / "checkpoints" / "latest").read_text() == f"{256:012d}"


@pytest.mark.parametrize("switch", [True, False, None])
def test_the_compile_section_sets_the_gmm_critics_compiled_em_option(switch, tmp_path):
    from torchrl_scvar.envs import make_env
    from torchrl_scvar.training.factories import make_sac_loss
    from torchrl_scvar.training.settings import resolve_settings

    value = {True: "true", False: "false", None: "null"}[switch]
    settings = resolve_settings(toy_config(tmp_path, "algorithm=gmm_ssac", f"compile.bellman_em={value}"))
    loss, _ = make_sac_loss(settings, make_env("RiskToy"))
    assert loss.constraint.cost_critic.compiled_em is switch  # None: on where torch can compile it


@pytest.mark.parametrize(
    "algorithm, value, expected",
    [
        ("sac_lag", "null", -1.0),
        ("gmm_ssac_measured", "null", -2.0),
        ("gmm_ssac_measured", "auto", -1.0),
        ("sac", "-0.5", -0.5),
    ],
)
def test_sacs_entropy_target_is_the_users_else_the_presets_per_action_dimension(algorithm, value, expected, tmp_path):
    from torchrl_scvar.envs import make_env
    from torchrl_scvar.training.factories import make_sac_loss
    from torchrl_scvar.training.settings import resolve_settings

    settings = resolve_settings(toy_config(tmp_path, f"algorithm={algorithm}", f"loss.target_entropy={value}"))
    loss, _ = make_sac_loss(settings, make_env("RiskToy"))  # one action dimension
    assert loss.target_entropy.item() == expected
    recorded = {"null": "-2 x dim(A)" if algorithm == "gmm_ssac_measured" else "auto"}.get(value, value)
    assert str(settings.resolved()["target_entropy"]) == recorded
    with pytest.raises(ConfigError, match="loss.target_entropy='high' must be a number or 'auto'"):
        run(toy_config(tmp_path / "bad", "loss.target_entropy=high"))


@pytest.mark.slow
def test_a_compiled_update_matches_the_eager_one():
    import torch._inductor.config

    from benchmarks._timing import make_bench_loss, random_transitions
    from torchrl_scvar.training.factories import compile_update

    def update_of(compiled):
        torch.manual_seed(0)
        loss = make_bench_loss("gmm_ssac", torch.device("cpu"), hidden=(32, 32), num_samples=64, compiled_em=False)
        optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)
        batch = random_transitions(64, 11, 3, torch.device("cpu"))

        def update(batch):
            out = loss(batch)
            optimizer.zero_grad(set_to_none=True)
            sum(value for key, value in out.items() if key.startswith("loss_")).backward()
            optimizer.step()
            return out.detach()

        wrapped = compile_update({"compile": {"compile": compiled, "mode": None, "cudagraphs": False}}, update)
        assert (wrapped is update) != compiled
        return loss, batch, wrapped

    (eager_loss, batch, eager), (compiled_loss, _, compiled) = update_of(False), update_of(True)
    # Compiled code draws its own random numbers unless told to fall back to eager's generator.
    with torch._inductor.config.patch(fallback_random=True):
        for _ in range(2):
            torch.manual_seed(1)
            expected = eager(batch.clone())
            torch.manual_seed(1)
            out = compiled(batch.clone())
            for key in expected.keys():
                torch.testing.assert_close(out[key], expected[key], rtol=1e-4, atol=1e-5, msg=key)
    for (name, value), (_, other) in zip(eager_loss.named_parameters(), compiled_loss.named_parameters(), strict=True):
        torch.testing.assert_close(other, value, rtol=1e-4, atol=1e-5, msg=name)


@pytest.mark.slow
def test_the_recipe_trains_with_a_compiled_update(tmp_path):
    summary = run(toy_config(tmp_path / "run", "algorithm=gmm_ssac", "compile.compile=true"))
    assert summary["frames"] == 256 and summary["updates"] == 4 * 16


def test_gmm_ssac_trains_on_batched_hopper_copies(tmp_path):
    summary = run(toy_config(tmp_path / "run", "env=HopperVelocity", "collector.num_envs=4", "eval.episodes=1"))
    assert summary["frames"] == 256
    frames, costs = read_scalar(tmp_path / "run", "train/episode_cost")
    _, updates = read_scalar(tmp_path / "run", "train/updates")
    assert updates[-1] == 4 * 16
    # Random early actions make the hopper fall: episodes end in the batches, each costing at most its length.
    assert len(costs) and ((costs >= 0) & (costs <= 256)).all()
    state = torch.load(tmp_path / "run" / "checkpoints" / f"{256:012d}" / "state.pt", weights_only=False)
    assert state["counters"]["frames"] == 256


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["multi_sync", "multi_async", "distributed", "ray"])
def test_each_collector_kind_trains_with_two_workers(kind, tmp_path):
    if kind == "ray":
        pytest.importorskip("ray")
    summary = run(
        toy_config(
            tmp_path / "run",
            f"collector.kind={kind}",
            "collector.num_workers=2",
            "algorithm=sac_lag",
            f"collector.tcp_port={10100 + os.getpid() % 500}",
        )
    )
    assert summary["frames"] == 256
    frames, _ = read_scalar(tmp_path / "run", "train/updates")
    assert frames.max() == 256


@pytest.mark.parametrize(
    "overrides, expected",
    [
        (
            ["algorithm=gmm", "env=Hopper", "loss.blend=1.5"],
            [
                "algorithm='gmm' is not one of ['cal'",
                "env='Hopper' is not one of ['AntVelocity'",
                "loss.blend=1.5 must be <= 1",
            ],
        ),
        (["collector.total_frames=10"], ["collector.total_frames=10 is smaller than collector.frames_per_batch=64"]),
        (
            ["collector.total_frames=100"],
            ["collector.total_frames=100 must be a multiple of collector.frames_per_batch=64"],
        ),
        (
            ["collector.kind=cluster", "optim.lr.actor=0"],
            ["collector.kind='cluster' is not one of", "optim.lr.actor=0 must be > 0"],
        ),
        (
            ["env=SafetyCarGoal1", "collector.num_envs=2"],
            ["collector.num_envs > 1 is not available for the Safety-Gymnasium tasks"],
        ),
        (["loss.scvar_excess=maybe"], ["loss.scvar_excess='maybe' must be true, false or null"]),
        (
            ["env=HopperVelocity", "collector.num_envs=3"],
            ["collector.frames_per_batch=64 must split evenly over 1 worker(s) and collector.num_envs=3"],
        ),
    ],
)
def test_bad_configuration_fails_before_any_work(tmp_path, overrides, expected):
    with pytest.raises(ConfigError) as error:
        run(toy_config(tmp_path / "run", *overrides))
    for text in expected:
        assert text in str(error.value)
    assert not (tmp_path / "run").exists()


def recipe_command(run_dir, *overrides):
    algorithm = next((o.split("=", 1)[1] for o in overrides if o.startswith("algorithm=")), "gmm_ssac")
    toy = toy_command_line("sac_scvar", algorithm)
    return [sys.executable, str(RECIPES / "sac_scvar.py"), *toy, f"run_dir={run_dir}", *overrides]


@pytest.mark.slow
def test_kill_and_resume_reaches_the_frame_budget_exactly(tmp_path):
    run_dir = tmp_path / "run"
    overrides = [
        "collector.total_frames=1024",
        "checkpoint.interval_frames=128",
        "eval.interval_frames=512",
        "algorithm=sac_lag",
    ]
    process = subprocess.Popen(
        recipe_command(run_dir, *overrides), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    latest = run_dir / "checkpoints" / "latest"
    deadline = time.time() + 120
    while time.time() < deadline and not (latest.is_file() and int(latest.read_text()) >= 384):
        time.sleep(0.05)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    killed_at = int(latest.read_text())
    assert 384 <= killed_at < 1024
    subprocess.run(
        [sys.executable, str(RECIPES / "sac_scvar.py"), f"resume={run_dir}"],
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        timeout=300,
    )
    frames, updates = read_scalar(run_dir, "train/updates")
    # Every batch logged once, in order, up to the budget: no frames lost, none counted twice.
    assert frames.tolist() == list(range(64, 1025, 64))
    assert (np.diff(updates) >= 0).all()
    state = torch.load(run_dir / "checkpoints" / f"{1024:012d}" / "state.pt", weights_only=False)
    assert state["counters"]["frames"] == 1024


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["single", "multi_sync"])
def test_ctrl_c_writes_a_checkpoint(tmp_path, kind):
    run_dir = tmp_path / "run"
    process = subprocess.Popen(
        recipe_command(
            run_dir,
            "collector.total_frames=102400",
            "checkpoint.interval_frames=102400",
            "eval.interval_frames=102400",
            f"collector.kind={kind}",
            "collector.num_workers=2",
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    logs = run_dir / "logs" / "train" / "scalars" / "train" / "updates.csv"
    deadline = time.time() + 120
    # Three logged batches (after the header line): the run is past its warm-up and has taken updates.
    while time.time() < deadline and not (logs.is_file() and len(logs.read_text().splitlines()) >= 4):
        time.sleep(0.05)
    # A terminal's Ctrl-C reaches the whole process group, collector workers included.
    os.killpg(process.pid, signal.SIGINT)
    assert process.wait(timeout=120) == 0
    saved = int((run_dir / "checkpoints" / "latest").read_text())
    assert 192 <= saved < 102400


def test_the_recipe_reports_a_bad_configuration_without_a_traceback(tmp_path):
    result = subprocess.run(
        recipe_command(tmp_path / "run", "algorithm=ppo"), capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 1
    assert "invalid configuration:" in result.stderr and "Traceback" not in result.stderr


def test_a_crash_while_saving_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    from torchrl_scvar.training.checkpoint import Checkpointer

    checkpointer = Checkpointer(tmp_path)
    checkpointer.save({"value": 1}, 100)

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError):
        checkpointer.save({"value": 2}, 200)
    monkeypatch.undo()
    assert checkpointer.latest().name == f"{100:012d}"
    assert checkpointer.load() == {"value": 1}


def test_memmap_replay_buffer_and_tensorboard_logger(tmp_path):
    run_dir = tmp_path / "run"
    summary = run(
        toy_config(run_dir, "algorithm=sac_lag", "replay_buffer.storage=memmap", "logger.backend=tensorboard")
    )
    assert summary["frames"] == 256
    assert any((run_dir / "replay_buffer_storage").iterdir())
    assert list((run_dir / "logs").rglob("events.out.tfevents.*"))


def _wandb_record_bytes(path) -> bytes:
    """An offline wandb run file's records, joined: the file is in LevelDB's log format, 32 KiB blocks where a
    record crossing into the next block continues after a 7-byte fragment header, which would split a name in two."""
    data, block = path.read_bytes(), 32768
    return data[:block] + b"".join(data[start + 7 : start + block] for start in range(block, len(data), block))


def test_wandb_logs_offline_by_default(tmp_path):
    run_dir = tmp_path / "run"
    run(toy_config(run_dir, "algorithm=sac", "logger.backend=wandb"))
    (record,) = (run_dir / "logs").rglob("offline-run-*/run-*.wandb")
    names = (b"eval/episode_cost", b"train/updates", b"loss/loss_actor")
    # wandb-core writes the run file from its own process, which can lag ``finish()`` on a loaded machine (once in CI
    # the file held only its 7-byte header when read): wait for it a while rather than read it once.
    deadline = time.monotonic() + 60
    while True:
        records = _wandb_record_bytes(record)
        missing = [name for name in names if name not in records]
        if not missing or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    # The run file (wandb's protobuf records) holds every logged scalar by name.
    assert not missing, f"{missing} not in {record} ({len(records)} bytes of records)"
    # The resolved values reach wandb's config, so runs can be filtered by algorithm or threshold there.
    assert b"threshold" in records and b"cost_limit" in records


def test_wandb_record_bytes_joins_a_name_split_at_a_block_boundary(tmp_path):
    # A record's data crossing the 32 KiB boundary, with the fragment header (crc, length, type LAST) there.
    path = tmp_path / "run.wandb"
    path.write_bytes(b"x" * (32768 - 4) + b"loss" + b"\x12}\xb9\xe2\x0f\x00\x04" + b"/loss_actor" + b"y" * 10)
    assert b"loss/loss_actor" not in path.read_bytes()
    assert b"loss/loss_actor" in _wandb_record_bytes(path)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["distributed", "ray"])
def test_worker_collectors_shut_down_quietly(tmp_path, kind):
    result = subprocess.run(
        recipe_command(
            tmp_path / "run",
            f"collector.kind={kind}",
            "collector.num_workers=2",
            "algorithm=sac_lag",
            f"collector.tcp_port={10300 + os.getpid() % 500}",
        ),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    output = result.stdout + result.stderr
    assert "terminate called" not in output and "policy=ProbabilisticActor(" not in output
    assert len(output.splitlines()) < 12, output


@pytest.mark.parametrize("env", ["RiskToySmooth", "RiskToySpread"])
def test_the_other_toys_train_through_the_recipe(env, tmp_path):
    summary = run(toy_config(tmp_path / "run", f"env={env}", "algorithm=gmm_ssac_plus"))
    assert summary["frames"] == 256 and 0 <= summary["violation_rate"] <= 1
