import pytest
from omegaconf import OmegaConf
from PIL import Image

from recipes.ppo_scvar import train as train_ppo
from recipes.sac_scvar import train
from tests.training.helpers import toy_config
from torchrl_scvar.training.plot import main as plot_main


def test_plots_are_written_as_images_one_panel_row_per_env_with_a_colour_per_row(tmp_path, monkeypatch):
    from torchrl_scvar.training import plot

    colours, write = {}, plot.save_figure

    def record_colours(figure, path):
        for axis in figure.axes:
            for line in axis.get_lines():
                colours.setdefault((path.name, line.get_label()), set()).add(line.get_color())
        return write(figure, path)

    monkeypatch.setattr(plot, "save_figure", record_colours)
    runs = []
    # Plain SAC logs no dual: dual.png leaves its row out, and must not shift the other rows' colours.
    for algorithm, seed in (("gmm_ssac", 0), ("gmm_ssac", 1), ("sac", 0), ("sac_lag", 0)):
        run_dir = tmp_path / f"{algorithm}-{seed}"
        train(toy_config(run_dir, f"algorithm={algorithm}", f"seed={seed}"))
        runs.append(run_dir)
    # A PPO run, and a run on another env with a single evaluation.
    train_ppo(toy_config(tmp_path / "gmm_sppo-0", "algorithm=gmm_sppo", recipe="ppo_scvar"))
    hopper = ["env=HopperVelocity", "collector.num_envs=4", "eval.episodes=1", "eval.interval_frames=256"]
    train(toy_config(tmp_path / "hopper-0", "algorithm=sac_lag", *hopper))
    runs += [tmp_path / "gmm_sppo-0", tmp_path / "hopper-0"]
    paths = plot_main([*map(str, runs), "--out", str(tmp_path / "plots"), "--pairs", "3"])
    names = sorted(path.name for path in paths)
    assert names == [
        "cost_distributions_gmm_ssac-0.png",
        "cost_distributions_gmm_ssac-1.png",
        "curves.png",
        "dual.png",
        "training_cost_phases.png",
    ]
    for path in paths:
        with Image.open(path) as image:
            assert image.format == "PNG" and image.width > 300 and image.height > 200
    with Image.open(tmp_path / "plots" / "curves.png") as one_row_per_env:
        assert one_row_per_env.height > 1.5 * one_row_per_env.width * 3.8 / 11
    # sac_lag is the fourth row on RiskToy and the only one on HopperVelocity: one colour in both rows of panels.
    for figure in ("curves.png", "dual.png"):
        assert len(colours[figure, "sac_lag (1 seed)"]) == 1
        assert colours[figure, "sac_lag (1 seed)"] != colours[figure, "gmm_ssac (2 seeds)"]
    assert ("dual.png", "sac (1 seed)") not in colours and ("curves.png", "sac (1 seed)") in colours
    in_dual = [label for figure, label in colours if figure == "dual.png" and label.endswith(("seed)", "seeds)"))]
    assert len(in_dual) >= 3
    for label in in_dual:
        assert colours["dual.png", label] == colours["curves.png", label], label


def test_plot_refuses_a_directory_that_is_not_a_run(tmp_path):
    with pytest.raises(SystemExit):
        plot_main([str(tmp_path)])


def test_the_pairs_are_distinct_even_when_the_first_copy_has_not_finished_its_episode():
    import torch
    from tensordict import TensorDict

    from torchrl_scvar.training.plot import pairs_along_episode

    # Two copies, 10 steps; the second copy's episode ended (the rollout stopped), the first copy's had not.
    done = torch.zeros(2, 10, 1, dtype=torch.bool)
    done[1, 4] = True
    rollout = TensorDict({"step": torch.arange(10).expand(2, 10), "next": {"done": done}}, [2, 10])
    assert pairs_along_episode(rollout, 4)["step"].tolist() == [0, 3, 6, 9]
    done[0, 5] = True
    assert pairs_along_episode(rollout, 4)["step"].tolist() == [0, 2, 3, 5]


