"""The toy demo writes its results to its run directory, and into docs/ only when asked."""

import benchmarks.toy_demo as toy_demo


def test_the_toy_demo_leaves_the_tracked_docs_alone_by_default(tmp_path, monkeypatch):
    docs = tmp_path / "repo" / "docs"
    docs.mkdir(parents=True)
    monkeypatch.setattr(toy_demo, "ROOT", tmp_path / "repo")
    monkeypatch.setattr(toy_demo, "VARIANTS", (("gmm_ssac", "gmm_ssac", ("network.hidden_size=16",)),))
    out = tmp_path / "demo"
    toy_demo.main(["--seeds", "1", "--frames", "1024", "--out", str(out)])
    assert (out / "toy_demo.md").is_file() and (out / "images" / "toy_demo_curves.png").is_file()
    assert not any(docs.iterdir())
    toy_demo.main(["--seeds", "1", "--frames", "1024", "--out", str(out), "--reuse", "--docs"])
    assert (docs / "toy_demo.md").read_text() == (out / "toy_demo.md").read_text()
