import shutil

import numpy as np
import pytest

from recipes.ppo_scvar import train as run
from tests.training.helpers import toy_config
from torchrl_scvar.objectives import PPO_ALGORITHMS
from torchrl_scvar.training.config import ConfigError
from torchrl_scvar.training.plot import read_scalar


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", sorted(PPO_ALGORITHMS))
def test_every_ppo_preset_trains_on_the_toy_env_with_two_workers(algorithm, tmp_path):
    summary = run(
        toy_config(tmp_path / "run", f"algorithm={algorithm}", "collector.kind=multi_sync", recipe="ppo_scvar")
    )
    assert summary["frames"] == 256
    _, updates = read_scalar(tmp_path / "run", "train/updates")
    assert updates[-1] == 4 * 2 * 2  # 4 batches of 64 frames, 2 epochs of 2 minibatches of 32
    if PPO_ALGORITHMS[algorithm].policy_step == "penalty" and PPO_ALGORITHMS[algorithm].constrained:
        _, kappa = read_scalar(tmp_path / "run", "loss/kappa")
        assert (kappa >= 0).all()


@pytest.mark.parametrize("algorithm", ["cppo", "cvar_cpo", "sdac", "sdpo", "srcpo"])
def test_the_srcpo_repositorys_baselines_train_on_the_toy_env(algorithm, tmp_path):
    # d = 0: every batch violates, so CPPO's and CVaR-CPO's lambda grows batch by batch, SDAC and SRCPO take
    # recovery steps and SDPO steps down its critic's CVaR.
    summary = run(toy_config(tmp_path / "run", f"algorithm={algorithm}", "threshold=0.0", recipe="ppo_scvar"))
    assert summary["frames"] == 256
    if algorithm in ("cppo", "cvar_cpo"):
        _, lagrange = read_scalar(tmp_path / "run", "loss/lambda")
        _, risk = read_scalar(tmp_path / "run", "loss/risk")
        assert (risk > 0).all() and (np.diff(lagrange) > 0).all()
    elif algorithm in ("sdac", "srcpo"):
        _, recovery = read_scalar(tmp_path / "run", "loss/recovery")
        _, kl = read_scalar(tmp_path / "run", "loss/kl")
        assert (recovery == 1).all() and (kl <= 1.5e-3).all()
        if algorithm == "srcpo":  # beta's range is [0, d]: 0 here
            _, beta = read_scalar(tmp_path / "run", "loss/beta_mean_1")
            assert (beta == 0).all()
    else:
        _, violated = read_scalar(tmp_path / "run", "loss/violated")
        _, risk = read_scalar(tmp_path / "run", "loss/risk")
        assert (violated == 1).all() and np.isfinite(risk).all()


@pytest.mark.parametrize("algorithm", ["gmm_sppo", "srcpo"])  # SRCPO's checkpoint holds beta, its law and its Adam
def test_ppo_resumes_from_its_last_checkpoint(tmp_path, algorithm):
    run_dir = tmp_path / "run"
    run(toy_config(run_dir, f"algorithm={algorithm}", recipe="ppo_scvar"))
    # As if the run had died after its checkpoint at 128 frames.
    shutil.rmtree(run_dir / "checkpoints" / f"{256:012d}")
    (run_dir / "checkpoints" / "latest").write_text(f"{128:012d}")
    summary = run(toy_config(run_dir, f"resume={run_dir}", recipe="ppo_scvar"), [f"resume={run_dir}"])
    assert summary["frames"] == 256
    frames, updates = read_scalar(run_dir, "train/updates")
    assert frames.tolist() == [64, 128, 192, 256] and np.all(np.diff(updates) == 4)


def test_ppo_recipe_rejects_sac_presets(tmp_path):
    with pytest.raises(ConfigError, match="algorithm='gmm_ssac' is a preset of recipes/sac_scvar.py: run it there"):
        run(toy_config(tmp_path / "run", "algorithm=gmm_ssac", recipe="ppo_scvar"))


def test_ppo_recipe_rejects_a_misspelt_dual_signal_before_any_directory_is_made(tmp_path):
    with pytest.raises(
        ConfigError, match="loss.dual_signal='state' is not one of \\['episode_cost', 'initial', 'states'\\]"
    ):
        run(toy_config(tmp_path / "run", "loss.dual_signal=state", recipe="ppo_scvar"))
    assert not (tmp_path / "run").exists()