def test_seeds_are_pooled_and_risk_levels_are_not(tmp_path):
    from omegaconf import OmegaConf

    from torchrl_scvar.training.plot import _runs_by_env

    runs = [("gmm_ssac", 0.5, 0), ("gmm_ssac", 0.5, 1), ("gmm_ssac", 0.1, 0), ("sac_lag", None, 0)]
    for algorithm, alpha, seed in runs:
        run_dir = tmp_path / f"{algorithm}-{alpha}-{seed}"
        run_dir.mkdir()
        config = {"env": "HopperVelocity", "algorithm": algorithm, "seed": seed, "loss": {"alpha": alpha}}
        OmegaConf.save(OmegaConf.create(config), run_dir / "config.yaml")
    groups = _runs_by_env(sorted(tmp_path.iterdir()))["HopperVelocity"]
    assert {label: len(group) for label, group in groups.items()} == {
        "gmm_ssac-a0.1": 1,
        "gmm_ssac-a0.5": 2,
        "sac_lag": 1,
    }


def test_seeds_are_pooled_at_the_frames_all_of_them_evaluated():
    import numpy as np

    from torchrl_scvar.training.plot import pool_seeds

    resumed = (np.array([10.0, 20.0, 25.0, 30.0]), np.array([1.0, 2.0, 9.0, 3.0]))  # evaluated at its stop, 25
    uninterrupted = (np.array([10.0, 20.0, 30.0]), np.array([5.0, 6.0, 7.0]))
    frames, values = pool_seeds([resumed, uninterrupted])
    assert frames.tolist() == [10.0, 20.0, 30.0]
    assert values.tolist() == [[1.0, 2.0, 3.0], [5.0, 6.0, 7.0]]


def test_labels_count_seeds_not_runs_and_name_alpha_only_where_the_risk_has_one(tmp_path):
    from torchrl_scvar.training.plot import _runs_by_env, _with_seeds

    runs = []
    for name, overrides in {
        "a": ["algorithm=sac_lag", "loss.alpha=0.1"],
        "b": ["algorithm=wcsac", "loss.alpha=0.1"],
        "c": ["algorithm=wcsac", "loss.alpha=0.1"],
    }.items():
        run_dir = tmp_path / name
        run_dir.mkdir()
        OmegaConf.save(toy_config(tmp_path, *overrides), run_dir / "config.yaml")
        runs.append(run_dir)
    groups = _runs_by_env(runs)["RiskToy"]
    assert sorted(groups) == ["sac_lag", "wcsac-a0.1"]  # sac_lag's expectation has no tail level
    assert _with_seeds("wcsac-a0.1", [config for _, config in groups["wcsac-a0.1"]]) == "wcsac-a0.1 (2 runs of 1 seed)"


def test_the_cost_distribution_figure_names_the_presets_own_risk():
    from torchrl_scvar import MixtureCVaR, SCVaR, SteeredRisk
    from torchrl_scvar.training.plot import risk_name

    assert risk_name(SCVaR(0.5)) == "SCVaR_0.5"
    assert risk_name(SCVaR(0.1, excess_over=2.0)) == "SCVaR_0.1 + excess over d"
    steered = SteeredRisk(SCVaR(0.1, excess_over=2.0), MixtureCVaR(0.1))
    assert risk_name(steered) == "SCVaR_0.1 + excess over d (steered by mixture CVaR_0.1)"


def test_the_dual_figure_is_left_out_when_no_run_has_a_dual(tmp_path):
    from torchrl_scvar.training.plot import plot_dual

    train(toy_config(tmp_path / "sac", "algorithm=sac"))
    assert plot_dual([tmp_path / "sac"], tmp_path / "plots") is None


def test_plot_refuses_a_run_without_csv_logs_instead_of_drawing_blank_figures(tmp_path, capsys):
    (tmp_path / "run" / "logs" / "train").mkdir(parents=True)  # as a TensorBoard run leaves it
    (tmp_path / "run" / "config.yaml").write_text("algorithm: sac_lag\nenv: RiskToy\n")
    with pytest.raises(SystemExit):
        plot_main([str(tmp_path / "run"), "--out", str(tmp_path / "plots")])
    assert "has no CSV logs (logs/train/scalars)" in capsys.readouterr().err
    assert not (tmp_path / "plots").exists()
