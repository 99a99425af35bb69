"""Per-update cost of GMM-SSAC (K = 2, 4, 8) against SAC-Lag and SAC on one batch (256) and 256x256 networks,
Hopper-sized (11-dim observations, 3-dim actions), in interleaved rounds within one run: process CPU time with one
intra-op thread (the default; the steadiest on a shared machine) and wall time. Targets (issue 11): gmm_ssac at
most 1.15x sac_lag at K = 4 and 1.3x at K = 8; sac_lag / sac within 5% of its multiply-add ratio, printed beside it
(the extra cost-critic passes over SAC's own; the paper: 1.20x at K = 4 on an RTX 3090, whole training).

    python -m benchmarks.bench_losses [--threads 1] [--rounds 40] [--device cuda] [--default-allocator]
"""

from __future__ import annotations

import torch

from benchmarks._timing import describe_machine, make_sac_update, paired_ratios
from torchrl_scvar.utils import command_line, configure_cpu_allocator

CASES = [
    ("sac", {}),
    ("sac_lag", {}),
    ("wcsac", {}),
    ("cal", {}),
    *[("gmm_ssac", {"num_components": k}) for k in (2, 4, 8)],
    ("gmm_ssac", {"compiled_em": False}),
    ("gmm_ssac", {"num_components": 8, "compiled_em": False}),
    ("gmm_ssac", {"dual": "statewise"}),
    ("gmm_ssac_plus", {}),
    ("gmm_ssac_measured", {}),  # its actor steps along the CVaR bound at d: a closed form, no quantile solve
]


LABELS = {"num_components": "K", "compiled_em": "compiled EM"}


def linear_macs(module: torch.nn.Module) -> int:
    """Multiply-adds of one forward pass of the module's linear layers, per sample."""
    return sum(
        layer.in_features * layer.out_features for layer in module.modules() if isinstance(layer, torch.nn.Linear)
    )


def multiply_add_ratio(observation_dim: int = 11, action_dim: int = 3, hidden=(256, 256)) -> float:
    """sac_lag / sac in multiply-adds per sample. SAC: a' ~ pi(s') and two target Q's (forward), two Q's forward
    and backward (3x), the actor forward and backward (3x) through two Q's forward and backward to the action (2x):
    4 A + 12 Q. SAC-Lag adds its cost critic C at (s, a) forward and backward (3x), at (s', a') forward (1x, a'
    reused from SAC's target) and at (s, pi(s)) forward and backward to the action (2x): 6 C."""
    from torchrl.data import Bounded

    from torchrl_scvar.modules import make_actor, make_cost_critic, make_qvalue

    spec = Bounded(-torch.ones(action_dim), torch.ones(action_dim), (action_dim,))
    actor = linear_macs(make_actor(observation_dim, spec, hidden))
    qvalue = linear_macs(make_qvalue(observation_dim, action_dim, hidden))
    cost = linear_macs(make_cost_critic("scalar", observation_dim + action_dim, hidden))
    sac = 4 * actor + 12 * qvalue
    return (sac + 6 * cost) / sac


def main() -> None:
    parser = command_line(__doc__)
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--batch", type=int, default=256, help="batch size")
    parser.add_argument("--rounds", type=int, default=40, help="interleaved rounds")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (CPU)")
    parser.add_argument("--default-allocator", action="store_true", help="leave glibc's malloc thresholds alone")
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.set_num_threads(args.threads)
    tuned = not args.default_allocator and configure_cpu_allocator()
    print(f"# {describe_machine(device)}; glibc allocator tuned: {tuned}")
    updates = {
        name + "".join(f" {LABELS.get(key, key)}={value}" for key, value in kw.items()): make_sac_update(
            name, device, args.batch, **kw
        )
        for name, kw in CASES
    }
    paired_ratios(updates, "sac_lag", device, args.rounds)
    print(f"sac_lag / sac in multiply-adds per sample: {multiply_add_ratio():.3f}")


if __name__ == "__main__":
    main()
