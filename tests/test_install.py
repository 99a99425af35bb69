"""The pinned stack loads: a torch that torchrl's compiled extension was built against."""

import importlib.util

import torch
from torchrl.data import LazyTensorStorage, PrioritizedReplayBuffer


def test_torchrl_extension_is_importable():
    assert importlib.util.find_spec("torchrl._torchrl") is not None
    import torchrl._torchrl  # noqa: F401  (raises if built against another torch)


def test_prioritized_replay_samples_by_priority():
    buffer = PrioritizedReplayBuffer(alpha=1.0, beta=1.0, storage=LazyTensorStorage(100))
    indices = buffer.extend(torch.arange(100.0))
    priorities = torch.full((100,), 1e-3)
    priorities[7] = 1e3
    buffer.update_priority(indices, priorities)
    sample = buffer.sample(256)
    assert (sample == 7).float().mean() > 0.9
