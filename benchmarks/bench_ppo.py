"""Per-update time of GMM-SPPO against PPO-Lag (and PPO) on one minibatch and 256x256 networks, measured in one run.
Goal on 2 CPU cores: GMM-SPPO at most 1.25x PPO-Lag at K = 4. An update is one minibatch step: the loss, backward,
an Adam step and the cost critic's soft target update.

    python -m benchmarks.bench_ppo [--minibatch 64] [--device cuda]
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate

from benchmarks._timing import describe_machine, paired_ratios
from torchrl_scvar.modules import make_actor, make_value
from torchrl_scvar.objectives import make_safe_ppo_loss
from torchrl_scvar.utils import configure_cpu_allocator

OBSERVATION_DIM, ACTION_DIM = 11, 3


def make_ppo_update(algorithm: str, device: torch.device, minibatch: int, **kwargs):
    spec = Bounded(-torch.ones(ACTION_DIM), torch.ones(ACTION_DIM), (ACTION_DIM,))
    actor = make_actor(OBSERVATION_DIM, spec, return_log_prob=True)
    loss = make_safe_ppo_loss(
        algorithm, actor, make_value(OBSERVATION_DIM), observation_dim=OBSERVATION_DIM, threshold=2.5, **kwargs
    ).to(device)
    optimizer = torch.optim.Adam(loss.parameters(), lr=3e-4)
    updater = SoftUpdate(loss, tau=0.05) if loss.constraint is not None else None
    generator = torch.Generator().manual_seed(0)
    batch = TensorDict(
        {
            "observation": torch.randn(minibatch, OBSERVATION_DIM, generator=generator),
            "action": torch.rand(minibatch, ACTION_DIM, generator=generator) * 2 - 1,
            "action_log_prob": -torch.rand(minibatch, generator=generator),
            "advantage": torch.randn(minibatch, 1, generator=generator),
            "cost_advantage": torch.randn(minibatch, 1, generator=generator),
            "value_target": torch.randn(minibatch, 1, generator=generator),
            "is_init": torch.zeros(minibatch, 1, dtype=torch.bool),
            "next": {
                "observation": torch.randn(minibatch, OBSERVATION_DIM, generator=generator),
                "reward": torch.randn(minibatch, 1, generator=generator),
                "cost": (torch.rand(minibatch, 1, generator=generator) < 0.3).float(),
                "done": torch.zeros(minibatch, 1, dtype=torch.bool),
                "terminated": torch.zeros(minibatch, 1, dtype=torch.bool),
            },
        },
        [minibatch],
        device=device,
    )

    def update() -> None:
        out = loss(batch)
        optimizer.zero_grad(set_to_none=True)
        sum(value for key, value in out.items() if key.startswith("loss_")).backward()
        optimizer.step()
        if updater is not None:
            updater.step()

    return update


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--minibatch", type=int, default=64)
    parser.add_argument("--rounds", type=int, default=40)
    args = parser.parse_args()
    device = torch.device(args.device)
    print(
        f"# {describe_machine(device)}; glibc allocator tuned: {configure_cpu_allocator()}; minibatch {args.minibatch}"
    )
    cases = {"ppo": {}, "ppo_lag": {}, "gmm_sppo K=4": {"num_components": 4}, "gmm_sppo K=8": {"num_components": 8}}
    updates = {name: make_ppo_update(name.split()[0], device, args.minibatch, **kw) for name, kw in cases.items()}
    paired_ratios(updates, "ppo_lag", device, args.rounds)


if __name__ == "__main__":
    main()
