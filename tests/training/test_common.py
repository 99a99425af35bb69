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
