"""The cost critic's bootstrap, checked through the loss with linear networks whose outputs are known in closed
form: it reads the *target* network, at the *policy's* next action a' ~ pi(s'), and a GMM target moves towards the
target mixture's Bellman image."""

import torch

from tests.objectives.helpers import ACTION_DIM, OBSERVATION_DIM, make_batch, make_loss

GAMMA = 0.99


def near_deterministic_actor(loss, action=1.0):
    """The actor's (linear) output layer set so that a ~ pi(.|s) is ``action`` in every dimension, up to 1e-3."""
    head = ("module", "0", "module", "trunk", "head")
    params = loss.actor_network_params
    with torch.no_grad():
        params[(*head, "weight")].zero_()
        bias = params[(*head, "bias")]
        bias[:ACTION_DIM] = torch.atanh(torch.tensor(action * (1 - 1e-4)))
        bias[ACTION_DIM:] = -30.0  # the scale at its floor


def test_the_scalar_cost_critic_bootstraps_from_the_target_network_at_the_policy_next_action():
    loss = make_loss("sac_lag", hidden=(), fixed_lagrange=True)
    near_deterministic_actor(loss, 1.0)
    online, target = loss.cost_critic_network_params, loss.target_cost_critic_network_params
    with torch.no_grad():
        # Online critic: 0 everywhere. Target critic: the sum of the action's entries, blind to the observation.
        online["module", "head", "weight"].zero_()
        online["module", "head", "bias"].zero_()
        target["module", "head", "weight"].zero_()
        target["module", "head", "weight"][0, OBSERVATION_DIM:] = 1.0
        target["module", "head", "bias"].zero_()
    batch = make_batch()
    batch.set("action", -torch.ones_like(batch["action"]))  # the batch's own actions: a' must not be these
    out = loss(batch)
    # Q_c(s, a) = 0 and Q_c'(s', a') = sum(a') = ACTION_DIM at the policy's a' = (1, ..., 1).
    expected = 0.5 * (batch["next", "cost"] + GAMMA * ACTION_DIM).square().mean()
    torch.testing.assert_close(out["loss_cost_critic"], expected, rtol=1e-3, atol=1e-4)


def test_the_gmm_target_moves_towards_the_target_mixture_bellman_image():
    loss = make_loss("gmm_ssac", hidden=(), num_samples=4000)
    head_bias = ("module", "head", "linear", "bias")
    num_components = loss.constraint.cost_critic.num_components
    with torch.no_grad():
        loss.target_cost_critic_network_params[head_bias][:num_components] += 50.0  # every target location + 50
    batch = make_batch()
    batch.set(("next", "action"), batch["action"])
    prediction = loss.cost_critic_prediction(batch)
    target_loc, target_scale, target_weight = loss.cost_critic_target(batch, prediction)
    current_mean = (prediction["cost_loc"] * prediction["cost_weight"]).sum(-1)
    next_mixture = loss._cost_critic_output(batch["next"], loss.target_cost_critic_network_params)
    next_mean = (next_mixture["cost_loc"] * next_mixture["cost_weight"]).sum(-1)
    blend = loss.constraint.cost_critic.blend
    # One EM step keeps the pooled samples' mean: (1 - beta) of them from the current mixture, beta Bellman samples
    # c + gamma x' of the target mixture at (s', a').
    expected = (1 - blend) * current_mean + blend * (batch["next", "cost"].squeeze(-1) + GAMMA * next_mean)
    mean = (target_loc * target_weight).sum(-1)
    torch.testing.assert_close(mean.mean(), expected.mean(), rtol=0.01, atol=0.0)
    assert (mean - current_mean).mean() > 20  # the + 50 of the target mixture shows


def test_the_cost_critic_bootstraps_at_the_next_action_sac_drew_for_its_own_target(monkeypatch):
    import torchrl.objectives.sac as torchrl_sac

    import torchrl_scvar.objectives.safe_sac as safe_sac

    draws = []
    real = torchrl_sac.compute_rsample_log_prob

    def counting(distribution):
        draws.append(1)
        return real(distribution)

    monkeypatch.setattr(torchrl_sac, "compute_rsample_log_prob", counting)
    monkeypatch.setattr(safe_sac, "compute_rsample_log_prob", counting)
    loss = make_loss("sac_lag")
    loss(make_batch())
    assert len(draws) == 2  # a' for SAC's target (reused by the cost critic) and a ~ pi(s) for the actor
