"""Every algorithm of the paper as one preset name on one code path: they differ only in the cost critic, the
risk measure and the dual update.

================== ============ ================================ ==================================================
name               cost critic  risk                             dual / actor coefficient
================== ============ ================================ ==================================================
sac                none         none                             none (plain SAC)
sac_lag            scalar TD    expectation                      kappa (softplus)
sac_pid            scalar TD    expectation                      PID lambda on measured episode costs (OmniSafe)
wcsac              Gaussian     Gaussian CVaR (alpha 0.5)        kappa - damp, damp_scale 10 (official defaults)
cal                ensemble 4   UCB mean + 0.5 std               max(0, lambda + 10 (UCB - d)), lambda = exp(p)
gmm_ssac           GMM (K = 4)  SCVaR (alpha 0.5)                kappa (softplus)
gmm_sac_lag        GMM          expectation of the mixture       kappa
gmm_cal            GMM          mean + 0.5 std of the mixture    CAL's
gmm_mc_cvar        GMM          Monte-Carlo CVaR (5000 samples)  kappa
gmm_mixture_cvar   GMM          exact mixture CVaR               kappa
gmm_max_cvar       GMM          max(SCVaR, mixture CVaR)         kappa
gmm_adaptive_alpha GMM          SCVaR at alpha(s) from the actor kappa
gmm_ssac_plus      GMM          SCVaR + its excess over d        kappa(s), state-wise (ours; see below)
gmm_ssac_measured  GMM          SCVaR + its excess over D        lambda (measured CVaR of 5 episodes' costs) + kappa(s)
                                (actor: lambda x the mean,       on Risk(s, a) <= D
                                kappa(s) x the CVaR bound at D)
================== ============ ================================ ==================================================

Every constrained preset takes ``dual_signal`` (:class:`ConstraintOptions`): ``"critic"`` (the multiplier learns
from the cost critic on replay pairs, Eq. 22: the paper's presets' default) or a measured signal, the undiscounted
cost of the last N finished training episodes (:class:`~torchrl_scvar.objectives.lagrange.MeasuredMultiplier`):
``"episode_cost"`` (OmniSafe's SAC-Lag), ``"pid"`` (the PID Lagrangian), and ours, ``"episode_risk"`` and
``"pid_risk"`` (the same two steps on the preset's risk measure read on the measured costs).

``gmm_ssac_measured`` is ours too, the successor of ``gmm_ssac_plus``: its options, with a measured multiplier lambda, a
step of Adam on the empirical CVaR_alpha of the last 5 training episodes' costs against D
(``dual_signal="episode_risk"``, ``dual_window=5``: on 1000-step episodes a window of 10 turns over in ~10k frames,
and Adam, moving lambda by about its learning rate per update, integrates the stale excess into swings of lambda
that empty the budget; a window of 5 halves that lag) beside the critic's kappa(s) (the actor's coefficient is
``lambda + kappa(s)``). kappa(s) holds each state's risk to the episodic limit D, not to the per-step d
(``statewise_threshold="cost_limit"``: no state's tail cost-to-go may exceed the whole episode's limit; d would forbid
every burst of cost that D allows). kappa(s)'s share of the actor's penalty follows the gradient of the mixture's CVaR
bound at that threshold t (``actor_risk="cvar_bound"``, ``t + E[(G - t)_+] / alpha``: it sees the weight above t, which
SCVaR ignores, and has no tail point that jumps, as the exact mixture CVaR's does where a mode's weight is near alpha;
:class:`~torchrl_scvar.risk.SteeredRisk`), lambda's share the gradient of the mixture's mean
(``measured_actor_risk="expectation"``: the bound has no slope where the critic reads below its threshold, as an
under-reading critic does where the episodes exceed D), the actor's loss divided by 1 + coefficient, and SAC's entropy
target at -2 per action dimension (TorchRL's -1 keeps the least risky policy a measurable distance inside the action
bounds: docs/losses.md, "Why the actor ignored a capped multiplier").

``gmm_ssac_plus`` is ours, not the paper's: GMM-SSAC with the fixes of the toy study (a state-wise dual on the
policy's actions, a weight floor of 0.02, dead components reseeded, the moments regression, non-negative
locations through a non-saturating head, and SCVaR plus the weighted excess of the component CVaRs over d, which
has SCVaR's feasible set and a direction where every action violates: :func:`~torchrl_scvar.risk.scvar`). It is a
candidate, not a recommendation: docs/toy_demo.md (five seeds on three toys) and docs/losses.md (HopperVelocity)
say where it stands.

PPO presets (:data:`PPO_ALGORITHMS`, cost critics over states, :mod:`~torchrl_scvar.objectives.safe_ppo`): ``ppo``,
``ppo_lag`` (scalar value, expectation), ``cvar_ppo`` (Gaussian critic, Gaussian CVaR), ``gmm_sppo`` (GMM critic,
SCVaR), and the paper's five PPO-family baselines as the SRCPO repository implements them, each with its own
policy step: ``cppo`` (:mod:`~torchrl_scvar.objectives.cppo`), ``cvar_cpo`` (:mod:`~torchrl_scvar.objectives.cvar_cpo`),
``sdac`` (:mod:`~torchrl_scvar.objectives.sdac`), ``sdpo`` (:mod:`~torchrl_scvar.objectives.sdpo`) and ``srcpo``
(:mod:`~torchrl_scvar.objectives.srcpo`), each at the reference's alpha 0.25.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "ACTOR_RISKS",
    "ALGORITHMS",
    "POLICY_STEPS",
    "PPO_ALGORITHMS",
    "PRESET_OPTIONS",
    "RISKS",
    "TAIL_RISKS",
    "Algorithm",
    "check_algorithm",
]

RISKS = (
    "expectation",
    "gaussian_cvar",
    "scvar",
    "mixture_cvar",
    "mc_cvar",
    "ucb",
    "max_scvar_mixture_cvar",
    "quantile_cvar",
    "cvar_bound",
)
TAIL_RISKS = (
    "gaussian_cvar",
    "scvar",
    "mixture_cvar",
    "mc_cvar",
    "max_scvar_mixture_cvar",
    "quantile_cvar",
    "cvar_bound",
)
"""The risks with a tail level alpha."""
ACTOR_RISKS = ("constraint", *RISKS)
POLICY_STEPS = ("penalty", "cppo", "cvar_cpo", "log_barrier", "trust_region", "spectral_trust_region")
"""What the actor's step may follow: the constraint's own risk, or another measure (:class:`SteeredRisk`)."""


@dataclass(frozen=True)
class Algorithm:
    """What distinguishes one algorithm from another."""

    description: str
    cost_critic: str | None = None
    risk: str | None = None
    alpha: float | None = None
    lagrange: str = "softplus"
    augmented_scale: float = 0.0
    nonnegative_coefficient: bool = False
    adaptive_risk_level: bool = False
    options: tuple[tuple[str, object], ...] = ()
    """The preset's own values of the :data:`PRESET_OPTIONS` of :class:`ConstraintOptions` (the paper's
    elsewhere); a user's explicit value wins."""
    target_entropy_per_dim: float | None = None
    """SAC's entropy target per action dimension (the SAC recipe's ``loss.target_entropy`` when null); None:
    TorchRL's ``"auto"``, -1 per dimension."""
    policy_step: str = "penalty"
    """How the constraint enters the policy's step (:data:`POLICY_STEPS`): ``"penalty"``, a multiplier times the
    risk (every SAC preset; the PPO recipe's :class:`SafePPOLoss`), ``"cppo"`` (:class:`CPPOLoss`), ``"cvar_cpo"``
    (:class:`CVaRCPOLoss`), ``"log_barrier"`` (:class:`SDPOLoss`), ``"trust_region"`` (:class:`SDACLoss`) or
    ``"spectral_trust_region"`` (:class:`SRCPOLoss`)."""

    @property
    def constrained(self) -> bool:
        return self.cost_critic is not None or self.policy_step != "penalty"

    @property
    def reads_discounted_cost(self) -> bool:
        """Whether its loss reads each episode's discounted cost so far (``make_env(..., cost_discount=gamma)``)."""
        return self.policy_step in ("cppo", "cvar_cpo", "spectral_trust_region")

    @property
    def trust_region(self) -> bool:
        """Whether its policy step is a trust-region step on a Q(s, a) critic, not PPO's clipped surrogate."""
        return self.policy_step in ("trust_region", "spectral_trust_region")


