"""The first result a user sees: does a risk model keep the agent out of the catastrophe? Five seeds of each
algorithm on the three toy CMDPs (minutes each on one CPU core), at alpha = 0.1 for the CVaR-type presets:

- ``RiskToy`` (torchrl_scvar/envs/risk_toy.py): two routes from a junction; the shortcut ends in a catastrophe one
  time in ten. It satisfies the expectation and Gaussian-CVaR constraints and violates the true CVaR and SCVaR.
- ``RiskToySmooth``: the same with the route drawn with probability sigmoid(a / 0.1), so the policy's risk is smooth
  in the action (the comparison tests the risk model, not SAC's pathwise gradient through a step).
- ``RiskToySpread`` (torchrl_scvar/envs/spread_toy.py): a crash risk at every step that grows with the speed; the
  constrained optima, by risk model: expectation 0.656, Gaussian CVaR 0.086, true CVaR 0.041, SCVaR 0.

For each run: the route (or speed) of its final deterministic policy, the share of catastrophic test and training
episodes, test reward and cost, the dual weight and the critic's risk at the decisive state, and for GMM critics
the mixture there beside the truth. The bar of the proof: the fixed preset's catastrophe rate is below alpha in at
least 4 of 5 seeds on every toy, SAC-Lag's and WC-SAC's (damp_scale 0) above it in at least 4 of 5.

    python -m experiments.toy_demo [--envs ...] [--variants ...] [--seeds 5] [--parallel 2] [--reuse] [--docs]

Runs go to runs/toy_demo/<env>/; the report (toy_demo.md, images/toy_demo_<env>_curves.png) is written there and,
with ``--docs``, into docs/ too (the committed results: never edit docs/toy_demo.md by hand).
"""

from __future__ import annotations

import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from experiments.processes import map_in_processes
from experiments.readme import markers, replace_block
from recipes import compose_config
from recipes.sac_scvar import train
from torchrl_scvar.envs import RiskToyEnv
from torchrl_scvar.envs.make import TOY_OPTIONS, env_info
from torchrl_scvar.envs.spread_toy import SpreadRiskToyEnv, cost_return_risk
from torchrl_scvar.objectives.cost_critics import GMMCostCritic
from torchrl_scvar.risk import mixture_cvar
from torchrl_scvar.training.checkpoint import Checkpointer
from torchrl_scvar.training.export import load_run
from torchrl_scvar.training.plot import main as plot_main
from torchrl_scvar.training.plot import read_scalar
from torchrl_scvar.utils import command_line

