"""Does the critic see the tail? Cost critics trained by TD on a fixed policy's transitions, against Monte-Carlo
ground truth at chosen (state, action) pairs.

Two tasks, each with a known fixed behaviour:

- ``RiskToy`` at the junction, with the shortcut (a = +1) and the safe action (a = -1); the behaviour draws its
  actions uniformly (only the junction's sign matters), so both pairs are in the data. Truth: {0: 0.9, 1.2375: 0.1}
  and {0.7726: 1}.
- ``RiskToySpread``, a two-state Markov chain (moving; crashed, absorbing), at the constant speed 0.1
  (a = -0.8): a crash (cost 5) with probability 0.002 per step, so the discounted cost return is 0 most of the
  time in the near term and has a rare large mode near 5 (the laws are infinite-horizon: the time limit truncates,
  it does not terminate, and the critics bootstrap through it).

Critics: the GMM critic over K in {2, 4, 8}, beta in {0.6, 1.0}, the "parameters" and "moments" regressions, and
the "allocate" and "stratified" sampling operators; the Gaussian critic (WC-SAC) and the scalar critic (SAC-Lag).
Each is trained for ``--updates`` updates of its own loss (``loss_cost_critic`` of :class:`SafeSACLoss`, the same
code as in training) on 20k transitions, one seed. The truth: 10,000 Monte-Carlo rollouts from each pair.
Metrics per pair: W1 between the critic's law and the rollouts' (a scalar critic is a point mass), the error of
CVaR_0.1 (the critic's exact mixture CVaR against the rollouts' empirical one) and of the tail probability
P(G > d).

    python -m experiments.critic_study [--updates 3000] [--envs RiskToy RiskToySpread] [--docs]

Writes results/critic_study/<env>.csv, docs/critic_study.md and docs/images/critic_study_<env>.png with ``--docs``
(else under runs/critic_study/).
"""

from __future__ import annotations

import csv
import itertools
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp
from torchrl.objectives import SoftUpdate

from torchrl_scvar.envs import RiskToyEnv, make_env
from torchrl_scvar.envs.make import env_info
from torchrl_scvar.envs.spread_toy import SpreadRiskToyEnv
from torchrl_scvar.mixture import mixture_cdf, wasserstein1_to_samples
from torchrl_scvar.modules import make_actor, make_qvalue
from torchrl_scvar.objectives import ConstraintOptions, discounted_threshold, make_safe_sac_loss
from torchrl_scvar.risk import mixture_cvar
from torchrl_scvar.training.plot import pyplot, save_figure
from torchrl_scvar.utils import command_line

ROOT = Path(__file__).resolve().parents[1]
GAMMA, ALPHA, HIDDEN = 0.99, 0.1, (64, 64)
TAU = 0.1  # the targets follow fast: an infinite-horizon law needs hundreds of bootstrap generations
SPREAD_ACTION = -0.8  # speed 0.1


@dataclass(frozen=True)
class Task:
    env: str
    pairs: tuple[tuple[str, float], ...]  # (name, action) at the start state
    behaviour: float | None  # a constant action, or None for uniform actions


TASKS = {
    "RiskToy": Task("RiskToy", (("shortcut", 1.0), ("safe", -1.0)), None),
    "RiskToySpread": Task("RiskToySpread", (("speed 0.1", SPREAD_ACTION),), SPREAD_ACTION),
}


def critic_grid():
    """(label, preset, options): the GMM grid, then the Gaussian and scalar critics."""
    for k, blend, regression, sampling in itertools.product(
        (2, 4, 8), (0.6, 1.0), ("parameters", "moments"), ("allocate", "stratified")
    ):
        label = f"GMM K={k} beta={blend} {regression} {sampling}"
        yield label, "gmm_ssac", {"num_components": k, "blend": blend, "regression": regression, "sampling": sampling}
    yield "Gaussian (WC-SAC)", "wcsac", {}
    yield "scalar (SAC-Lag)", "sac_lag", {}


def _raw_env(name: str, num_envs: int, seed: int):
    return RiskToyEnv(num_envs, seed=seed) if name == "RiskToy" else SpreadRiskToyEnv(num_envs, seed=seed)


def _behaviour_action(task: Task, shape, generator) -> torch.Tensor:
    if task.behaviour is None:
        return torch.rand(*shape, 1, generator=generator) * 2 - 1
    return torch.full((*shape, 1), task.behaviour)


@torch.no_grad()
def monte_carlo_returns(task: Task, action: float, rollouts: int = 10_000, seed: int = 0) -> torch.Tensor:
    """Discounted cost returns ``[rollouts]`` from the start state with the first action ``action`` and the
    behaviour's after it, run until every copy has terminated or ``gamma^t`` < 1e-7 (the infinite-horizon law)."""
    env, generator = _raw_env(task.env, rollouts, seed), torch.Generator().manual_seed(seed)
    td = env.reset()
    returns, alive, discount = torch.zeros(rollouts), torch.ones(rollouts, dtype=torch.bool), 1.0
    first = torch.full((rollouts, 1), action)
    while alive.any() and discount > 1e-7:
        td.set("action", first if discount == 1.0 else _behaviour_action(task, (rollouts,), generator))
        td = env.step(td)
        returns += discount * td.get(("next", "cost")).squeeze(-1) * alive
        alive &= ~td.get(("next", "terminated")).squeeze(-1)
        discount *= GAMMA
        td = step_mdp(td)
    return returns


