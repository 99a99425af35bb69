"""A compiled update against the eager one, per preset.

Eager is the recipes' default, in which only a GMM critic's Bellman-EM target is compiled. Printed: graph breaks
inside the loss (``torch._dynamo.explain``), compile time (the first calls), and the per-update time of eager and
compiled in interleaved rounds within one run (process CPU time with one intra-op thread, and wall time; on CUDA
wall time after a synchronisation, and with ``--cudagraphs`` the compiled update captured in a ``CudaGraphModule``,
as TorchRL's sota-implementations do).
Hopper-sized batch (256, 11-dim observations, 3-dim actions, 256x256 networks) as in bench_losses.

    python -m benchmarks.bench_compile [--algorithms sac sac_lag gmm_ssac] [--mode default] [--rounds 20]
        [--device cuda] [--cudagraphs]
"""

from __future__ import annotations

import time

import torch

from benchmarks._timing import describe_machine, make_bench_loss, make_sac_update, paired_ratios, random_transitions
from torchrl_scvar.utils import command_line, configure_cpu_allocator


def graph_breaks(algorithm: str, device: torch.device) -> int:
    """Graph breaks of the loss's forward (a full SAC update's other breaks, at ``backward`` and the optimizer
    step, are where dynamo hands over to autograd and the optimizer's own compiled step)."""
    loss = make_bench_loss(algorithm, device)
    batch = random_transitions(256, 11, 3, device)
    torch._dynamo.reset()
    explanation = torch._dynamo.explain(loss)(batch.clone(False))
    for reason in explanation.break_reasons:
        print(f"  break: {str(reason.reason).splitlines()[0]}")
    return explanation.graph_break_count


def main() -> None:
    parser = command_line(__doc__)
    parser.add_argument("--algorithms", nargs="+", default=["sac", "sac_lag", "gmm_ssac"], help="presets to time")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--mode", default=None, help="torch.compile mode (default: torch's)")
    parser.add_argument("--cudagraphs", action="store_true", help="CUDA only: capture the compiled update")
    parser.add_argument("--rounds", type=int, default=20, help="interleaved rounds")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (CPU)")
    args = parser.parse_args()
    device = torch.device(args.device)
    if args.cudagraphs and device.type != "cuda":
        parser.error("--cudagraphs needs --device cuda.")
    torch.set_num_threads(args.threads)
    tuned = configure_cpu_allocator()
    print(f"# {describe_machine(device)}; glibc allocator tuned: {tuned}; compile mode {args.mode}")
    updates = {}
    for algorithm in args.algorithms:
        print(f"{algorithm}: {graph_breaks(algorithm, device)} graph breaks in the loss", flush=True)
        updates[f"{algorithm} eager"] = make_sac_update(algorithm, device)
        compiled = make_sac_update(algorithm, device, compile_mode=args.mode or "default", cudagraphs=args.cudagraphs)
        start = time.perf_counter()
        for _ in range(3):  # the first call compiles; the next ones may recompile once (optimizer state, guards)
            compiled()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        print(f"{algorithm}: compiled in {time.perf_counter() - start:.1f} s (first 3 calls, wall)", flush=True)
        updates[f"{algorithm} compiled"] = compiled
    for algorithm in args.algorithms:
        pair = {name: updates[name] for name in (f"{algorithm} eager", f"{algorithm} compiled")}
        paired_ratios(pair, f"{algorithm} eager", device, args.rounds)


if __name__ == "__main__":
    main()
