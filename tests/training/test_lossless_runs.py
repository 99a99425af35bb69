"""Runs that lose nothing and count nothing twice: resume, stops, schedules, unreadable checkpoints, bad input."""

import os
import pickle
import shutil
import signal

import pytest
import torch
from omegaconf import OmegaConf

from recipes.sac_scvar import train
from tests.training.helpers import toy_config
from torchrl_scvar.bellman_em import compiled_em_problem
from torchrl_scvar.envs import make_env
from torchrl_scvar.objectives import SafeSACLoss
from torchrl_scvar.training.checkpoint import Checkpointer, CheckpointError
from torchrl_scvar.training.config import ConfigError
from torchrl_scvar.training.factories import make_sac_loss
from torchrl_scvar.training.plot import read_scalar
from torchrl_scvar.training.run import check_finite_batch
from torchrl_scvar.training.settings import resolve_settings

BATCHES = [64.0, 128.0, 192.0, 256.0]


def resume(run_dir, *overrides):
    return train(toy_config(run_dir, f"resume={run_dir}", *overrides), [f"resume={run_dir}", *overrides])


def test_resuming_a_run_killed_before_its_first_checkpoint_logs_every_batch_once(tmp_path):
    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=sac_lag"))
    shutil.rmtree(run_dir / "checkpoints")  # as if killed before its first checkpoint, its rows logged
    summary = resume(run_dir)
    assert summary["frames"] == 256
    assert read_scalar(run_dir, "train/updates")[0].tolist() == BATCHES
    assert read_scalar(run_dir, "eval/episode_cost")[0].tolist() == [128.0, 256.0]


def test_a_latest_pointer_to_a_missing_checkpoint_falls_back_to_the_previous_one(tmp_path):
    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=sac_lag"))
    checkpoints = run_dir / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir() if p.is_dir()) == [f"{128:012d}", f"{256:012d}"]
    shutil.rmtree(checkpoints / f"{256:012d}")
    with pytest.warns(UserWarning, match="names a missing checkpoint"):
        summary = resume(run_dir)
    assert summary["frames"] == 256
    assert read_scalar(run_dir, "train/updates")[0].tolist() == BATCHES  # resumed at 128, not restarted at 0
    assert (checkpoints / "latest").read_text() == f"{256:012d}"


def test_saving_twice_at_one_frame_count_keeps_the_latest_pointer_valid(tmp_path):
    checkpointer = Checkpointer(tmp_path)
    checkpointer.save({"value": torch.tensor(1)}, 100)
    checkpointer.save({"value": torch.tensor(2)}, 100)
    assert checkpointer.latest().name == f"{100:012d}"
    assert checkpointer.load()["value"].item() == 2
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [f"{100:012d}", "latest"]


def test_a_truncated_latest_checkpoint_falls_back_to_the_previous_intact_one(tmp_path):
    checkpointer = Checkpointer(tmp_path)
    checkpointer.save({"value": torch.tensor(1)}, 100)
    path = checkpointer.save({"value": torch.tensor(2)}, 200) / "state.pt"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.warns(UserWarning, match="cannot be read"):
        assert checkpointer.load()["value"].item() == 1


class RunsCode:
    def __reduce__(self):
        return (os.system, ("echo pwned > pwned.txt",))


def test_a_checkpoint_whose_pickle_would_run_code_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    checkpointer = Checkpointer(tmp_path)
    path = checkpointer.save({"value": torch.tensor(1)}, 100) / "state.pt"
    torch.save({"value": RunsCode()}, path, pickle_protocol=pickle.HIGHEST_PROTOCOL)
    with pytest.raises(CheckpointError, match="refused"):
        checkpointer.load()
    assert not (tmp_path / "pwned.txt").exists()


def test_the_replay_buffer_is_checkpointed_exactly_and_only_its_filled_part(tmp_path):
    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=sac_lag", "replay_buffer.size=100000"))
    state = torch.load(run_dir / "checkpoints" / f"{256:012d}" / "replay.pt", weights_only=True)
    assert state["size"] == 256 and state["data"]["observation"].shape[0] == 256
    from torchrl_scvar.training.factories import make_replay_buffer
    from torchrl_scvar.training.settings import resolve_settings

    config = resolve_settings(toy_config(run_dir, "replay_buffer.size=100000")).config
    buffer = make_replay_buffer(config, run_dir)
    Checkpointer(run_dir).load(buffer)
    assert len(buffer) == 256 and buffer._writer._cursor == 256
    torch.testing.assert_close(buffer.storage.get(torch.arange(256))["observation"], state["data"]["observation"])


