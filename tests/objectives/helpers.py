"""Small networks and batches for the loss tests."""

from dataclasses import fields

import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_scvar.modules import make_actor, make_qvalue
from torchrl_scvar.objectives import ConstraintOptions, make_safe_sac_loss

OBSERVATION_DIM, ACTION_DIM, BATCH = 5, 2, 32
ACTION_SPEC = Bounded(-torch.ones(ACTION_DIM), torch.ones(ACTION_DIM), (ACTION_DIM,))


def make_batch(batch=BATCH, cost_scale=1.0, terminated=None, seed=0):
    generator = torch.Generator().manual_seed(seed)
    done = torch.zeros(batch, 1, dtype=torch.bool) if terminated is None else terminated
    return TensorDict(
        {
            "observation": torch.randn(batch, OBSERVATION_DIM, generator=generator),
            "action": torch.rand(batch, ACTION_DIM, generator=generator) * 2 - 1,
            "next": {
                "observation": torch.randn(batch, OBSERVATION_DIM, generator=generator),
                "reward": torch.randn(batch, 1, generator=generator),
                "cost": torch.rand(batch, 1, generator=generator) * cost_scale,
                "done": done.clone(),
                "terminated": done.clone(),
            },
        },
        [batch],
    )


def make_networks(hidden=(16, 16), risk_level_head=False, seed=0):
    torch.manual_seed(seed)
    actor = make_actor(OBSERVATION_DIM, ACTION_SPEC, hidden, risk_level_head=risk_level_head)
    qvalue = make_qvalue(OBSERVATION_DIM, ACTION_DIM, hidden)
    return actor, qvalue


def split_options(kwargs):
    """``(ConstraintOptions of the option keywords, the other keywords)``."""
    names = {field.name for field in fields(ConstraintOptions)}
    options = ConstraintOptions(**{key: value for key, value in kwargs.items() if key in names})
    return options, {key: value for key, value in kwargs.items() if key not in names}


def make_loss(algorithm, hidden=(16, 16), threshold=1.0, seed=0, **kwargs):
    from torchrl_scvar.objectives import ALGORITHMS

    actor, qvalue = make_networks(hidden, ALGORITHMS[algorithm].adaptive_risk_level, seed)
    # The batches cost up to 1 per step (make_batch): discounted returns in (0, 100) at gamma 0.99.
    options, rest = split_options({"num_samples": 64, "hidden": hidden, "loc_range": (0.0, 100.0), **kwargs})
    return make_safe_sac_loss(
        algorithm,
        actor,
        qvalue,
        observation_dim=OBSERVATION_DIM,
        action_dim=ACTION_DIM,
        threshold=threshold,
        options=options,
        **{"cost_limit": 25.0, **rest},  # D, for the presets whose multiplier reads measured episode costs
    )
