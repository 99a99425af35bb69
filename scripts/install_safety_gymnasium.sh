#!/usr/bin/env bash
# The optional Safety-Gymnasium stack for the car tasks (SafetyCarGoal1, SafetyCarButton1, SafetyCarCircle1).
# safety-gymnasium 1.0.0 pins gymnasium 0.28.1, mujoco 2.3.3 and pygame 2.1.0 (no Python 3.11 wheel); installed
# without its dependencies it runs on our gymnasium 1.x and mujoco with the patches of
# torchrl_scvar/envs/_safety_gymnasium_compat.py, applied when a car task is made.
set -euo pipefail
python -m pip install --no-deps "safety-gymnasium==1.0.0"
python -m pip install "xmltodict>=0.13" "pyyaml>=6" "imageio>=2.30"
