"""Checkpoints that are never left half written: each is written to a temporary directory, renamed into place, and
only then named the latest (an atomic rename of a pointer file)."""

from __future__ import annotations

import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["Checkpointer", "restore_rng_state", "rng_state"]

LATEST = "latest"


def rng_state() -> dict[str, Any]:
    """The process's random states: torch (and CUDA), numpy and Python."""
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class Checkpointer:
    """Checkpoints of a run under ``run_dir/checkpoints``: ``<frames>/state.pt`` (modules, optimizers, dual
    variables, RNG states, counters) and ``<frames>/replay_buffer`` (TorchRL's ``dumps``), the newest ``keep``
    of them kept, and a ``latest`` file naming the newest complete one."""

    def __init__(self, run_dir: str | os.PathLike, keep: int = 2) -> None:
        if keep < 1:
            raise ValueError(f"keep must be >= 1; got {keep}.")
        self.directory = Path(run_dir) / "checkpoints"
        self.keep = keep

    def save(self, state: dict[str, Any], frames: int, replay_buffer=None) -> Path:
        self.directory.mkdir(parents=True, exist_ok=True)
        name = f"{frames:012d}"
        final, temporary = self.directory / name, self.directory / f"{name}.tmp"
        shutil.rmtree(temporary, ignore_errors=True)
        temporary.mkdir()
        torch.save(state, temporary / "state.pt")
        if replay_buffer is not None:
            replay_buffer.dumps(temporary / "replay_buffer")
        shutil.rmtree(final, ignore_errors=True)
        os.replace(temporary, final)
        pointer = self.directory / f"{LATEST}.tmp"
        pointer.write_text(name)
        os.replace(pointer, self.directory / LATEST)
        for old in sorted(p for p in self.directory.iterdir() if p.is_dir() and not p.name.endswith(".tmp"))[
            : -self.keep
        ]:
            shutil.rmtree(old, ignore_errors=True)
        return final

    def latest(self) -> Path | None:
        pointer = self.directory / LATEST
        if not pointer.is_file():
            return None
        path = self.directory / pointer.read_text().strip()
        return path if (path / "state.pt").is_file() else None

    def load(self, replay_buffer=None) -> dict[str, Any]:
        """The state of the latest checkpoint (and its replay buffer loaded into ``replay_buffer``)."""
        path = self.latest()
        if path is None:
            raise FileNotFoundError(f"no complete checkpoint under {self.directory}.")
        state = torch.load(path / "state.pt", weights_only=False)
        if replay_buffer is not None and (path / "replay_buffer").exists():
            replay_buffer.loads(path / "replay_buffer")
        return state
