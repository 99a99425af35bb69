"""Timing helpers shared by the benchmarks: medians over repeated runs, synchronised on CUDA."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch


def median_ms(
    function: Callable[[], object], device: torch.device, repeats: int = 200, warmup: int = 20
) -> tuple[float, float]:
    """Median wall time and median process CPU time of ``function()`` in milliseconds (on CUDA both are wall times
    after a synchronisation)."""

    def synchronize() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    for _ in range(warmup):
        function()
    synchronize()
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        function()
        synchronize()
        wall.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.process_time() - start_cpu) * 1e3)
    return statistics.median(wall), statistics.median(wall if device.type == "cuda" else cpu)


def paired_ratios(
    updates: dict, reference: str, device: torch.device, rounds: int, unit: str = "update"
) -> dict[str, float]:
    """Print each case's median time and its median ratio to ``reference``, in process CPU time and in wall time,
    from rounds of a few calls of every case in turn: the machine's slow spells hit all cases of a round alike, so
    per-round ratios are steadier than times. Returns the median CPU times in ms (wall times on CUDA)."""
    times = {name: {"cpu": [], "wall": []} for name in updates}
    ratios = {name: {"cpu": [], "wall": []} for name in updates}
    for _ in range(rounds):
        round_times = {name: median_ms(update, device, repeats=5, warmup=1) for name, update in updates.items()}
        for name, (wall, cpu) in round_times.items():
            for clock, value, index in (("wall", wall, 0), ("cpu", cpu, 1)):
                times[name][clock].append(value)
                ratios[name][clock].append(value / round_times[reference][index])
    print(f"median of {rounds} paired rounds; ratios to {reference}")
    for name in updates:
        cpu, wall = (statistics.median(times[name][clock]) for clock in ("cpu", "wall"))
        cpu_ratio, wall_ratio = (statistics.median(ratios[name][clock]) for clock in ("cpu", "wall"))
        print(f"{name:14s} CPU {cpu:7.2f} ms/{unit} {cpu_ratio:5.2f}x   wall {wall:7.2f} ms/{unit} {wall_ratio:5.2f}x")
    return {name: statistics.median(values["cpu"]) for name, values in times.items()}


def describe_machine(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)}, torch {torch.__version__}"
    return f"CPU with {torch.get_num_threads()} threads, torch {torch.__version__}"


def random_transitions(
    batch_size: int,
    observation_dim: int,
    action_dim: int,
    device: torch.device,
    generator: torch.Generator | None = None,
):
    """A fixed batch of random transitions ``[batch_size]`` with a cost (30% of steps cost 1), none terminal."""
    from tensordict import TensorDict

    generator = generator if generator is not None else torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "observation": torch.randn(batch_size, observation_dim, generator=generator),
            "action": torch.rand(batch_size, action_dim, generator=generator) * 2 - 1,
            "next": {
                "observation": torch.randn(batch_size, observation_dim, generator=generator),
                "reward": torch.randn(batch_size, 1, generator=generator),
                "cost": (torch.rand(batch_size, 1, generator=generator) < 0.3).float(),
                "done": torch.zeros(batch_size, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch_size, 1, dtype=torch.bool),
            },
        },
        [batch_size],
        device=device,
    )


def make_bench_loss(
    algorithm: str,
    device: torch.device,
    observation_dim: int = 11,
    action_dim: int = 3,
    hidden=(256, 256),
    **loss_kwargs,
):
    """A preset's SAC-family loss, Hopper-sized by default (11-dim observations, 3-dim actions, 256x256), with
    HopperVelocity's d and cost-return range."""
    from torchrl.data import Bounded

    from torchrl_scvar.modules import make_actor, make_qvalue
    from torchrl_scvar.objectives import ALGORITHMS, ConstraintOptions, make_safe_sac_loss, task_constraint

    task = task_constraint("HopperVelocity")
    spec = Bounded(-torch.ones(action_dim), torch.ones(action_dim), (action_dim,))
    actor = make_actor(observation_dim, spec, hidden, risk_level_head=ALGORITHMS[algorithm].adaptive_risk_level)
    return make_safe_sac_loss(
        algorithm,
        actor,
        make_qvalue(observation_dim, action_dim, hidden),
        observation_dim=observation_dim,
        action_dim=action_dim,
        threshold=task.threshold,
        options=ConstraintOptions(hidden=hidden, **{"loc_range": task.loc_range, **loss_kwargs}),
        cost_limit=task.cost_limit,  # the measured multipliers' D
    ).to(device)


def make_sac_update(
    algorithm: str,
    device: torch.device,
    batch_size: int = 256,
    observation_dim: int = 11,
    action_dim: int = 3,
    hidden=(256, 256),
    compile_mode: str | None = None,
    cudagraphs: bool = False,
    compiled_em: bool = True,
    **loss_kwargs,
):
    """One full update of a preset (loss, backward, Adam step, soft target update) on a fixed random batch, as a
    closure, through the recipes' ``compile`` section (:func:`~torchrl_scvar.training.factories.compile_update`):
    compiled with ``torch.compile(mode=compile_mode)`` when given, captured in a ``CudaGraphModule`` with
    ``cudagraphs`` (CUDA), and a GMM critic's EM step compiled with ``compiled_em`` (the recipes' default)."""
    from torchrl.objectives import SoftUpdate

    from torchrl_scvar.training.factories import compile_update

    loss = make_bench_loss(
        algorithm, device, observation_dim, action_dim, hidden, compiled_em=compiled_em, **loss_kwargs
    )
    optimizer = torch.optim.Adam(loss.parameters(), lr=3e-4, capturable=cudagraphs)
    updater = SoftUpdate(loss, tau=0.005)
    batch = random_transitions(batch_size, observation_dim, action_dim, device)

    def update():
        out = loss(batch.clone(False))
        optimizer.zero_grad(set_to_none=True)
        sum(value for key, value in out.items() if key.startswith("loss_")).backward()
        optimizer.step()
        updater.step()
        return out.detach()

    options = {"compile": compile_mode is not None, "mode": compile_mode, "cudagraphs": cudagraphs}
    return compile_update({"compile": options}, update)
