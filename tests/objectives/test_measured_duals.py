"""Multipliers driven by measured episode costs: OmniSafe's SAC-Lag rule, the PID Lagrangian and our episode risk,
checked against their equations on hand-made windows, and inside SafeSACLoss."""

import math

import pytest
import torch

from tests.objectives.helpers import make_batch, make_loss
from torchrl_scvar.objectives import MeasuredMultiplier


def recorded(signal, costs, **kwargs):
    multiplier = MeasuredMultiplier(signal, 25.0, **kwargs)
    for cost in costs:
        multiplier.record(torch.tensor([cost]), frames=1000)
    return multiplier


def test_the_window_keeps_the_last_n_episodes_and_its_mean_is_j_c():
    multiplier = recorded("episode_cost", [100.0, 1.0, 2.0, 3.0], window=3)
    assert multiplier.episodes == 3 and multiplier.measured_cost().item() == pytest.approx(2.0)
    multiplier.record(torch.tensor([10.0, 20.0]), frames=2000)  # two episodes end in one batch
    assert sorted(multiplier.costs.tolist()) == [3.0, 10.0, 20.0]


def test_episode_risk_is_the_empirical_cvar_of_the_window():
    costs = [0.0] * 9 + [125.0]  # a catastrophe one time in ten: its mean is under D, its CVaR_0.1 is not
    multiplier = recorded("episode_risk", costs, risk_level=0.1)
    assert multiplier.measured_cost().item() == pytest.approx(12.5)
    assert multiplier.measured_risk().item() == pytest.approx(125.0)  # the mean of the ceil(0.1 * 10) = 1 largest
    assert recorded("episode_risk", costs, risk_level=0.3).measured_risk().item() == pytest.approx(125 / 3)


def test_the_episode_cost_step_is_adam_on_minus_lambda_times_the_violation_clamped_at_0():
    multiplier = recorded("episode_cost", [40.0, 30.0], initial_value=0.5)
    (gradient,) = torch.autograd.grad(multiplier.loss(), multiplier.raw)
    assert gradient.item() == pytest.approx(-(35.0 - 25.0))  # descent raises lambda while J_C > D
    optimizer = torch.optim.Adam(multiplier.parameters(), lr=1.0)
    safe = recorded("episode_cost", [0.0], initial_value=0.5)
    optimizer = torch.optim.Adam(safe.parameters(), lr=1.0)
    for _ in range(3):
        optimizer.zero_grad()
        safe.loss().backward()
        optimizer.step()
    assert safe().item() == 0.0  # clamped at 0, and it rises again as soon as J_C > D
    safe.record(torch.full((10,), 50.0), frames=2000)
    for _ in range(5):  # Adam's momentum first unwinds the three steps down
        optimizer.zero_grad()
        safe.loss().backward()
        optimizer.step()
    assert safe().item() > 0


def test_no_finished_episode_and_the_warmup_leave_lambda_unchanged():
    empty = MeasuredMultiplier("episode_cost", 25.0, initial_value=0.3)
    assert math.isnan(empty.measured_cost().item()) and empty.loss().item() == 0.0
    assert empty().item() == pytest.approx(0.3)
    warming = MeasuredMultiplier("pid", 25.0, warmup_frames=5000, initial_value=0.3)
    warming.record(torch.tensor([100.0]), frames=1000)
    assert warming().item() == pytest.approx(0.3) and warming.episodes == 1
    warming.record(torch.tensor([100.0]), frames=5000)
    assert warming().item() != pytest.approx(0.3)


