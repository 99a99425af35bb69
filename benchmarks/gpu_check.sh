#!/usr/bin/env bash
# The check to run on a CUDA machine (CI never needs one): per-update ratios of the SAC
# presets and the Bellman-EM target on CUDA, eager, then eager / compiled / compiled + CUDA graphs for sac_lag and
# gmm_ssac, in one short run (about 3 minutes eager, plus compile times, on an H100).
#   run: bash benchmarks/gpu_check.sh     (on the CUDA machine, from the repository root; writes to $OUT if set)
set -euo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-.}"
python -m pip install --quiet -c constraints.txt -e . hydra-core tqdm matplotlib 2>&1 | tail -1 || true
{
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
  python -m benchmarks.bench_losses --device cuda --rounds 20
  python -m benchmarks.bench_bellman_em --device cuda
  python -m benchmarks.bench_ppo --device cuda --rounds 10
  python -m benchmarks.bench_compile --device cuda --algorithms sac_lag gmm_ssac --rounds 10
  python -m benchmarks.bench_compile --device cuda --algorithms sac_lag gmm_ssac --rounds 10 --cudagraphs
} 2>&1 | tee "$out/gpu_check.txt"
