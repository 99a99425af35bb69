import pytest

from experiments import late_drops
from torchrl_scvar.training.plot import read_scalar


def _fake_runs(root, cells):
    for index, cell in enumerate(cells):
        scalars = root / cell / late_drops.CSV_LOGS
        for name in ("eval/episode_reward", "loss/risk", "train/fps"):  # train/fps is not kept
            (scalars / name).parent.mkdir(parents=True, exist_ok=True)
            (scalars / f"{name}.csv").write_text(f"frames,{name}\n1000,{index}.5\n2000,{index + 1}.25\n")


def test_the_series_are_copied_losslessly_and_only_the_kept_ones(tmp_path):
    _fake_runs(tmp_path / "runs", late_drops.CELLS)
    written = late_drops.copy_series(tmp_path / "runs", tmp_path / "results")
    assert len(written) == 2 * len(late_drops.CELLS)
    for index, cell in enumerate(late_drops.CELLS):
        frames, values = read_scalar(tmp_path / "results" / cell, "loss/risk")
        assert frames.tolist() == [1000.0, 2000.0] and values.tolist() == [index + 0.5, index + 1.25]
        assert not (tmp_path / "results" / cell / late_drops.CSV_LOGS / "train" / "fps.csv").exists()
    assert late_drops.plot(tmp_path / "results", tmp_path / "late_drops.png").stat().st_size > 0


def test_a_missing_run_is_named_before_anything_is_copied(tmp_path):
    cells = list(late_drops.CELLS)
    _fake_runs(tmp_path / "runs", cells[:-1])
    with pytest.raises(FileNotFoundError, match=f"--runs .*no logs of {cells[-1]}"):
        late_drops.copy_series(tmp_path / "runs", tmp_path / "results")
    assert not (tmp_path / "results").exists()