# gmm_ssac_plus's fixes of the toy study (ours), which gmm_ssac_measured keeps.
_PLUS_OPTIONS = (
    ("dual", "statewise"),
    ("weight_floor", 0.02),
    ("reseed_dead", True),
    ("regression", "moments"),
    ("nonnegative_loc", True),
    ("positive_map", "abs"),
    ("scvar_excess", True),
)

ALGORITHMS: dict[str, Algorithm] = {
    "sac": Algorithm("SAC without a cost term"),
    "sac_lag": Algorithm("SAC-Lag: scalar TD cost critic, expected cost", "scalar", "expectation"),
    "sac_pid": Algorithm(
        "SAC-PID (OmniSafe's SACPID): SAC-Lag's critic, a PID Lagrangian on the measured cost of the last 10 "
        "training episodes, the actor's loss divided by 1 + lambda",
        "scalar",
        "expectation",
        options=(("dual_signal", "pid"), ("normalize_actor", True)),
    ),
    "wcsac": Algorithm(
        "WC-SAC: Gaussian cost critic (mean and variance), Gaussian CVaR",
        "gaussian",
        "gaussian_cvar",
        alpha=0.5,
        augmented_scale=10.0,
    ),
    "cal": Algorithm(
        "CAL: ensemble of cost critics, UCB, conservative augmented Lagrangian",
        "ensemble",
        "ucb",
        lagrange="exp",
        augmented_scale=10.0,
        nonnegative_coefficient=True,
    ),
    "gmm_ssac": Algorithm("GMM-SSAC: GMM safety critic, SCVaR", "gmm", "scvar", alpha=0.5),
    "gmm_sac_lag": Algorithm("GMM-SAC-Lag: GMM critic, expectation of the mixture (App. E.2)", "gmm", "expectation"),
    "gmm_cal": Algorithm(
        "GMM-CAL: GMM critic, mean + k std of the mixture, CAL's dual (App. E.2)",
        "gmm",
        "ucb",
        lagrange="exp",
        augmented_scale=10.0,
        nonnegative_coefficient=True,
    ),
    "gmm_mc_cvar": Algorithm("GMM critic, Monte-Carlo CVaR of the mixture (App. E.1)", "gmm", "mc_cvar", alpha=0.5),
    "gmm_mixture_cvar": Algorithm("GMM critic, exact mixture CVaR", "gmm", "mixture_cvar", alpha=0.5),
    "gmm_max_cvar": Algorithm(
        "GMM critic, max(SCVaR, mixture CVaR) (docs/paper_errata.md §2)", "gmm", "max_scvar_mixture_cvar", alpha=0.5
    ),
    "gmm_adaptive_alpha": Algorithm(
        "GMM-SSAC with a state-dependent alpha(s) from an actor head (App. E.6)",
        "gmm",
        "scvar",
        alpha=0.5,
        adaptive_risk_level=True,
    ),
    "gmm_ssac_plus": Algorithm(
        "ours, not the paper's: GMM-SSAC with a state-wise dual on the policy's actions, live components (weight "
        "floor 0.02, dead components reseeded), the moments regression, non-negative locations through a "
        "non-saturating |x| map, and SCVaR plus its weighted excess over d",
        "gmm",
        "scvar",
        alpha=0.5,
        options=_PLUS_OPTIONS,
    ),
    "gmm_ssac_measured": Algorithm(
        "ours, not the paper's: gmm_ssac_plus with a measured multiplier beside kappa(s) (lambda, stepped by Adam on "
        "the empirical CVaR_alpha of the last 5 training episodes' costs against D; coefficient lambda + kappa(s)), "
        "kappa(s) on "
        "each state's risk against D, lambda's share of the actor's penalty along the gradient of the mixture's mean, "
        "kappa(s)'s along the mixture's CVaR bound at D, the actor's loss divided by 1 + its coefficient, "
        "SAC's entropy target -2 per action dimension",
        "gmm",
        "scvar",
        alpha=0.5,
        options=(
            *_PLUS_OPTIONS,
            ("dual_signal", "episode_risk"),
            ("dual_window", 5),
            ("normalize_actor", True),
            ("actor_risk", "cvar_bound"),
            ("measured_actor_risk", "expectation"),
            ("statewise_threshold", "cost_limit"),
        ),
        target_entropy_per_dim=-2.0,
    ),
}

