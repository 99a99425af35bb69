#!/usr/bin/env bash
# The optional Safety-Gymnasium stack for the car tasks (SafetyCarGoal1, SafetyCarButton1, SafetyCarCircle1).
# safety-gymnasium 1.0.0 pins gymnasium 0.28.1, mujoco 2.3.3 and pygame 2.1.0 (no Python 3.11 wheel); installed
# without its dependencies it runs on our gymnasium 1.x and mujoco with the patches of
# torchrl_scvar/envs/_safety_gymnasium_compat.py, applied when a car task is made.
#   PYTHON=.venv/bin/python bash scripts/install_safety_gymnasium.sh
set -euo pipefail
PYTHON="${PYTHON:-python}"
cd "$(dirname "$0")/.."
"$PYTHON" -m pip install --quiet --no-deps -c constraints.txt "safety-gymnasium==1.0.0"
"$PYTHON" -m pip install --quiet -c constraints.txt xmltodict pyyaml imageio
