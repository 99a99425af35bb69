#!/usr/bin/env bash
# Sets up a fresh machine: a virtual environment in .venv with the package, the recipes' and tests' dependencies
# (versions from constraints.txt) and the optional Safety-Gymnasium stack.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -c constraints.txt -e ".[recipes,dev,ray,wandb]"
PYTHON=.venv/bin/python bash scripts/install_safety_gymnasium.sh
