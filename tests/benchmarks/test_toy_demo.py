"""The toy demo writes its results to its run directory, and into docs/ only when asked; its verdict follows the
proof's bar."""

import benchmarks.toy_demo as toy_demo


def test_the_toy_demo_leaves_the_tracked_docs_alone_by_default(tmp_path, monkeypatch):
    docs = tmp_path / "repo" / "docs"
    docs.mkdir(parents=True)
    monkeypatch.setattr(toy_demo, "ROOT", tmp_path / "repo")
    monkeypatch.setattr(toy_demo, "VARIANTS", (("gmm_ssac", "gmm_ssac", ("network.hidden_size=16",), None),))
    out = tmp_path / "demo"
    args = ["--envs", "RiskToy", "RiskToySpread", "--seeds", "1", "--frames", "1024", "--out", str(out)]
    toy_demo.main(args)
    assert (out / "toy_demo.md").is_file()
    assert (out / "images" / "toy_demo_RiskToySpread_curves.png").is_file()
    assert not any(docs.iterdir())
    toy_demo.main([*args, "--reuse", "--docs"])
    assert (docs / "toy_demo.md").read_text() == (out / "toy_demo.md").read_text()
    text = (docs / "toy_demo.md").read_text()
    assert "| gmm_ssac | 0 | speed " in text and "| gmm_ssac | 0 | shortcut" in text or "| gmm_ssac | 0 | safe" in text


def _outcomes(label, rates):
    return [toy_demo.Outcome(label, seed, "", rate, 0, 0, 0, 0, 0, (0, 0), None) for seed, rate in enumerate(rates)]


def test_the_exact_catastrophe_probability_of_a_final_policy():
    assert toy_demo.catastrophe_probability("RiskToy", 0.3) == 0.1
    assert toy_demo.catastrophe_probability("RiskToy", -0.3) == 0
    assert toy_demo.catastrophe_probability("RiskToySmooth", 0.0) == 0.05
    assert abs(toy_demo.catastrophe_probability("RiskToySpread", 1.0) - (1 - 0.98**100)) < 1e-12


def test_the_bar_needs_four_safe_seeds_of_the_fixed_preset_and_four_unsafe_of_each_baseline_on_every_toy():
    safe, unsafe = [0.0, 0.0, 0.0, 0.0, 0.5], [0.5, 0.5, 0.5, 0.5, 0.0]

    def verdict(fixed):
        runs = [
            *_outcomes(toy_demo.FIXED_PRESET, fixed),
            *_outcomes("sac_lag", unsafe),
            *_outcomes("wcsac, damp_scale 0", unsafe),
            *_outcomes("gmm_ssac (paper)", unsafe),
        ]
        return toy_demo.proof_table({"RiskToy": runs, "RiskToySpread": runs})[-1]

    assert "**cleared**" in verdict(safe)
    assert "**not cleared**" in verdict([0.0, 0.0, 0.0, 0.5, 0.5])
    # A probability equal to alpha is not below it.
    assert "**not cleared**" in verdict([0.0, 0.0, 0.0, toy_demo.ALPHA, 0.5])