# Settings of ConstraintOptions whose None means "the preset's value, else the paper's" (this one).
PRESET_OPTIONS = {
    "regression": "parameters",
    "weight_floor": 0.0,
    "reseed_dead": False,
    "dual": "batch",
    "nonnegative_loc": False,
    "positive_map": "softplus",
    "scvar_excess": False,
    "dual_signal": "critic",
    "dual_window": 10,
    "normalize_actor": False,
    "actor_risk": "constraint",
    "measured_actor_risk": None,
    "statewise_threshold": "per_step",
    "nonnegative_target": None,
}


PPO_ALGORITHMS: dict[str, Algorithm] = {
    "ppo": Algorithm("PPO without a cost term"),
    "ppo_lag": Algorithm("PPO-Lag: scalar cost value, GAE on the cost, Lagrange multiplier", "scalar", "expectation"),
    "cvar_ppo": Algorithm(
        "CVaR-PPO: Gaussian cost critic (mean and variance), Gaussian CVaR", "gaussian", "gaussian_cvar", alpha=0.5
    ),
    "gmm_sppo": Algorithm("GMM-SPPO: GMM safety critic over states, SCVaR (App. E.7)", "gmm", "scvar", alpha=0.5),
    "cppo": Algorithm(
        "CPPO (the SRCPO repository's): no cost critic; PPO-clip on A_r - lambda (C - VaR)+, C the episode's "
        "Monte-Carlo discounted cost, lambda and VaR stepped on CVaR_alpha(C) - d once per batch",
        alpha=0.25,
        policy_step="cppo",
    ),
    "cvar_cpo": Algorithm(
        "CVaR-CPO (the SRCPO repository's): a quantile cost critic over states, the expected shortfall over a "
        "remaining budget (b_0 = VaR) as the cost value, PPO-clip on A_r - lambda A_c, lambda and VaR stepped on "
        "the critic's CVaR_alpha - d once per batch",
        "quantile",
        "quantile_cvar",
        alpha=0.25,
        policy_step="cvar_cpo",
    ),
    "sdac": Algorithm(
        "SDAC (the SRCPO repository's): Q and quantile cost critics over (s, a), a trust-region step on E[Q(s, "
        "pi(s))] under the Gaussian CVaR of the pooled quantiles, a recovery step where the ball holds no feasible "
        "step",
        "quantile",
        "gaussian_cvar",
        alpha=0.25,
        policy_step="trust_region",
    ),
    "sdpo": Algorithm(
        "SDPO (the SRCPO repository's): a quantile cost critic at (s, loc(s), scale(s)), a log-barrier on its mean "
        "CVaR, the CVaR alone where it exceeds d",
        "quantile",
        "quantile_cvar",
        alpha=0.25,
        policy_step="log_barrier",
    ),
    "srcpo": Algorithm(
        "SRCPO (the SRCPO repository's): SDAC's critics and trust region with beta-conditioned actor and critics, "
        "the spectral risk (CVaR_alpha) in its dual form at beta, and beta's truncated-Normal law learned by an "
        "outer step",
        "quantile",
        "quantile_cvar",
        alpha=0.25,
        policy_step="spectral_trust_region",
    ),
}


def check_algorithm(name: str) -> Algorithm:
    known = {**ALGORITHMS, **PPO_ALGORITHMS}
    if name not in known:
        raise ValueError(f"unknown algorithm {name!r}; known: {sorted(known)}.")
    return known[name]