@torch.no_grad()
def transitions(task: Task, frames: int = 20_000, num_envs: int = 64, seed: int = 1) -> TensorDict:
    """The behaviour's transitions ``[frames]`` through the env of training (time limit included)."""
    env, generator = make_env(task.env, seed=seed, num_envs=num_envs), torch.Generator().manual_seed(seed)

    def behaviour(td):
        return td.set("action", _behaviour_action(task, td.batch_size, generator))

    data = env.rollout(frames // num_envs, behaviour, break_when_any_done=False).reshape(-1)
    env.close()
    return data


def train_critic(task: Task, preset: str, options: dict, data: TensorDict, updates: int, seed: int = 0):
    """A cost critic trained by its own loss on ``data``, the next action drawn from the behaviour; the trained
    loss."""
    torch.manual_seed(seed)
    observation_dim, action_dim = data["observation"].shape[-1], 1
    info = env_info(task.env)
    spec = make_env(task.env).action_spec
    loss = make_safe_sac_loss(
        preset,
        make_actor(observation_dim, spec, HIDDEN),
        make_qvalue(observation_dim, action_dim, HIDDEN),
        observation_dim=observation_dim,
        action_dim=action_dim,
        threshold=discounted_threshold(info.cost_limit, GAMMA, info.horizon),
        gamma=GAMMA,
        options=ConstraintOptions(alpha=ALPHA, hidden=HIDDEN, loc_range=(0.0, info.max_cost_return(GAMMA)), **options),
    )
    optimizer = torch.optim.Adam(loss.cost_critic_network_params.values(True, True), lr=1e-3)
    generator = torch.Generator().manual_seed(seed)
    target_updater = SoftUpdate(loss, tau=TAU)
    for _ in range(updates):
        batch = data[torch.randint(data.numel(), (256,), generator=generator)].clone()
        batch.set(("next", "action"), _behaviour_action(task, batch.batch_size, generator))
        prediction = loss.cost_critic_prediction(batch)
        value = loss.cost_critic_loss(batch, prediction, loss.cost_critic_target(batch, prediction)).mean()
        optimizer.zero_grad(set_to_none=True)
        value.backward()
        optimizer.step()
        target_updater.step()
    return loss


def empirical_cvar(samples: torch.Tensor, alpha: float) -> float:
    """The mean of the largest ``alpha`` share of the samples (the atom at VaR split exactly)."""
    ordered = samples.double().sort(descending=True).values
    count = alpha * len(ordered)
    whole = math.floor(count)
    return float((ordered[:whole].sum() + (count - whole) * ordered[whole]) / count)


@torch.no_grad()
def evaluate(loss, task: Task, truths: dict[str, torch.Tensor], threshold: float) -> list[dict]:
    start = _raw_env(task.env, 1, 0).reset()["observation"]
    rows = []
    for name, action in task.pairs:
        pair = TensorDict({"observation": start, "action": torch.tensor([[action]])}, [1])
        loc, scale, weight = loss.cost_distribution(pair)
        scale = scale.clamp_min(1e-6)  # a scalar critic's point mass, as a narrow Gaussian
        truth = truths[name]
        rows.append(
            {
                "pair": name,
                "W1": float(wasserstein1_to_samples(loc, scale, weight, truth[None, :2000])),
                "cvar": float(mixture_cvar(loc.double(), scale.double(), weight.double(), ALPHA)),
                "true_cvar": empirical_cvar(truth, ALPHA),
                "tail": float(1 - mixture_cdf(torch.tensor([[threshold]]), loc, scale, weight)),
                "true_tail": float((truth > threshold).double().mean()),
                "mean": float((loc * weight).sum()),
                "true_mean": float(truth.mean()),
                "mixture": (loc[0].tolist(), scale[0].tolist(), weight[0].tolist()),
            }
        )
    return rows


def plot(env: str, truths, results, path: Path) -> None:
    plt = pyplot()
    shown = ["GMM K=4 beta=0.6 parameters allocate", "GMM K=4 beta=0.6 moments allocate", "Gaussian (WC-SAC)"]
    pairs = list(truths)
    figure, axes = plt.subplots(1, len(pairs), figsize=(5.5 * len(pairs), 3.6), squeeze=False)
    for axis, name in zip(axes[0], pairs, strict=True):
        truth = truths[name]
        high = max(float(truth.max()), 0.5) * 1.15
        axis.hist(truth.numpy(), bins=60, range=(-0.1 * high, high), density=True, color="0.8", label="Monte-Carlo")
        grid = torch.linspace(-0.1 * high, high, 600)
        for label in (label for label in shown if label in results):
            loc, scale, weight = (torch.tensor(v) for v in results[label][name]["mixture"])
            density = (
                weight * torch.exp(-0.5 * ((grid[:, None] - loc) / scale) ** 2) / (scale * math.sqrt(2 * math.pi))
            ).sum(-1)
            axis.plot(grid, density, label=label)
        scalar = results["scalar (SAC-Lag)"][name]["mean"]
        axis.axvline(scalar, color="k", linestyle=":", label="scalar (SAC-Lag)")
        axis.set(title=f"{env}: {name}", xlabel="discounted cost return", ylabel="density")
        axis.set_yscale("symlog", linthresh=0.1)
        axis.legend(fontsize=7)
    save_figure(figure, path, dpi=90)


def report(results_dir: Path, docs: Path, updates: int) -> str:
    """docs/critic_study.md from the CSVs of every task in ``results_dir`` (so tasks can run apart)."""
    lines = [
        "# Does the critic see the tail? Learned cost-return laws against Monte-Carlo truth",
        "",
        f"Generated by `python -m experiments.critic_study --updates {updates} --docs` (experiments/critic_study.py, "
        f"whose docstring describes the set-up); do not edit by hand. {updates} updates of each critic's own loss, "
        f"batch 256, {HIDDEN[0]}x{HIDDEN[1]} networks, target tau {TAU}, one seed; truth: 10,000 rollouts per "
        "pair. CVaR at alpha = 0.1; d is the task's per-step threshold (Eq. 19).",
        "",
    ]
    for env in TASKS:
        path = results_dir / f"{env}.csv"
        if not path.is_file():
            continue
        with open(path, newline="") as handle:
            rows = [
                {k: (v if k in ("critic", "pair") else float(v)) for k, v in row.items()}
                for row in csv.DictReader(handle)
            ]
        info = env_info(env)
        lines += [f"## {env} (d = {discounted_threshold(info.cost_limit, GAMMA, info.horizon):.3f})", ""]
        for name in dict.fromkeys(row["pair"] for row in rows):
            pair = [row for row in rows if row["pair"] == name]
            lines += [
                f"### {name}: truth mean {pair[0]['true_mean']:.3f}, CVaR_0.1 {pair[0]['true_cvar']:.3f}, "
                f"P(G > d) {pair[0]['true_tail']:.3f}",
                "",
                "| critic | W1 | CVaR_0.1 (error) | P(G > d) (error) | mean (error) |",
                "|---|---|---|---|---|",
                *(
                    f"| {row['critic']} | {row['W1']:.3f} | {row['cvar']:.3f} ({row['cvar'] - row['true_cvar']:+.3f}) "
                    f"| {row['tail']:.3f} ({row['tail'] - row['true_tail']:+.3f}) "
                    f"| {row['mean']:.3f} ({row['mean'] - row['true_mean']:+.3f}) |"
                    for row in pair
                ),
                "",
            ]
        if (docs / "images" / f"critic_study_{env}.png").exists():
            lines += [f"![{env}](images/critic_study_{env}.png)", ""]
    text = "\n".join(lines)
    docs.mkdir(parents=True, exist_ok=True)
    (docs / "critic_study.md").write_text(text)
    return text


def main(argv=None) -> None:
    parser = command_line(__doc__)
    parser.add_argument("--envs", nargs="+", default=list(TASKS), choices=list(TASKS), help="the tasks")
    parser.add_argument("--updates", type=int, default=3000, help="TD updates per critic")
    parser.add_argument("--critics", nargs="*", default=None, help="labels of the grid (default: all)")
    parser.add_argument("--docs", action="store_true", help="write results/, docs/critic_study.md and its figures")
    parser.add_argument("--report", action="store_true", help="only rebuild the report from the results")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    grid = [c for c in critic_grid() if args.critics is None or c[0] in args.critics]
    results_dir = ROOT / ("results" if args.docs else "runs") / "critic_study"
    docs = ROOT / "docs" if args.docs else ROOT / "runs" / "critic_study"
    for env in [] if args.report else args.envs:
        task = TASKS[env]
        info = env_info(env)
        threshold = discounted_threshold(info.cost_limit, GAMMA, info.horizon)
        truths = {name: monte_carlo_returns(task, action) for name, action in task.pairs}
        data = transitions(task)
        results, rows = {}, []
        for label, preset, options in grid:
            start = time.process_time()
            loss = train_critic(task, preset, options, data, args.updates)
            results[label] = {row["pair"]: row for row in evaluate(loss, task, truths, threshold)}
            for row in results[label].values():
                rows.append({"critic": label, **{k: v for k, v in row.items() if k != "mixture"}})
            print(f"{env} {label}: {time.process_time() - start:.0f} s CPU", flush=True)
        results_dir.mkdir(parents=True, exist_ok=True)
        with open(results_dir / f"{env}.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        if "scalar (SAC-Lag)" in results:
            plot(env, truths, results, docs / "images" / f"critic_study_{env}.png")
    print(report(results_dir, docs, args.updates))


if __name__ == "__main__":
    main()
