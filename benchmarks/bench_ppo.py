"""Per-update time of GMM-SPPO and the SRCPO repository's baselines (CPPO, CVaR-CPO, SDAC, SDPO, SRCPO) against
PPO-Lag (and PPO) on one minibatch and 256x256 networks, measured in one run.
Goal on 2 CPU cores: GMM-SPPO at most 1.25x PPO-Lag at K = 4. An update is one minibatch step: the loss, backward,
an Adam step and the cost critic's soft target update. Also measured: ``compute_advantages`` on the whole collected
batch (GAE, cost GAE and the cost critic's targets, once per batch), and the per-batch total with the recipe's
epochs and minibatches. SDAC's and SRCPO's minibatch updates regress their critics only; their policy's trust-region
step (and SRCPO's step on beta) runs once per batch and is counted with ``compute_advantages``.

    python -m benchmarks.bench_ppo [--minibatch 64] [--batch 2048] [--epochs 10] [--device cuda]
"""

from __future__ import annotations

import torch
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate

from benchmarks._timing import describe_machine, paired_ratios, random_transitions
from torchrl_scvar.modules import make_actor, make_qvalue, make_value
from torchrl_scvar.objectives import PPO_ALGORITHMS, ConstraintOptions, make_safe_ppo_loss, task_constraint
from torchrl_scvar.objectives.srcpo import CVAR_NUM_BETAS
from torchrl_scvar.utils import command_line, configure_cpu_allocator

OBSERVATION_DIM, ACTION_DIM = 11, 3


def make_ppo_case(
    algorithm: str, device: torch.device, batch_size: int, minibatch: int, compiled_em: bool = True, **kwargs
):
    """``(update, advantages)`` closures: one minibatch update, and ``compute_advantages`` on the whole batch (one
    trajectory of ``batch_size`` random steps); a GMM critic's EM step compiled with ``compiled_em``, through the
    recipes' ``compile`` section as they run it."""
    from torchrl_scvar.training.factories import compile_update

    task = task_constraint("HopperVelocity")
    spec = Bounded(-torch.ones(ACTION_DIM), torch.ones(ACTION_DIM), (ACTION_DIM,))
    preset = PPO_ALGORITHMS[algorithm]
    # SRCPO's networks read its CVaR's dual variable beside the observation.
    num_betas = CVAR_NUM_BETAS if preset.policy_step == "spectral_trust_region" else 0
    network_input = {"observation_key": "beta_observation"} if num_betas else {}
    actor = make_actor(OBSERVATION_DIM + num_betas, spec, return_log_prob=True, **network_input)
    loss = make_safe_ppo_loss(
        algorithm,
        actor,
        make_qvalue(OBSERVATION_DIM + num_betas, ACTION_DIM, **network_input)
        if preset.trust_region
        else make_value(OBSERVATION_DIM),
        observation_dim=OBSERVATION_DIM,
        threshold=task.threshold,
        options=ConstraintOptions(compiled_em=compiled_em, loc_range=task.loc_range, **kwargs),
    ).to(device)
    optimizer = torch.optim.Adam(loss.parameters(), lr=3e-4)
    updater = SoftUpdate(loss, tau=0.05) if loss.constraint is not None else None
    generator = torch.Generator().manual_seed(0)
    batch = random_transitions(batch_size, OBSERVATION_DIM, ACTION_DIM, device, generator)
    batch.set("action_log_prob", -torch.rand(batch_size, generator=generator).to(device))
    batch.set("is_init", torch.zeros(batch_size, 1, dtype=torch.bool, device=device))
    # CPPO's and CVaR-CPO's running discounted episode cost and step count: one episode over the batch.
    spent = torch.cat([torch.zeros(1, 1, device=device), batch.get(("next", "cost")).cumsum(0)])
    steps = torch.arange(batch_size + 1, device=device, dtype=torch.float32).unsqueeze(-1)
    batch.update({"discounted_episode_cost": spent[:-1], "episode_steps": steps[:-1]})
    batch.set(("next", "discounted_episode_cost"), spent[1:])
    batch.set(("next", "episode_steps"), steps[1:])
    if num_betas:
        beta = torch.full((batch_size, num_betas), 0.5, device=device)
        batch.update({"risk_beta": beta, "beta_observation": torch.cat([batch.get("observation"), beta], -1)})

    def advantages() -> None:
        loss.compute_advantages(batch)
        if preset.trust_region:  # SDAC's and SRCPO's policy step, once per batch after the epochs
            loss.after_epochs(batch)

    advantages()
    sample = batch[:minibatch]

    def update() -> None:
        out = loss(sample)
        optimizer.zero_grad(set_to_none=True)
        sum(value for key, value in out.items() if key.startswith("loss_")).backward()
        optimizer.step()
        if updater is not None:
            updater.step()

    eager = {"compile": False, "mode": None, "cudagraphs": False}
    return compile_update({"compile": eager}, update), advantages


def main() -> None:
    parser = command_line(__doc__)
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--minibatch", type=int, default=64, help="minibatch size")
    parser.add_argument("--batch", type=int, default=2048, help="collected batch size")
    parser.add_argument("--epochs", type=int, default=10, help="epochs per batch")
    parser.add_argument("--rounds", type=int, default=40, help="interleaved rounds")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (CPU)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(
        f"# {describe_machine(device)}; glibc allocator tuned: {configure_cpu_allocator()}; minibatch "
        f"{args.minibatch}, batch {args.batch}, {args.epochs} epochs"
    )
    cases = {
        "ppo": {},
        "ppo_lag": {},
        "gmm_sppo K=4": {"num_components": 4},
        "gmm_sppo K=8": {"num_components": 8},
        "gmm_sppo K=4, compiled EM=False": {"num_components": 4, "compiled_em": False},
        "cppo": {},
        "cvar_cpo": {},
        "sdac": {},
        "sdpo": {},
        "srcpo": {},
    }
    closures = {
        name: make_ppo_case(name.split()[0], device, args.batch, args.minibatch, **kw) for name, kw in cases.items()
    }
    print("one minibatch update:")
    updates = paired_ratios({name: update for name, (update, _) in closures.items()}, "ppo_lag", device, args.rounds)
    print("compute_advantages on the whole batch:")
    advantages = paired_ratios(
        {name: advantage for name, (_, advantage) in closures.items()},
        "ppo_lag",
        device,
        max(args.rounds // 4, 5),
        unit="batch",
    )
    updates_per_batch = args.epochs * -(-args.batch // args.minibatch)
    print(f"per batch ({updates_per_batch} updates and one compute_advantages):")
    totals = {name: updates_per_batch * updates[name] + advantages[name] for name in cases}
    for name, total in totals.items():
        print(f"{name:14s} {total / 1e3:7.2f} s/batch      {total / totals['ppo_lag']:5.2f}x ppo_lag")


if __name__ == "__main__":
    main()
