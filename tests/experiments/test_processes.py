"""Experiment jobs in worker processes: results in the jobs' order, and no worker left running once its driver is
killed."""

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from experiments.processes import map_in_processes

ROOT = Path(__file__).resolve().parents[2]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as stat:  # a zombie is gone for our purpose
        return stat.read().split()[2] != "Z"


@pytest.mark.slow
def test_results_come_in_the_jobs_order():
    assert list(map_in_processes(abs, [-3, 1, -2], parallel=2)) == [3, 1, 2]


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_worker_ends_when_its_driver_is_killed(tmp_path):
    pid_file = tmp_path / "worker.pid"
    driver = textwrap.dedent(
        f"""
        import time
        from experiments.processes import map_in_processes
        from tests.experiments.test_processes import write_pid_and_sleep
        list(map_in_processes(write_pid_and_sleep, [{str(pid_file)!r}], parallel=1))
        """
    )
    process = subprocess.Popen([sys.executable, "-c", driver], cwd=ROOT)
    deadline = time.monotonic() + 60
    while not pid_file.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    worker = int(pid_file.read_text())
    process.kill()  # SIGKILL: the driver gets no chance to stop its pool
    process.wait()
    deadline = time.monotonic() + 10
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(worker)


def write_pid_and_sleep(pid_file: str) -> None:
    Path(pid_file).write_text(str(os.getpid()))
    time.sleep(120)
