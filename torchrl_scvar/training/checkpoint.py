"""Checkpoints that are never left half written and never run code when loaded.

Each checkpoint is written to a temporary directory, flushed to disk (``fsync`` of its files and of the directory),
renamed into place, and only then named the latest (an atomic rename of a pointer file). Loading uses
``torch.load(weights_only=True)``: a checkpoint holds tensors and plain Python values only (the random states are
stored as tensors and lists), so a file whose pickle would import or call anything is refused. A latest checkpoint
that is missing or unreadable (a truncated file) gives way to the previous intact one, with a warning.
"""

from __future__ import annotations

import os
import pickle
import random
import shutil
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

__all__ = ["CheckpointError", "Checkpointer", "replay_state", "restore_replay_state", "restore_rng_state", "rng_state"]

LATEST = "latest"
STATE_FILE = "state.pt"
REPLAY_FILE = "replay.pt"


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded; the message names the file and why."""


def rng_state() -> dict[str, Any]:
    """The process's random states (torch, CUDA, numpy, Python) as tensors and plain values."""
    kind, keys, position, has_gauss, cached_gaussian = np.random.get_state()
    version, python_state, gauss_next = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "position": int(position),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached_gaussian),
        },
        "python": {"version": version, "state": list(python_state), "gauss_next": gauss_next},
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    numpy_state = state["numpy"]
    np.random.set_state(
        (
            numpy_state["kind"],
            numpy_state["keys"].numpy().astype(np.uint32),
            numpy_state["position"],
            numpy_state["has_gauss"],
            numpy_state["cached_gaussian"],
        )
    )
    python_state = state["python"]
    random.setstate((python_state["version"], tuple(python_state["state"]), python_state["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def replay_state(replay_buffer) -> dict[str, Any]:
    """The filled part of a replay buffer's storage (not its preallocated capacity) and its writer's position."""
    size = len(replay_buffer)
    data = replay_buffer.storage.get(torch.arange(size)) if size else None
    return {
        "size": size,
        "data": None if data is None else data.to_dict(),
        "writer": replay_buffer._writer.state_dict(),
    }


def restore_replay_state(replay_buffer, state: dict[str, Any]) -> None:
    """Refill an empty replay buffer from :func:`replay_state`: the same entries at the same storage indices, the
    writer at the same position."""
    if len(replay_buffer):
        raise ValueError(f"the replay buffer must be empty to be restored; it holds {len(replay_buffer)} entries.")
    if state["size"]:
        replay_buffer.extend(TensorDict.from_dict(state["data"], batch_size=[state["size"]]))
    replay_buffer._writer.load_state_dict(state["writer"])


def _save_durably(obj, path: Path) -> None:
    with open(path, "wb") as file:
        torch.save(obj, file)
        file.flush()
        os.fsync(file.fileno())


def _fsync_directory(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


class Checkpointer:
    """Checkpoints of a run under ``run_dir/checkpoints``: ``<frames>/state.pt`` (modules, optimizers, dual
    variables, RNG states, counters) and ``<frames>/replay.pt`` (the filled part of the replay buffer), the newest
    ``keep`` of them kept, and a ``latest`` file naming the newest complete one."""

    def __init__(self, run_dir: str | os.PathLike, keep: int = 2) -> None:
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
            raise ValueError(f"keep must be an integer >= 1; got {keep!r}.")
        self.directory = Path(run_dir) / "checkpoints"
        self.keep = keep

    def save(self, state: dict[str, Any], frames: int, replay_buffer=None) -> Path:
        self.directory.mkdir(parents=True, exist_ok=True)
        name = f"{frames:012d}"
        final, temporary = self.directory / name, self.directory / f"{name}.tmp"
        shutil.rmtree(temporary, ignore_errors=True)
        temporary.mkdir()
        _save_durably(state, temporary / STATE_FILE)
        if replay_buffer is not None:
            _save_durably(replay_state(replay_buffer), temporary / REPLAY_FILE)
        _fsync_directory(temporary)
        if final.exists():
            # Saved again at the same frame count: the old copy goes only once the new one is in place.
            previous = self.directory / f"{name}.old"
            shutil.rmtree(previous, ignore_errors=True)
            os.replace(final, previous)
            os.replace(temporary, final)
            shutil.rmtree(previous, ignore_errors=True)
        else:
            os.replace(temporary, final)
        pointer = self.directory / f"{LATEST}.tmp"
        pointer.write_text(name)
        os.replace(pointer, self.directory / LATEST)
        _fsync_directory(self.directory)
        for old in self._complete()[: -self.keep]:
            shutil.rmtree(old, ignore_errors=True)
        return final

    def _complete(self) -> list[Path]:
        """The complete checkpoint directories, oldest first."""
        if not self.directory.is_dir():
            return []
        return sorted(p for p in self.directory.iterdir() if p.name.isdigit() and (p / STATE_FILE).is_file())

    def latest(self) -> Path | None:
        """The checkpoint ``latest`` names or, if that one is missing, the newest complete one (None if none)."""
        pointer = self.directory / LATEST
        if pointer.is_file():
            path = self.directory / pointer.read_text().strip()
            if (path / STATE_FILE).is_file():
                return path
        complete = self._complete()
        if complete and pointer.is_file():
            warnings.warn(
                f"{pointer} names a missing checkpoint; using the newest intact one, {complete[-1]}.", stacklevel=2
            )
        return complete[-1] if complete else None

    def load(self, replay_buffer=None) -> dict[str, Any]:
        """The state of the latest readable checkpoint (and its replay buffer loaded into ``replay_buffer``); an
        unreadable one (truncated, corrupted) gives way to the previous one, with a warning."""
        newest = self.latest()
        if newest is None:
            raise CheckpointError(f"no complete checkpoint under {self.directory}.")
        candidates = [path for path in reversed(self._complete()) if path.name <= newest.name]
        for path in candidates:
            try:
                state = _load(path / STATE_FILE)
                replay = _load(path / REPLAY_FILE) if replay_buffer is not None else None
            except _Unreadable as error:
                warnings.warn(f"{error}; falling back to the previous checkpoint.", stacklevel=2)
                continue
            if replay is not None:
                restore_replay_state(replay_buffer, replay)
            return state
        raise CheckpointError(f"no readable checkpoint under {self.directory} (tried {[p.name for p in candidates]}).")


class _Unreadable(Exception):
    pass


def _load(path: Path):
    try:
        return torch.load(path, weights_only=True)
    except pickle.UnpicklingError as error:
        raise CheckpointError(
            f"{path} holds more than tensors and plain values and is refused (loading it could run code): {error}"
        ) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError) as error:
        raise _Unreadable(f"{path} cannot be read ({type(error).__name__}: {str(error).splitlines()[0]})") from None
