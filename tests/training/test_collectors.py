"""Every collector kind, two workers on one machine: workers act with the learner's latest weights."""

import os

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from tests.training.helpers import toy_config
from torchrl_scvar.training.factories import make_collector


def constant_policy(value):
    layer = nn.Linear(16, 1)
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.fill_(value)
    return TensorDictModule(layer, in_keys=["observation"], out_keys=["action"]), layer


@pytest.mark.parametrize(
    "kind",
    ["single", *(pytest.param(k, marks=pytest.mark.slow) for k in ("multi_sync", "multi_async", "distributed", "ray"))],
)
def test_workers_act_with_fresh_weights(kind, tmp_path):
    if kind == "ray":
        pytest.importorskip("ray")
    config = toy_config(
        tmp_path, f"collector.kind={kind}", "collector.num_workers=2", f"collector.tcp_port={10600 + os.getpid() % 500}"
    )
    policy, layer = constant_policy(0.25)
    collector = make_collector(config, policy, total_frames=64 * 6)
    seen = []
    try:
        for index, data in enumerate(collector):
            seen.append(torch.unique(data["action"]).tolist())
            if index == 1:
                with torch.no_grad():
                    layer.bias.fill_(-0.5)
                collector.update_policy_weights_()
    finally:
        collector.shutdown()
    assert seen[0] == [0.25] and len(seen) == 6
    after = seen[2:]
    if kind != "multi_async":
        # Synchronous kinds act with the new weights from the next batch on.
        assert all(values == [-0.5] for values in after), seen
    else:
        # Each of the two workers may still hand over the one batch it had begun before the update (stale or
        # half-and-half), and under load a slow worker's may come after the other's fresh ones; all others are fresh.
        assert all(set(values) <= {0.25, -0.5} for values in after), seen
        assert sum(values != [-0.5] for values in after) <= 2, seen
