"""Every Python snippet of the README and docs/ runs as written (from the repository root)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SNIPPETS = [
    pytest.param(block, id=f"{page.name}:{index}")
    for page in PAGES
    for index, block in enumerate(re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S))
]


def test_the_docs_have_snippets():
    assert len(SNIPPETS) >= 2


@pytest.mark.parametrize("snippet", SNIPPETS)
def test_each_snippet_runs_as_written(snippet, monkeypatch):
    monkeypatch.chdir(ROOT)
    exec(compile(snippet, "<snippet>", "exec"), {})


@pytest.mark.parametrize("page", PAGES + [ROOT / "CONTRIBUTING.md"], ids=lambda page: page.name)
def test_every_relative_link_resolves_inside_the_repository(page):
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
        if target.startswith(("http://", "https://")):
            continue
        resolved = (page.parent / target).resolve()
        assert resolved.exists() and ROOT in resolved.parents, f"{page.name}: {target}"


def test_the_spread_toys_optima_quoted_in_its_docstring_and_docs_envs_are_the_computed_ones():
    """One set of numbers in two places (the env's docstring and docs/envs.md): both must be what the code gives."""
    from experiments.toy_demo import ALPHA
    from torchrl_scvar.envs import spread_toy
    from torchrl_scvar.objectives import discounted_threshold

    threshold = discounted_threshold(4.5, 0.99, 100)
    speeds = [f"{spread_toy.optimal_speed(risk, threshold, alpha=ALPHA):.3f}" for risk in spread_toy.RISKS[:3]]
    envs = (ROOT / "docs" / "envs.md").read_text()
    table = re.findall(r"^(?:expectation|Gaussian CVaR_\S+|true CVaR_\S+)\s+(\S+)$", spread_toy.__doc__, flags=re.M)
    assert table == speeds
    assert f"d = {threshold:.3f} and alpha = {ALPHA:g}" in " ".join(envs.split())
    for speed in speeds:
        assert speed in envs


def _modules_with_examples():
    import importlib

    names = []
    for path in sorted((ROOT / "torchrl_scvar").rglob("*.py")):
        if "Examples:" in path.read_text():
            names.append(".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"))
    return [importlib.import_module(name) for name in names]


@pytest.mark.parametrize("module", _modules_with_examples(), ids=lambda module: module.__name__)
def test_every_examples_block_of_the_library_runs_as_written(module):
    import doctest

    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.attempted > 0 and result.failed == 0, result