def test_tensorboard_logs_are_trimmed_on_resume(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=sac_lag", "logger.backend=tensorboard"))
    shutil.rmtree(run_dir / "checkpoints" / f"{256:012d}")
    (run_dir / "checkpoints" / "latest").write_text(f"{128:012d}")  # as if killed after the first checkpoint
    resume(run_dir)
    events = EventAccumulator(str(run_dir / "logs" / "train"))  # the hyperparameters have a directory of their own
    events.Reload()
    assert [event.step for event in events.Scalars("train/updates")] == [64, 128, 192, 256]


def test_a_new_run_refuses_the_directory_of_an_existing_one(tmp_path):
    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=sac_lag"))
    with pytest.raises(ConfigError, match=f"resume={run_dir}"):
        train(toy_config(run_dir, "algorithm=sac_lag"))


def test_resuming_a_finished_run_does_nothing(tmp_path, capsys):
    run_dir = tmp_path / "run"
    first = train(toy_config(run_dir, "algorithm=sac_lag"))
    printed = capsys.readouterr().out
    assert f"run directory: {run_dir}" in printed and f"finished at 256 frames: {run_dir}" in printed
    summary = resume(run_dir)
    assert "has finished its 256 frames" in capsys.readouterr().out
    assert read_scalar(run_dir, "eval/episode_cost")[0].tolist() == [128.0, 256.0]
    assert summary == first


def test_a_resumed_run_follows_its_new_schedules_at_once(tmp_path):
    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=sac_lag", "collector.total_frames=128"))
    resume(run_dir, "collector.total_frames=384", "eval.interval_frames=64")
    assert read_scalar(run_dir, "eval/episode_cost")[0].tolist() == [128.0, 192.0, 256.0, 320.0, 384.0]


def test_a_stop_during_the_updates_logs_and_checkpoints_the_batch_it_counted(tmp_path, monkeypatch):
    calls = []
    forward = SafeSACLoss.forward

    def forward_then_stop(self, batch):
        calls.append(1)
        if len(calls) == 20:  # in the second batch of updates
            os.kill(os.getpid(), signal.SIGINT)
        return forward(self, batch)

    monkeypatch.setattr(SafeSACLoss, "forward", forward_then_stop)
    run_dir = tmp_path / "run"
    summary = train(toy_config(run_dir, "algorithm=sac_lag", "collector.total_frames=1024"))
    assert summary["interrupted"] == 1.0
    saved = int((run_dir / "checkpoints" / "latest").read_text())
    frames, updates = read_scalar(run_dir, "train/updates")
    assert frames.tolist() == [float(f) for f in range(64, saved + 1, 64)]
    assert updates[-1] == summary["updates"] == 20
    assert torch.load(run_dir / "checkpoints" / f"{saved:012d}" / "state.pt")["counters"]["updates"] == 20


def stop_at_update(monkeypatch, number):
    """SIGINT the process during the ``number``-th update (the loss's forward)."""
    calls = []
    forward = SafeSACLoss.forward

    def forward_then_stop(self, batch):
        calls.append(1)
        if len(calls) == number:
            os.kill(os.getpid(), signal.SIGINT)
        return forward(self, batch)

    monkeypatch.setattr(SafeSACLoss, "forward", forward_then_stop)


def test_a_stop_during_the_last_batchs_updates_leaves_a_run_that_resuming_completes(tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "run"
    stop_at_update(monkeypatch, 56)  # in the last batch's updates (49-64): every frame of the budget is collected
    summary = train(toy_config(run_dir, "algorithm=sac_lag"))
    assert summary["frames"] == 256 and summary["updates"] == 56 and summary["interrupted"] == 1.0
    assert f"stopped at 256 frames: {run_dir}" in capsys.readouterr().out
    counters = torch.load(run_dir / "checkpoints" / f"{256:012d}" / "state.pt")["counters"]
    assert counters == {"frames": 256, "updates": 56, "updates_owed": 8}
    monkeypatch.undo()
    summary = resume(run_dir)
    assert summary["frames"] == 256 and summary["updates"] == 64 and summary["interrupted"] == 0.0
    assert torch.load(run_dir / "checkpoints" / f"{256:012d}" / "state.pt")["counters"]["updates_owed"] == 0
    assert read_scalar(run_dir, "train/updates")[1].tolist() == [16, 32, 48, 56, 64]
    assert "has finished" in (resume(run_dir) and capsys.readouterr().out)


def test_updates_owed_by_a_stop_are_taken_first_on_resume(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    stop_at_update(monkeypatch, 20)  # in the second batch's updates
    train(toy_config(run_dir, "algorithm=sac_lag"))
    monkeypatch.undo()
    summary = resume(run_dir)
    assert summary["updates"] == 64  # as a run that was never stopped: 16 per batch of 64 frames
    assert read_scalar(run_dir, "train/updates")[1].tolist() == [16, 20, 48, 64]


def test_a_budget_that_ends_inside_the_warmup_is_refused_before_work(tmp_path):
    overrides = ["collector.total_frames=128", "collector.init_random_frames=192"]
    with pytest.raises(ConfigError, match="collector.total_frames=128 ends inside the warm-up"):
        train(toy_config(tmp_path / "run", *overrides), overrides)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "overrides, expected",
    [
        (
            ["+loss.alpah=0.1"],
            "this recipe reads no 'loss.alpah' (+key adds or removes a key); did you mean loss.alpha?",
        ),
        (["algorithm=sac_lag", "loss.alpha=0.1"], "loss.alpha: no effect for algorithm=sac_lag (its risk, expectation"),
        (
            ["algorithm=sac", "loss.dual=statewise"],
            "loss.dual: no effect for algorithm=sac (it has no cost constraint)",
        ),
        (["algorithm=gmm_ssac", "loss.dual_cap=5"], "loss.dual_cap: no effect for algorithm=gmm_ssac (it is the state"),
        (["algorithm=wcsac", "loss.num_components=8"], "loss.num_components: no effect for algorithm=wcsac (its cost"),
        (["algorithm=gmm_ssac_plus", "loss.augmented_scale=5"], "loss.augmented_scale: no effect for algorithm=gmm_"),
        (["algorithm=cal", "loss.weight_floor=0.1"], "loss.weight_floor: no effect for algorithm=cal"),
        (["algorithm=ppo_lag"], "algorithm='ppo_lag' is a preset of recipes/ppo_scvar.py: run it there"),
        (["algorithm=sac_lag", "loss.dual_signal=episode_risk"], "loss.dual_signal: no effect for algorithm=sac_lag"),
        (["algorithm=sac_lag", "loss.dual_signal=pid_risk"], "pid_risk reads the preset's risk level on the episode"),
        (["algorithm=sac_lag", "loss.dual_window=5"], "loss.dual_window: no effect for algorithm=sac_lag (it is a"),
        (["loss.dual_signal=episode_costs"], "loss.dual_signal='episode_costs' is not one of ['critic', 'episode_"),
        (["loss.dual_signal=pid", "loss.dual_window=0"], "loss.dual_window=0 must be >= 1"),
        (["loss.dual_signal=pid", "loss.dual_warmup_frames=-1"], "loss.dual_warmup_frames=-1 must be >= 0"),
        (
            ["algorithm=sac_pid", "loss.measured_actor_risk=expectation"],
            "loss.measured_actor_risk: no effect for algorithm=sac_pid (it steers a measured lambda's share beside",
        ),
        (["algorithm=gmm_ssac_measured", "loss.measured_actor_risk=mean"], "loss.measured_actor_risk='mean' is not"),
        (
            ["algorithm=gmm_ssac", "loss.statewise_threshold=cost_limit"],
            "loss.statewise_threshold: no effect for algorithm=gmm_ssac (it is the state-wise multiplier's",
        ),
        (["algorithm=gmm_ssac_plus", "loss.statewise_threshold=D"], "loss.statewise_threshold='D' is not one of"),
    ],
)
def test_options_the_preset_does_not_read_are_refused_before_work(tmp_path, overrides, expected):
    with pytest.raises(ConfigError) as error:
        train(toy_config(tmp_path / "run", *overrides), overrides)
    assert expected in str(error.value)
    assert not (tmp_path / "run").exists()


def test_a_resume_that_changes_the_build_names_the_run_directory(tmp_path):
    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=sac_lag"))
    with pytest.raises(
        ConfigError, match=f"resume='{run_dir}' continues the run as it was built; these cannot change: "
    ):
        resume(run_dir, "algorithm=wcsac")


def test_the_run_directory_records_the_values_used_and_what_a_resume_changed(tmp_path):
    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=gmm_ssac", "collector.total_frames=128"))
    resolved = OmegaConf.load(run_dir / "resolved.yaml")
    assert resolved.resolved.alpha == 0.5 and resolved.resolved.cost_limit == 1.0 and resolved.resolved.horizon == 10
    assert resolved.resolved.threshold == pytest.approx(0.956179, abs=1e-6)  # Eq. 19 with D 1, T 10, gamma 0.99
    assert list(resolved.resolved.loc_range) == [0.0, 1.25] and resolved.resolved.dual == "batch"
    resume(run_dir, "collector.total_frames=256")
    assert OmegaConf.load(run_dir / "config.yaml").collector.total_frames == 256
    resumes = OmegaConf.to_container(OmegaConf.load(run_dir / "resolved.yaml").resumes)
    assert resumes == [{"frames": 128, "changed": {"total_frames": [128, 256]}}]


def test_hyperparameters_reach_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer
    from tensorboard.plugins.hparams import plugin_data_pb2

    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=wcsac", "logger.backend=tensorboard", "collector.total_frames=128"))
    events = EventMultiplexer().AddRunsFromDirectory(str(run_dir / "logs"))
    events.Reload()
    content = events.PluginRunToTagToContent("hparams")
    session = next(
        plugin_data_pb2.HParamsPluginData.FromString(data).session_start_info
        for tags in content.values()
        for tag, data in tags.items()
        if tag == "_hparams_/session_start_info"
    )
    hparams = {key: value.ListFields()[0][1] for key, value in session.hparams.items()}
    assert hparams["algorithm"] == "wcsac" and hparams["alpha"] == 0.5 and hparams["augmented_scale"] == 10.0


@pytest.mark.parametrize(
    "overrides, expected",
    [
        (["resume=/nonexistent/run"], "resume='/nonexistent/run': no such directory"),
        (["checkpoint.keep=0"], "checkpoint.keep=0 must be >= 1"),
        (["collector.backend=glo"], "collector.backend='glo' is not one of ['gloo', 'nccl']"),
        (["replay_buffer.storage=memmmap"], "replay_buffer.storage='memmmap' is not one of ['memmap', 'memory']"),
        (["device=gpu"], "device='gpu' is not one of ['cpu', 'cuda', 'cuda:<index>']"),
        (["compile.mode=fast"], "compile.mode='fast' is not one of ['default', 'max-autotune', "),
        (["compile.compile=yes"], "compile.compile='yes' must be true or false"),
        (["compile.cudagraphs=true"], "compile.cudagraphs=true needs device=cuda"),
        (["compile.bellman_em=1"], "compile.bellman_em=1 must be true, false or null"),
    ],
)
def test_bad_values_get_one_clear_line_before_any_directory_is_made(tmp_path, overrides, expected):
    with pytest.raises(ConfigError) as error:
        train(toy_config(tmp_path / "run", *overrides), overrides)
    assert expected in str(error.value)
    assert not (tmp_path / "run").exists()


def test_a_compiled_em_step_without_a_cpp_compiler_is_refused_before_work(tmp_path, monkeypatch):
    import torch._inductor.cpp_builder

    def no_compiler():
        raise RuntimeError("no working C++ compiler found")

    monkeypatch.setattr(torch._inductor.cpp_builder, "get_cpp_compiler", no_compiler)
    compiled_em_problem.cache_clear()
    try:
        with pytest.raises(
            ConfigError, match="compile.bellman_em=true on a CPU: torch.compile needs a C\\+\\+ compiler"
        ):
            train(toy_config(tmp_path / "run", "algorithm=gmm_ssac", "compile.bellman_em=true"))
        # By default (null) Bellman-EM is compiled only where it can be: here it runs eagerly, with no warning.
        critic = make_sac_loss(
            resolve_settings(toy_config(tmp_path / "eager", "algorithm=gmm_ssac")), make_env("RiskToy")
        )
        assert not critic[0].constraint.cost_critic._compiled_em_on("cpu")
    finally:
        compiled_em_problem.cache_clear()
    assert not (tmp_path / "run").exists()
    # A preset without a GMM critic compiles nothing, so it needs no compiler.
    assert train(toy_config(tmp_path / "sac_lag", "algorithm=sac_lag", "compile.bellman_em=true"))["frames"] > 0


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without CUDA")
def test_cuda_without_cuda_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="device='cuda' but CUDA is not available here"):
        train(toy_config(tmp_path / "run", "device=cuda"))


def test_resume_refuses_another_algorithm(tmp_path):
    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=sac_lag"))
    with pytest.raises(ConfigError, match="algorithm='gmm_ssac' \\(the run's: 'sac_lag'\\)"):
        resume(run_dir, "algorithm=gmm_ssac")


def test_a_run_stored_before_an_option_existed_resumes_with_its_default(tmp_path):
    from omegaconf import OmegaConf

    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=gmm_ssac", "collector.total_frames=512"))
    stored = OmegaConf.load(run_dir / "config.yaml")
    del stored.loss["positive_map"]  # as written by a version without the option
    OmegaConf.save(stored, run_dir / "config.yaml")
    assert resume(run_dir, "collector.total_frames=768")["frames"] == 768


def test_a_batch_with_a_nan_cost_is_refused_with_its_key():
    from tests.objectives.helpers import make_batch

    batch = make_batch()
    check_finite_batch(batch, 0)
    batch["next", "cost"][3] = float("nan")
    with pytest.raises(ValueError, match="non-finite values in \\('next', 'cost'\\)"):
        check_finite_batch(batch, 512)


def test_an_exported_agent_loads_weights_only_and_acts_as_trained(tmp_path):
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_scvar.training.export import export_agent, load_agent, main

    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=gmm_ssac"))
    path = main([str(run_dir), str(tmp_path / "agent.pt")])
    assert set(torch.load(path, weights_only=True)) == {"config", "loss"}
    loss, actor, config = load_agent(path)
    assert config.algorithm == "gmm_ssac"
    state = Checkpointer(run_dir).load()["agent"]["loss"]
    for key, value in loss.state_dict().items():
        torch.testing.assert_close(value, state[key])
    observation = TensorDict({"observation": torch.eye(16)[:2]}, [2])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        assert actor(observation)["action"].shape == (2, 1)
    assert export_agent(run_dir, tmp_path / "again.pt").is_file()


def test_a_measured_multipliers_window_is_checkpointed_and_a_resume_records_each_batch_once(tmp_path, monkeypatch):
    from torchrl_scvar.objectives import MeasuredMultiplier

    run_dir = tmp_path / "run"
    train(toy_config(run_dir, "algorithm=sac_pid"))
    shutil.rmtree(run_dir / "checkpoints" / f"{256:012d}")  # as if killed after the checkpoint at 128 frames
    (run_dir / "checkpoints" / "latest").write_text(f"{128:012d}")
    saved = torch.load(run_dir / "checkpoints" / f"{128:012d}" / "state.pt")["agent"]["loss"]
    assert torch.isfinite(saved["constraint.measured.costs"]).sum() > 0  # the window is in the checkpoint
    records, record = [], MeasuredMultiplier.record

    def recording(self, costs, frames):
        records.append((frames, torch.equal(self.costs, saved["constraint.measured.costs"]) if not records else None))
        record(self, costs, frames)

    monkeypatch.setattr(MeasuredMultiplier, "record", recording)
    resume(run_dir)
    # The resumed run starts from the checkpoint's window (nothing lost) and records the batches after it once.
    assert records == [(192, True), (256, None)]
