import os
import signal

import pytest

from torchrl_scvar.training.common import safe_point, stop_at_safe_points


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_waits_for_the_next_safe_point_and_a_second_one_raises_at_once(signum):
    before = signal.getsignal(signum)
    reached = []
    with pytest.raises(KeyboardInterrupt), stop_at_safe_points():
        safe_point()
        os.kill(os.getpid(), signum)
        reached.append("after the signal")  # the signal did not interrupt the work in progress
        safe_point()
        reached.append("after the safe point")
    assert reached == ["after the signal"]
    with pytest.raises(KeyboardInterrupt), stop_at_safe_points():
        os.kill(os.getpid(), signum)
        os.kill(os.getpid(), signum)
        reached.append("after the second signal")
    assert reached == ["after the signal"]
    assert signal.getsignal(signum) is before
    safe_point()  # outside the block nothing is pending