@pytest.mark.parametrize(
    "signal, risk_level, window_measure",
    [("pid", None, lambda window: sum(window) / len(window)), ("pid_risk", 1 / 3, max)],  # CVaR_1/3 of 3: the max
)
def test_the_pid_multiplier_follows_stooke_et_al_in_omnisafes_form(signal, risk_level, window_measure):
    k_p, k_i, k_d, ema, delay = 0.1, 0.01, 0.05, 0.9, 2
    multiplier = MeasuredMultiplier(
        signal, 25.0, window=3, risk_level=risk_level, pid_gains=(k_p, k_i, k_d), ema=ema, d_delay=delay
    )
    integral = proportional = cost_ema = 0.0
    history, window = [], []
    for episode_cost in (45.0, 65.0, 30.0, 10.0, 80.0, 0.0):
        multiplier.record(torch.tensor([episode_cost]), frames=1000)
        window = [*window, episode_cost][-3:]
        cost = window_measure(window)
        delta = cost - 25.0
        integral = max(0.0, integral + k_i * delta)
        proportional = ema * proportional + (1 - ema) * delta
        cost_ema = ema * cost_ema + (1 - ema) * cost
        derivative = max(0.0, cost_ema - history[-delay]) if len(history) >= delay else 0.0
        history.append(cost_ema)
        expected = max(0.0, k_p * proportional + integral + k_d * derivative)
        assert multiplier().item() == pytest.approx(expected, rel=1e-5)
    assert multiplier.loss().item() == 0.0  # it is set, not learned


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"signal": "episode_costs"}, "dual_signal"),
        ({"window": 0}, "dual_window must be an integer >= 1"),
        ({"warmup_frames": -1}, "dual_warmup_frames must be an integer >= 0"),
        ({"signal": "pid_risk"}, "risk_level is given exactly for the signals"),
        ({"risk_level": 0.5}, "risk_level is given exactly for the signals"),
        ({"signal": "episode_risk", "risk_level": 1.5}, r"risk_level must lie in \(0, 1\]"),
    ],
)
def test_bad_settings_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        MeasuredMultiplier(**{"signal": "episode_cost", "cost_limit": 25.0, **kwargs})


@pytest.mark.parametrize("signal", ["episode_risk", "pid_risk"])
def test_a_risk_signal_needs_a_preset_with_a_risk_level_and_a_measured_signal_needs_d(signal):
    refusal = f"{signal}' does not apply to 'sac_lag': {signal} reads the preset's risk level on the episode costs"
    with pytest.raises(ValueError, match=refusal):
        make_loss("sac_lag", dual_signal=signal, cost_limit=25.0)
    with pytest.raises(ValueError, match="needs cost_limit, the episodic limit D"):
        make_loss("sac_lag", dual_signal="episode_cost", cost_limit=None)


def test_in_the_loss_lambda_is_the_actors_coefficient_and_divides_its_loss():
    batch = make_batch()
    plain = make_loss("sac_lag", dual_signal="episode_cost", cost_limit=25.0)
    normalized = make_loss("sac_lag", dual_signal="episode_cost", cost_limit=25.0, normalize_actor=True)
    for loss in (plain, normalized):
        with torch.no_grad():
            loss.constraint.measured.raw.fill_(3.0)
        collected = batch.clone().set(("next", "episode_cost"), torch.full((32, 1), 40.0))
        collected.set(("next", "done"), torch.arange(32).reshape(32, 1) % 3 == 0)  # 11 episodes end: the last 10 kept
        loss.observe_episodes(collected, frames=32)
    torch.manual_seed(0)
    out = plain(batch.clone())
    torch.manual_seed(0)
    divided = normalized(batch.clone())
    assert out["actor_risk_weight"].item() == 3.0 and plain.constraint.kappa().item() == 3.0
    torch.testing.assert_close(divided["loss_actor"], out["loss_actor"] / 4)
    # The dual term steps lambda alone, on the measured violation: J_C = 40 against D = 25.
    (gradient,) = torch.autograd.grad(out["loss_lagrange"], plain.constraint.measured.raw)
    assert gradient.item() == pytest.approx(-15.0)
    assert set(plain.constraint.dual_parameters()) == {plain.constraint.measured.raw}
    logged = plain.diagnostics(batch)
    assert logged["measured_cost"].item() == 40.0 and logged["measured_episodes"].item() == 10
    assert logged["lambda"].item() == 3.0 and "risk" in logged.keys()  # both views, side by side


def set_lambda(measured, value):
    with torch.no_grad():
        (measured.raw if "raw" in dict(measured.named_parameters()) else measured.value).fill_(value)  # Adam / PID


