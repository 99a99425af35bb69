"""Cost of the Bellman-EM target (batch 256, M = 500, K = 4, sampling included; its EM step eager and compiled) next
to one plain SAC update of the same batch. Goal on the 2-core CPU: at most 3 ms.

    python -m benchmarks.bench_bellman_em [--device cuda] [--default-allocator]
"""

from __future__ import annotations

import torch

from benchmarks._timing import describe_machine, make_sac_update, median_ms
from torchrl_scvar import bellman_em_target, set_validate_args
from torchrl_scvar.utils import command_line, configure_cpu_allocator


def main() -> None:
    parser = command_line(__doc__)
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--batch", type=int, default=256, help="state-action pairs per target")
    parser.add_argument("--samples", type=int, default=500, help="M, samples per mixture")
    parser.add_argument("--components", type=int, default=4, help="K")
    parser.add_argument("--default-allocator", action="store_true", help="leave glibc's malloc thresholds alone")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (CPU)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    tuned = not args.default_allocator and configure_cpu_allocator()
    generator = torch.Generator().manual_seed(0)
    shape = (args.batch, args.components)

    def mixture():
        return (
            (torch.randn(shape, generator=generator) * 3).to(device),
            (torch.rand(shape, generator=generator) + 0.1).to(device),
            torch.softmax(torch.randn(shape, generator=generator), -1).to(device),
        )

    current, target = mixture(), mixture()
    cost = torch.rand(args.batch, 1, generator=generator).to(device)
    terminated = (torch.rand(args.batch, 1, generator=generator) < 0.05).to(device)
    print(f"# {describe_machine(device)}; glibc allocator tuned: {tuned}")
    for validate in (True, False):
        set_validate_args(validate)
        for method, compiled in (("allocate", False), ("allocate", True), ("stratified", False)):
            wall, cpu = median_ms(
                lambda method=method, compiled=compiled: bellman_em_target(
                    *current,
                    *target,
                    cost,
                    terminated,
                    gamma=0.99,
                    blend=0.6,
                    num_samples=args.samples,
                    method=method,
                    compiled_em=compiled,
                ),
                device,
            )
            print(
                f"bellman_em_target  B={args.batch} M={args.samples} K={args.components} {method:10s} "
                f"compiled EM={compiled!s:5s} validate={validate!s:5s}: CPU {cpu:6.2f} ms, wall {wall:6.2f} ms"
            )
    set_validate_args(True)
    wall, cpu = median_ms(make_sac_update("sac", device, args.batch), device, repeats=100)
    print(f"one plain SAC update (256x256, batch {args.batch}): CPU {cpu:6.2f} ms, wall {wall:6.2f} ms")


if __name__ == "__main__":
    main()
