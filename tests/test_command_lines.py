"""Every command-line tool explains itself: its whole docstring in ``--help``, a help line for every argument."""

import argparse
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOLS = [
    "torchrl_scvar.training.plot",
    "torchrl_scvar.training.export",
    *sorted(
        f"{folder}.{path.stem}"
        for folder in ("benchmarks", "experiments")
        for path in (ROOT / folder).glob("*.py")
        if "def main(" in path.read_text()
    ),
]


class _Parsed(Exception):
    def __init__(self, parser):
        self.parser = parser


@pytest.mark.parametrize("name", TOOLS)
def test_a_tool_shows_its_whole_docstring_and_helps_every_argument(name, monkeypatch):
    module = importlib.import_module(name)
    if not hasattr(module, "main"):
        pytest.skip("a library module")

    def capture(parser, *args, **kwargs):
        raise _Parsed(parser)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", capture)
    monkeypatch.setattr(sys, "argv", [name])
    with pytest.raises(_Parsed) as parsed:
        module.main()
    parser = parsed.value.parser
    assert parser.description == module.__doc__.strip()
    missing = [action.dest for action in parser._actions if not action.help]
    assert not missing, f"{name}: no help for {missing}"


@pytest.mark.parametrize("recipe", ["sac_scvar", "ppo_scvar"])
def test_a_recipes_help_shows_its_docstring_and_the_commented_configuration(recipe):
    result = subprocess.run(
        [sys.executable, f"recipes/{recipe}.py", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(importlib.import_module(f"recipes.{recipe}").__doc__.strip().splitlines()[0])
    assert "# D; null: the env's" in result.stdout  # a comment of base.yaml
    assert "hydra:" not in result.stdout and "_self_" not in result.stdout