@pytest.mark.parametrize("signal", ["episode_risk", "pid_risk"])
def test_with_a_statewise_dual_the_coefficient_is_lambda_plus_kappa_s(signal):
    loss = make_loss("gmm_ssac_measured", cost_limit=1.0, dual_warmup=0, dual_signal=signal)
    batch = make_batch()
    set_lambda(loss.constraint.measured, 2.0)
    with torch.no_grad():
        loss.constraint.lagrange.network[-1].weight.normal_()  # kappa(s) different per state
    observation = batch.get("observation")
    kappa = loss.constraint.kappa(observation)
    coefficient = loss.constraint.actor_risk_weight(torch.zeros(32), observation)
    torch.testing.assert_close(coefficient, 2.0 + kappa)
    assert kappa.std() > 0  # the critic's multiplier still differs from state to state
    parameters = set(loss.constraint.dual_parameters())
    assert parameters >= set(loss.constraint.lagrange.parameters())  # kappa(s) still learns
    assert parameters - set(loss.constraint.lagrange.parameters()) == set(loss.constraint.measured.parameters())


def test_lambdas_share_follows_the_expected_cost_where_the_bound_at_d_is_flat():
    # A critic that reads every action below d (it under-reads the realized cost): the CVaR bound at d has no
    # slope in the action, so a lambda on the measured episodes needs a direction of its own, the expected cost.
    loss = make_loss("gmm_ssac_measured", cost_limit=1.0, dual_warmup=0)
    constraint = loss.constraint
    assert type(constraint.measured_risk).__name__ == "Expectation"
    set_lambda(constraint.measured, 2.0)
    observation = make_batch().get("observation")[:4]
    action = torch.linspace(-0.5, 0.5, 4, dtype=torch.float64, requires_grad=True)
    d = constraint.threshold
    loc = torch.stack([0.1 * d * (1 + action), 0.2 * d * (1 + action)], -1)  # grows with the action
    scale = torch.full_like(loc, 1e-3 * d)
    weight = torch.tensor([[0.7, 0.3]], dtype=torch.float64).expand(4, 2)
    penalty, coefficient, risk_policy = constraint.actor_penalty((loc, scale, weight), torch.zeros(4), observation)
    kappa = constraint.kappa(observation).double()
    mean = (weight * loc).sum(-1)
    torch.testing.assert_close(penalty, 2.0 * mean + kappa * risk_policy, rtol=1e-12, atol=0)
    torch.testing.assert_close(coefficient.double(), 2.0 + kappa)
    (bound_slope,) = torch.autograd.grad(risk_policy.sum(), action, retain_graph=True)
    (slope,) = torch.autograd.grad(penalty.sum(), action)
    assert bound_slope.abs().max() == 0  # the bound at d: no mass above d, no direction
    torch.testing.assert_close(slope, 2.0 * (0.7 * 0.1 + 0.3 * 0.2) * d * torch.ones(4, dtype=torch.float64))
    # Inside the loss, one backward through every term (lambda's clamp happens in place between the reads).
    out = loss(make_batch())
    sum(value for key, value in out.items() if key.startswith("loss_")).backward()


@pytest.mark.parametrize(("statewise_threshold", "held_to"), [("per_step", 2.5), ("cost_limit", 25.0)])
def test_kappa_s_holds_each_states_risk_to_the_statewise_threshold(statewise_threshold, held_to):
    # A burst of cost inside D reads above d: per_step raises kappa(s) there, cost_limit (D) lowers it.
    loss = make_loss(
        "gmm_ssac_measured", threshold=2.5, cost_limit=25.0, dual_warmup=0, statewise_threshold=statewise_threshold
    )
    constraint = loss.constraint
    assert constraint.threshold == held_to
    assert constraint.risk.value.excess_over == held_to and constraint.risk.direction.threshold == held_to
    observation = make_batch().get("observation")[:8]
    risk = torch.full((8,), 10.0)  # between d = 2.5 and D = 25
    kappa_net = constraint.lagrange.network[-1].bias
    constraint.lagrange.train()
    constraint.lagrange.steps.fill_(1)
    (gradient,) = torch.autograd.grad(constraint.dual_loss(risk, constraint.threshold, observation), kappa_net)
    # Descent on f(s) (d - Risk): f rises where Risk > threshold, falls where below.
    assert gradient.item() == pytest.approx(held_to - 10.0)


def test_a_statewise_threshold_at_the_cost_limit_needs_a_statewise_dual_and_the_cost_limit():
    with pytest.raises(ValueError, match="statewise_threshold='cost_limit' is the threshold of a state-wise"):
        make_loss("gmm_ssac", statewise_threshold="cost_limit")
    with pytest.raises(ValueError, match="statewise_threshold='cost_limit' holds every state's risk"):
        make_loss("gmm_ssac_plus", statewise_threshold="cost_limit", cost_limit=None)