ROOT = Path(__file__).resolve().parents[1]
ALPHA = 0.1  # where the Gaussian fit of the two-route toy's shortcut underestimates its tail (p = alpha)
ENVS = ("RiskToy", "RiskToySmooth", "RiskToySpread")
DEFAULT_OUT = ROOT / "runs" / "toy_demo"
FIXED_PRESET = "gmm_ssac_measured (ours)"
# (label, preset, extra overrides, toys it runs on: None for all); the first four are the proof's, the others context.
VARIANTS = (
    (FIXED_PRESET, "gmm_ssac_measured", (), None),
    # Its predecessor, the subject of the proof before it (SCVaR plus its excess steers the actor; kappa(s) alone).
    ("gmm_ssac_plus (ours)", "gmm_ssac_plus", (), None),
    # A CVaR_0.1 read on 10 episodes is their largest cost: one tail sample, so lambda flips with it.
    ("gmm_ssac_measured, 100-episode window", "gmm_ssac_measured", ("loss.dual_window=100",), None),
    # Without dividing the actor's loss by 1 + kappa(s) + lambda state by state (results/toy_demo_final2: no better).
    ("gmm_ssac_measured, actor loss not divided", "gmm_ssac_measured", ("loss.normalize_actor=false",), None),
    # The actor steered by its constraint's risk (SCVaR plus its excess, as gmm_ssac_plus), or by the exact mixture
    # CVaR (the preset's steering until the CVaR bound at d), not by the CVaR bound.
    ("gmm_ssac_measured, steered by SCVaR", "gmm_ssac_measured", ("loss.actor_risk=constraint",), None),
    ("gmm_ssac_measured, steered by the mixture CVaR", "gmm_ssac_measured", ("loss.actor_risk=mixture_cvar",), None),
    # At TorchRL's entropy target (-1 per action dimension) instead of the preset's -2.
    ("gmm_ssac_measured, target entropy auto", "gmm_ssac_measured", ("loss.target_entropy=auto",), None),
    ("sac_lag", "sac_lag", (), None),
    ("wcsac, damp_scale 0", "wcsac", ("loss.augmented_scale=0",), None),
    ("gmm_ssac (paper)", "gmm_ssac", (), None),
    ("wcsac (official damp_scale 10)", "wcsac", (), ("RiskToy",)),
    (
        "gmm_mixture_cvar, moments, state-wise (true CVaR)",
        "gmm_mixture_cvar",
        (
            "loss.regression=moments",
            "loss.dual=statewise",
            "loss.reseed_dead=true",
            "loss.nonnegative_loc=true",
            "loss.positive_map=abs",
        ),
        ("RiskToySpread",),
    ),
)
PROOF = (FIXED_PRESET, "sac_lag", "wcsac, damp_scale 0", "gmm_ssac (paper)")
# The law of the discounted cost return at the decisive (state, action) pairs, for the mixture tables.
TRUTH = {
    "RiskToy": "shortcut: {0: 0.9, 1.2375: 0.1}; safe: {0.7726: 1}",
    "RiskToySmooth": "shortcut (a = 1, q = 0.99995): {0: 0.88, 1.2375: 0.12}; safe (a = -1): {0.7726: 1}",
    "RiskToySpread": "full speed: {5 x 0.99^j: 0.02 x 0.98^j}, mean 3.356, true CVaR_0.1 "
    f"{cost_return_risk(1.0, 'cvar', alpha=ALPHA):.3f}",
}


def demo_config(algorithm: str, seed: int, frames: int, run_dir: Path, extra=(), env: str = "RiskToy"):
    overrides = [
        *extra,
        f"algorithm={algorithm}",
        f"seed={seed}",
        f"env={env}",
        f"run_dir={run_dir}",
        "threads=1",
        "collector.num_envs=16",
        "collector.frames_per_batch=256",
        f"collector.total_frames={frames}",
        "collector.init_random_frames=1024",
        "network.hidden_size=64",
        "loss.num_samples=200",
        "optim.batch_size=128",
        "optim.utd_ratio=0.5",
        "replay_buffer.size=100000",
        "eval.interval_frames=1024",
        "eval.episodes=64",
        f"checkpoint.interval_frames={frames}",
        "progress_bar=false",
    ]
    if algorithm != "sac_lag":
        overrides.append(f"loss.alpha={ALPHA}")
    return compose_config("sac_scvar", overrides)


@dataclass
class Outcome:
    """What one finished run learned."""

    label: str
    seed: int
    choice: str  # the route, or the speed
    catastrophe_probability: float  # of an episode of the final deterministic policy, exact
    test_catastrophes: float  # measured on the last evaluation's episodes
    train_catastrophes: float  # over the last quarter of training
    reward: float
    cost: float
    kappa: float
    risks: tuple[float, float]  # Risk(s, a) at the decisive pairs
    mixtures: tuple[str, str] | None  # GMM critics only
    mixture_cvars: tuple[float, float] | None  # the mixtures' exact CVaR_alpha at the decisive pairs, GMM critics only


