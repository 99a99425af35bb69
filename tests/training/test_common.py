import os
import signal

import pytest

from torchrl_scvar.training import common
from torchrl_scvar.training.common import stop_at_safe_points, stop_requested


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_is_noted_for_the_next_safe_point_and_a_second_one_raises_at_once(signum):
    before = signal.getsignal(signum)
    reached = []
    with stop_at_safe_points():
        assert not stop_requested()
        os.kill(os.getpid(), signum)
        reached.append("after the signal")  # the signal did not interrupt the work in progress
        assert stop_requested()  # the loop sees it at its next safe point
    assert reached == ["after the signal"]
    with pytest.raises(KeyboardInterrupt), stop_at_safe_points():
        os.kill(os.getpid(), signum)
        os.kill(os.getpid(), signum)
        reached.append("after the second signal")
    assert reached == ["after the signal"]
    assert signal.getsignal(signum) is before
    assert not stop_requested()  # outside the block nothing is pending


def test_training_rates_and_eta_leave_the_warm_up_and_the_compiling_batch_out(monkeypatch):
    now = iter([0.0, 1.0, 2.0, 12.0, 100.0, 120.0, 130.0])
    monkeypatch.setattr(common.time, "perf_counter", lambda: next(now))
    clock = common.TrainingClock(frames=0, updates=0, warmup_frames=100)
    assert clock.tick(50, 0) == {"warmup_fps": 50.0} and clock.phase(50) == "warm-up"
    # The batch that reaches the warm-up's end runs the first updates (and compiles): no rate, the clock starts.
    assert clock.phase(100) == "training" and clock.tick(100, 50) == {}
    # 50 frames and 50 updates in 10 s of training; neither the warm-up's 50 frames/s nor the first batch is in.
    rates = clock.tick(150, 100)
    assert rates == {"fps": 5.0, "updates_per_s": 5.0}
    bar = common.ProgressBar(total=1150, initial=0, enabled=False)
    bar.update(150, clock.phase(150), rates)
    assert bar.recent["eta"] == "3m20s"  # 1000 frames left at 5 frames/s
    resumed = common.TrainingClock(frames=500, updates=400, warmup_frames=100)
    assert resumed.tick(550, 450) == {}  # a resumed process compiles again
    assert resumed.tick(600, 500) == {"fps": 5.0, "updates_per_s": 5.0}


def test_progress_bar_keeps_its_fields_and_is_quiet_without_a_terminal(capsys):
    bar = common.ProgressBar(total=1000, initial=0, enabled=True)  # pytest's stderr is no terminal
    assert bar.bar.disable
    assert list(bar.recent) == ["phase", "fps", "upd_s", "eta"] and bar.recent["eta"] == "-"
    bar.update(100, "warm-up", {"warmup_fps": 50.0}, kappa=1.0)
    bar.show_phase("compiling")
    bar.update(100, "training", {}, kappa=2.0)  # the first training batch: no rate yet, the fields stay
    assert bar.recent == {"phase": "training", "fps": "-", "upd_s": "-", "eta": "-", "kappa": "2"}
    bar.close()
    assert capsys.readouterr().err == ""


def test_a_cpu_run_drops_torchs_missing_cuda_notice_and_nothing_else():
    import logging

    from torchrl_scvar.training.run import _not_the_missing_cuda_notice

    def record(message):
        return logging.LogRecord("torch.utils.cpp_extension", logging.WARNING, __file__, 1, message, ("/usr",), None)

    assert not _not_the_missing_cuda_notice(record("No CUDA runtime is found, using CUDA_HOME='%s'"))
    assert _not_the_missing_cuda_notice(record("Error building extension %s"))


def test_csv_logs_carry_a_header_leave_no_empty_folders_and_trim_past_a_checkpoint(tmp_path):
    from torchrl_scvar.training.factories import make_logger

    logger = make_logger({"logger": {"backend": "csv"}}, tmp_path)
    for frames in (100, 200, 300):
        logger.log_scalar("eval/episode_cost", frames / 10, step=frames)
    path = tmp_path / "logs" / "train" / "scalars" / "eval" / "episode_cost.csv"
    assert path.read_text().splitlines() == ["frames,eval/episode_cost", "100,10.0", "200,20.0", "300,30.0"]
    assert sorted(p.name for p in (tmp_path / "logs" / "train").iterdir()) == ["scalars"]
    common.trim_logs(tmp_path, 200)
    assert common.read_log_csv(path).tolist() == [[100.0, 10.0], [200.0, 20.0]]
    assert path.read_text().startswith("frames,")
    assert common.read_log_csv(tmp_path / "absent.csv").shape == (0, 2)
