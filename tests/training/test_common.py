import os
import signal

import pytest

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


def test_training_rates_and_eta_leave_the_warm_up_out(monkeypatch):
    from torchrl_scvar.training import common

    now = iter([0.0, 1.0, 2.0, 3.0, 13.0])
    monkeypatch.setattr(common.time, "perf_counter", lambda: next(now))
    clock = common.TrainingClock(frames=0, updates=0, warmup_frames=100)
    assert clock.tick(50, 0) == {"warmup_fps": 50.0} and clock.phase(50) == "warm-up"
    assert clock.tick(100, 0) == {"warmup_fps": 50.0}
    assert clock.tick(150, 50) == {} and clock.phase(150) == "training"  # the training clock starts here
    # 50 frames and 50 updates in 10 s of training; the warm-up's 50 frames/s are not mixed in.
    rates = clock.tick(200, 100)
    assert rates == {"fps": 5.0, "updates_per_s": 5.0}
    bar = common.ProgressBar(total=1200, initial=0, enabled=False)
    bar.update(200, clock.phase(200), rates)
    assert bar.recent["eta"] == "3m20s"  # 1000 frames left at 5 frames/s
