import pytest
from PIL import Image

from recipes.sac_scvar import train as run
from tests.training.helpers import toy_config
from torchrl_scvar.training.plot import main as plot_main


def test_plots_are_written_as_images(tmp_path):
    runs = []
    for algorithm, seed in (("gmm_ssac", 0), ("gmm_ssac", 1), ("sac_lag", 0)):
        run_dir = tmp_path / f"{algorithm}-{seed}"
        run(toy_config(run_dir, f"algorithm={algorithm}", f"seed={seed}"))
        runs.append(run_dir)
    paths = plot_main([*map(str, runs), "--out", str(tmp_path / "plots"), "--pairs", "3"])
    names = sorted(path.name for path in paths)
    assert names == [
        "cost_distributions_gmm_ssac-0.png",
        "cost_distributions_gmm_ssac-1.png",
        "curves.png",
        "training_cost_phases.png",
    ]
    for path in paths:
        with Image.open(path) as image:
            assert image.format == "PNG" and image.width > 300 and image.height > 200


def test_plot_refuses_a_directory_that_is_not_a_run(tmp_path):
    with pytest.raises(SystemExit):
        plot_main([str(tmp_path)])