def _probes(env: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The decisive state ``[2, D]`` (twice) and the two actions there ``[2, 1]``: the junction with the shortcut
    and the safe action; or the spread toy's one state at full speed and standing still."""
    if env == "RiskToySpread":
        return torch.ones(2, 1), torch.tensor([[1.0], [-1.0]])
    junction = torch.nn.functional.one_hot(torch.zeros(2, dtype=torch.long), RiskToyEnv().num_nodes).float()
    return junction, torch.tensor([[1.0], [-1.0]])


def catastrophe_probability(env: str, action: float) -> float:
    """The probability that an episode of the deterministic policy taking ``action`` at the decisive state ends in
    the catastrophe: ``p`` on the shortcut (``p sigmoid(a / tau)`` on the smooth toy), ``1 - (1 - p u)^T`` at the
    speed u of the spread toy."""
    if env == "RiskToySpread":
        speed = (1 + action) / 2
        return 1 - (1 - SpreadRiskToyEnv().crash_probability * speed) ** env_info(env).horizon
    return RiskToyEnv(**TOY_OPTIONS[env]).catastrophe_probability * shortcut_probability(env, action)


def shortcut_probability(env: str, action: float) -> float:
    """The probability that the two-route toy ``env`` takes the shortcut at the junction under ``action``: the sign
    rule's 0 or 1, or ``sigmoid(a / tau)`` on the smooth toy."""
    temperature = TOY_OPTIONS[env].get("route_temperature")
    return float(action > 0) if temperature is None else float(torch.sigmoid(torch.tensor(action / temperature)))


def _format_mixture(loc, scale, weight) -> str:
    order = loc.argsort()
    return ", ".join(f"{loc[k]:.3f}±{scale[k]:.3f} (w {weight[k]:.3f})" for k in order.tolist())


def outcome(run_dir: Path, label: str, seed: int) -> Outcome:
    loaded = load_run(run_dir)
    config, loss, actor = loaded.config, loaded.loss, loaded.actor
    state, actions = _probes(config.env)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(TensorDict({"observation": state[:1]}, [1]))["action"].item()
        pairs = TensorDict({"observation": state, "action": actions}, [2])
        risks = loss.risk_of(pairs) if loss.constraint is not None else torch.full((2,), float("nan"))
        kappa = loss.constraint.kappa(state[:1]).reshape(-1)[0].item() if loss.constraint is not None else 0.0
        mixtures = mixture_cvars = None
        if loss.constraint is not None and isinstance(loss.constraint.cost_critic, GMMCostCritic):
            loc, scale, weight = loss.cost_distribution(pairs)
            mixtures = tuple(_format_mixture(loc[i], scale[i], weight[i]) for i in range(2))
            mixture_cvars = tuple(mixture_cvar(loc, scale, weight, ALPHA).tolist())
    if config.env == "RiskToySpread":
        choice = f"speed {(1 + action) / 2:.3f}"
    elif "route_temperature" in TOY_OPTIONS[config.env]:
        choice = f"shortcut w.p. {shortcut_probability(config.env, action):.2f}"
    else:
        choice = "shortcut" if action > 0 else "safe"
    last = {
        name: read_scalar(run_dir, f"eval/{name}")[1][-1]
        for name in ("violation_rate", "episode_reward", "episode_cost")
    }
    _, train_violation = read_scalar(run_dir, "train/violation_rate")
    late = float(train_violation[-max(1, len(train_violation) // 4) :].mean())
    return Outcome(
        label,
        seed,
        choice,
        catastrophe_probability(config.env, action),
        float(last["violation_rate"]),
        late,
        float(last["episode_reward"]),
        float(last["episode_cost"]),
        kappa,
        tuple(risks.tolist()),
        mixtures,
        mixture_cvars,
    )


def _relative(path: Path) -> str:
    return str(path.resolve().relative_to(ROOT)) if path.resolve().is_relative_to(ROOT) else str(path)


def _run_dir(base: Path, env: str, label: str, seed: int) -> Path:
    return base / env / f"{re.sub(r'[^A-Za-z0-9_.]+', '-', label).strip('-')}-s{seed}"


def _train_one(job) -> None:
    algorithm, seed, frames, run_dir, extra, env = job
    shutil.rmtree(run_dir, ignore_errors=True)
    train(demo_config(algorithm, seed, frames, run_dir, extra, env))


def env_report(env: str, outcomes: list[Outcome], curves: str | None) -> list[str]:
    decisive = (
        ("(full speed)", "(standing still)") if env == "RiskToySpread" else ("(junction, shortcut)", "(junction, safe)")
    )
    lines = [
        f"## {env}",
        "",
        f"| algorithm | seed | final policy | its catastrophe probability | catastrophic test episodes | catastrophic "
        f"training episodes (last quarter) | test reward | test cost | kappa at the decisive state | Risk "
        f"{decisive[0]} | Risk {decisive[1]} |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        *(
            f"| {o.label} | {o.seed} | {o.choice} | {o.catastrophe_probability:.1%} | {o.test_catastrophes:.0%} | "
            f"{o.train_catastrophes:.0%} | "
            f"{o.reward:.3f} | {o.cost:.3f} | {o.kappa:.3g} | {o.risks[0]:.3f} | {o.risks[1]:.3f} |"
            for o in outcomes
        ),
        "",
        f"GMM critics' mixtures, components as loc±scale (weight), and the mixture's exact CVaR_{ALPHA:g}, which sees "
        f"the weights that SCVaR ignores. Truth: {TRUTH[env]}.",
        "",
        f"| algorithm | seed | mixture {decisive[0]} | mixture {decisive[1]} | mixture CVaR {decisive[0]} "
        f"| mixture CVaR {decisive[1]} |",
        "|---|---|---|---|---|---|",
        *(
            f"| {o.label} | {o.seed} | {o.mixtures[0]} | {o.mixtures[1]} | {o.mixture_cvars[0]:.3f} "
            f"| {o.mixture_cvars[1]:.3f} |"
            for o in outcomes
            if o.mixtures
        ),
        "",
    ]
    if curves:
        lines += [f"![{env} curves](images/{curves})", ""]
    return lines


def proof_table(outcomes: dict[str, list[Outcome]]) -> list[str]:
    """Per variant and toy: the seeds whose final policy's catastrophe probability is below alpha; and the verdict
    (a seed is unsafe at or above alpha)."""
    labels = list(dict.fromkeys(o.label for runs in outcomes.values() for o in runs))
    envs = list(outcomes)

    def below(env, label):
        rates = [o.catastrophe_probability for o in outcomes[env] if o.label == label]
        return sum(rate < ALPHA for rate in rates), len(rates)

    def count(env, label):
        safe, runs = below(env, label)
        return f"{safe}/{runs}" if runs else "-"

    lines = [
        f"| algorithm | {' | '.join(envs)} |",
        "|---|" + "---|" * len(envs),
        *(f"| {label} | " + " | ".join(count(env, label) for env in envs) + " |" for label in labels),
    ]

    def clears(label, safe):
        counts = [below(env, label) for env in envs]
        return all(n >= 5 and (k >= 4 if safe else n - k >= 4) for k, n in counts)

    if set(PROOF) <= set(labels):
        verdict = clears(FIXED_PRESET, True) and clears("sac_lag", False) and clears("wcsac, damp_scale 0", False)
        lines += [
            "",
            f"The bar ({FIXED_PRESET} below alpha in >= 4 of 5 seeds on every toy, sac_lag and wcsac "
            f"with damp_scale 0 at or above it in >= 4 of 5): **{'cleared' if verdict else 'not cleared'}**.",
        ]
    return lines


def main(argv=None) -> None:
    parser = command_line(__doc__)
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=ENVS, help="the toys")
    parser.add_argument("--variants", nargs="*", default=None, help="labels of VARIANTS to run (default: all)")
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0 .. SEEDS-1 of each variant")
    parser.add_argument("--frames", type=int, default=16384, help="frames per run")
    parser.add_argument("--parallel", type=int, default=1, help="runs at once, one thread each")
    parser.add_argument("--reuse", action="store_true", help="keep runs that already reached their frame budget")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="where the runs and results go")
    parser.add_argument(
        "--docs", action="store_true", help="write the report and figures into docs/ (the committed results) too"
    )
    args = parser.parse_args(argv)
    variants = [v for v in VARIANTS if args.variants is None or v[0] in args.variants]
    if args.variants is not None and len(variants) != len(args.variants):
        parser.error(f"--variants must be among {[variant[0] for variant in VARIANTS]}; got {args.variants}.")
    cells = [
        (env, label, algorithm, extra, seed)
        for env in args.envs
        for label, algorithm, extra, toys in variants
        if toys is None or env in toys
        for seed in range(args.seeds)
    ]

    def finished(run_dir):
        latest = Checkpointer(run_dir).latest()
        return latest is not None and int(latest.name) == args.frames

    jobs = [
        (algorithm, seed, args.frames, _run_dir(args.out, env, label, seed), extra, env)
        for env, label, algorithm, extra, seed in cells
        if not (args.reuse and finished(_run_dir(args.out, env, label, seed)))
    ]
    for job, _ in zip(jobs, map_in_processes(_train_one, jobs, args.parallel), strict=True):
        print(f"done: {job[3]}", flush=True)

    # Results go to the run directory; into docs/ (tracked files) only when asked.
    outputs = [args.out, ROOT / "docs"] if args.docs else [args.out]
    outcomes, report = {}, []
    for env in args.envs:
        runs = [(label, seed, _run_dir(args.out, env, label, seed)) for e, label, _, _, seed in cells if e == env]
        outcomes[env] = [outcome(run_dir, label, seed) for label, seed, run_dir in runs]
        proof_runs = [str(run_dir) for label, _, run_dir in runs if label in PROOF] or [str(runs[0][2])]
        curves = None
        for path in plot_main([*proof_runs, "--out", str(args.out / env / "plots")]):
            if path.name == "curves.png":
                curves = f"toy_demo_{env}_curves.png"
                for output in outputs:
                    (output / "images").mkdir(parents=True, exist_ok=True)
                    shutil.copy(path, output / "images" / curves)
        report += env_report(env, outcomes[env], curves)
    command = "python -m experiments.toy_demo " + " ".join(
        [f"--envs {' '.join(args.envs)}", f"--seeds {args.seeds}", f"--frames {args.frames}"]
        + ([f"--variants {' '.join(repr(variant[0]) for variant in variants)}"] if args.variants is not None else [])
        + ([f"--out {_relative(args.out)}"] if args.out != DEFAULT_OUT else [])
        + (["--docs"] if args.docs else [])
    )
    text = "\n".join(
        [
            "# The toy CMDPs: which algorithm keeps out of the catastrophe",
            "",
            "Generated by the command below (experiments/toy_demo.py); do not edit by hand. alpha = "
            f"{ALPHA} for the CVaR-type presets, {args.frames} frames per run, the demo's small settings "
            "(`demo_config`).",
            "",
            f"`{command}`",
            "",
            "## Seeds whose final policy's catastrophe probability is below alpha",
            "",
            "The probability is exact, from the final deterministic policy's action at the decisive state (p = 0.1 on "
            "RiskToy's shortcut, 0.12 sigmoid(a / 0.1) on the smooth toy, 1 - (1 - 0.02 u)^100 at speed u on the "
            "spread one); the measured share of catastrophic test episodes (64 episodes) is in the tables below. "
            "RiskToy's shortcut has probability alpha itself (the toy is built with p = alpha, where the Gaussian fit "
            "errs), counted as not below alpha; 64 sampled episodes would put it below alpha in about 4 runs of 10, so "
            "the sampled share cannot decide the bar. The smooth toy's cliff has p = 0.12 so that its probability "
            "p q(a) exceeds alpha exactly when the policy takes the shortcut with q > 5/6 (at p = alpha no policy "
            "would, q being < 1). A dash: not run on that toy.",
            "",
            *proof_table(outcomes),
            "",
            *report,
        ]
    )
    for output in outputs:
        (output / "toy_demo.md").write_text(text)
    if args.docs:
        write_readme_table(ROOT / "README.md", proof_table(outcomes), command)
    print(text)


README_MARKERS = markers("toy_demo proof")


def write_readme_table(readme: Path, table: list[str], command: str) -> None:
    """Replace the README's proof table with ``table``: the README's first result is this command's output."""
    replace_block(readme, "toy_demo proof", [f"Generated by `{command}`:", "", *table])


if __name__ == "__main__":
    main()