def test_gmm_sppo_trains_with_a_statewise_dual(tmp_path):
    run(toy_config(tmp_path / "run", "algorithm=gmm_sppo", "loss.dual=statewise", recipe="ppo_scvar"))
    _, kappa_max = read_scalar(tmp_path / "run", "loss/kappa_max")
    assert len(kappa_max) and (kappa_max >= 0).all()


def test_a_statewise_dual_with_another_signal_is_refused_before_any_directory_is_made(tmp_path):
    with pytest.raises(ConfigError, match="loss.dual=statewise needs loss.dual_signal=states"):
        run(toy_config(tmp_path / "run", "loss.dual=statewise", "loss.dual_signal=initial", recipe="ppo_scvar"))
    assert not (tmp_path / "run").exists()


def test_a_stop_during_the_last_batchs_epochs_collects_that_batch_again_on_resume(tmp_path, monkeypatch):
    import os
    import signal

    from torchrl_scvar.objectives import SafePPOLoss

    calls, forward = [], SafePPOLoss.forward

    def forward_then_stop(self, batch):
        calls.append(1)
        if len(calls) == 14:  # in the last batch's epochs (updates 13-16)
            os.kill(os.getpid(), signal.SIGINT)
        return forward(self, batch)

    monkeypatch.setattr(SafePPOLoss, "forward", forward_then_stop)
    run_dir = tmp_path / "run"
    summary = run(toy_config(run_dir, "algorithm=ppo_lag", recipe="ppo_scvar"))
    assert summary["frames"] == 192 and summary["interrupted"] == 1.0  # the cut batch is not counted
    monkeypatch.undo()
    summary = run(toy_config(run_dir, f"resume={run_dir}", recipe="ppo_scvar"), [f"resume={run_dir}"])
    assert summary["frames"] == 256 and summary["interrupted"] == 0.0
    assert read_scalar(run_dir, "train/updates")[0].tolist() == [64, 128, 192, 256]


@pytest.mark.parametrize(
    "overrides, expected",
    [
        (["algorithm=cppo", "loss.dual_signal=initial"], "loss.dual_signal: no effect for algorithm=cppo (its policy"),
        (["algorithm=cppo", "optim.lr.cost_critic=0.001"], "optim.lr.cost_critic: no effect for algorithm=cppo"),
        (["algorithm=sdpo", "loss.dual=statewise"], "loss.dual: no effect for algorithm=sdpo"),
        (["algorithm=sdpo", "loss.num_components=8"], "loss.num_components: no effect for algorithm=sdpo"),
        (["algorithm=cvar_cpo", "loss.dual_signal=episode_cost"], "loss.dual_signal: no effect for algorithm=cvar_cpo"),
        (["algorithm=sdac", "loss.clip_epsilon=0.1"], "loss.clip_epsilon: no effect for algorithm=sdac (its policy"),
        (["algorithm=cppo", "loss.alpha=1.5"], "loss.alpha=1.5 must be"),
        (["algorithm=srcpo", "loss.entropy_coeff=0.01"], "loss.entropy_coeff: no effect for algorithm=srcpo (its"),
        (["algorithm=srcpo", "loss.alpha=1.0"], "loss.alpha=1.0 must be in (0, 1) for srcpo"),
    ],
)
def test_options_the_srcpo_baselines_do_not_read_are_refused_before_work(tmp_path, overrides, expected):
    with pytest.raises(ConfigError) as error:
        run(toy_config(tmp_path / "run", *overrides, recipe="ppo_scvar"), overrides)
    assert expected in str(error.value)
    assert not (tmp_path / "run").exists()


def test_the_srcpo_baselines_read_their_tail_level():
    from torchrl_scvar.training.config import ignored_option

    config = {"loss": {"dual": None, "dual_signal": "states"}}
    for name in ("cppo", "cvar_cpo", "sdac", "sdpo", "srcpo"):
        assert ignored_option("loss.alpha", name, PPO_ALGORITHMS[name], config) is None
