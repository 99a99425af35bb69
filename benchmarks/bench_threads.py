"""One GMM-SSAC update (Hopper-sized batch 256, 256x256) with 1 and with 2 intra-op threads, interleaved: wall and
process CPU time. Run it on an idle machine and beside other work (e.g. ``yes > /dev/null &`` once per core) to see
which ``threads`` setting fits.

    python -m benchmarks.bench_threads [--rounds 10]
"""

from __future__ import annotations

import statistics
import time

import torch

from benchmarks._timing import make_sac_update
from torchrl_scvar.utils import command_line, configure_cpu_allocator


def main() -> None:
    parser = command_line(__doc__)
    parser.add_argument("--rounds", type=int, default=10, help="interleaved rounds")
    parser.add_argument("--updates", type=int, default=10, help="updates per round and thread count")
    args = parser.parse_args()
    configure_cpu_allocator()
    update = make_sac_update("gmm_ssac", torch.device("cpu"))
    for _ in range(10):
        update()
    times = {1: [], 2: []}
    for _ in range(args.rounds):
        for threads in times:
            torch.set_num_threads(threads)
            wall, cpu = time.perf_counter(), time.process_time()
            for _ in range(args.updates):
                update()
            times[threads].append(
                ((time.perf_counter() - wall) / args.updates * 1e3, (time.process_time() - cpu) / args.updates * 1e3)
            )
    for threads, values in times.items():
        wall, cpu = (statistics.median(value[i] for value in values) for i in (0, 1))
        print(
            f"{threads} thread(s): {wall:6.1f} ms wall, {cpu:6.1f} ms CPU per update (median of {args.rounds} rounds)"
        )


if __name__ == "__main__":
    main()
