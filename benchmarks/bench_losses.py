"""Per-update time of GMM-SSAC (K = 2, 4, 8) against SAC-Lag and SAC on one batch (256) and 256x256 networks,
measured in one run. Goals: on 2 CPU cores at most 1.25x SAC-Lag at K = 4 and 1.45x at K = 8; on a GPU at most
1.10x at K = 4. Paper anchor (RTX 3090, whole training): 1.20x and 1.39x.

    python benchmarks/bench_losses.py [--device cuda] [--default-allocator]
"""

from __future__ import annotations

import argparse

import torch

from benchmarks._timing import describe_machine, make_sac_update, paired_ratios
from torchrl_scvar.utils import configure_cpu_allocator

CASES = [
    ("sac", {}),
    ("sac_lag", {}),
    ("wcsac", {}),
    ("cal", {}),
    *[("gmm_ssac", {"num_components": k}) for k in (2, 4, 8)],
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--rounds", type=int, default=40)
    parser.add_argument("--default-allocator", action="store_true", help="leave glibc's malloc thresholds alone")
    args = parser.parse_args()
    device = torch.device(args.device)
    tuned = not args.default_allocator and configure_cpu_allocator()
    print(f"# {describe_machine(device)}; glibc allocator tuned: {tuned}")
    updates = {
        f"{name}{' K=' + str(kw['num_components']) if kw else ''}": make_sac_update(name, device, args.batch, **kw)
        for name, kw in CASES
    }
    paired_ratios(updates, "sac_lag", device, args.rounds)


if __name__ == "__main__":
    main()