def test_measured_actor_risk_is_refused_where_no_measured_lambda_sits_beside_kappa_s():
    with pytest.raises(ValueError, match="measured_risk steers a measured lambda's share"):
        make_loss("gmm_ssac_plus", cost_limit=1.0, measured_actor_risk="expectation")
    with pytest.raises(ValueError, match="measured_risk steers a measured lambda's share"):
        make_loss("sac_pid", cost_limit=25.0, measured_actor_risk="expectation")


@pytest.mark.parametrize(
    ("algorithm", "options", "clamped"),
    [
        ("sac_lag", {}, False),  # the paper's critic dual: unclamped, as the official code
        ("sac_lag", {"dual_signal": "episode_cost"}, True),
        ("sac_pid", {}, True),
        ("sac_pid", {"nonnegative_target": False}, False),  # the user's value wins
        ("cal", {"dual_signal": "pid"}, True),
        ("wcsac", {"dual_signal": "episode_risk"}, True),
    ],
)
def test_a_measured_multiplier_clamps_the_td_cost_critics_bootstrap_at_0(algorithm, options, clamped):
    from tensordict import TensorDict

    critic = make_loss(algorithm, cost_limit=25.0, **options).constraint.cost_critic
    assert critic.nonnegative_target is clamped
    keys = critic.out_keys
    members = (critic.num_members,) if critic.num_members > 1 else ()
    value = torch.tensor([-50.0, -0.5, 0.0, 3.0]).reshape(4, 1).expand(*members, 4, 1)
    bootstrap = TensorDict({key: value if i == 0 else value.abs() + 1 for i, key in enumerate(keys)}, [])
    cost = torch.tensor([[1.0], [0.0], [2.0], [1.0]])
    (target, *_) = critic.regression_target(bootstrap, bootstrap, cost, torch.zeros(4, 1, dtype=torch.bool), 0.5)
    read = value.squeeze(-1).movedim(0, -1) if members else value  # an ensemble's [E, 4, 1] as [4, E]
    torch.testing.assert_close(target, cost + 0.5 * (read.clamp_min(0) if clamped else read))
    if clamped:
        assert (target >= 0).all()  # c + gamma max(Q_c', 0) >= c >= 0


def test_nonnegative_target_is_refused_for_a_gmm_critic():
    from torchrl_scvar.objectives import ALGORITHMS
    from torchrl_scvar.objectives.options import ignored_by_preset

    reason = ignored_by_preset("nonnegative_target", ALGORITHMS["gmm_ssac"], "batch", "critic")
    assert reason is not None and "loss.nonnegative_loc" in reason
    assert ignored_by_preset("nonnegative_target", ALGORITHMS["sac_pid"], "batch", "pid") is None


def critic_at_the_policy_after_training(nonnegative_target, updates=800):
    """sac_pid's cost critic at the policy's actions after ``updates`` steps on a replay batch without any cost (the
    true cost-to-go is 0), lambda held at 100 as after a long violation."""
    from torchrl.objectives import SoftUpdate

    torch.set_num_threads(1)
    loss = make_loss("sac_pid", nonnegative_target=nonnegative_target)
    with torch.no_grad():
        loss.constraint.measured.value.fill_(100.0)
    batch = make_batch(batch=64, cost_scale=0.0)
    optimizer = torch.optim.Adam(loss.parameters(), lr=3e-3)
    updater = SoftUpdate(loss, tau=0.05)
    for _ in range(updates):
        out = loss(batch.clone())
        optimizer.zero_grad()
        sum(value for key, value in out.items() if key.startswith("loss_")).backward()
        optimizer.step()
        updater.step()
    return loss.diagnostics(batch)["risk"].item()


def test_the_clamp_stops_the_drift_of_a_cost_critic_that_a_large_lambda_minimises():
    # Unclamped, the actor finds where the critic dips below 0 and the bootstrap carries the dip to every pair: after
    # 800 updates, -0.17 to -399 over 12 seeds (median ~ -2, still falling); clamped, 0.004 to 0.033 over the same
    # seeds. The bound between them leaves both sides a margin on any machine's rounding.
    assert critic_at_the_policy_after_training(False) < -0.05
    assert critic_at_the_policy_after_training(True) > -0.05
