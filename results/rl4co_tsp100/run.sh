#!/usr/bin/env bash
# RL4CO 0.7.0 itself on TSP-100 (issue 30, item 3): its AttentionModel and RL4COTrainer with the paper's set-up,
# 4 epochs (the warm-up epoch and 3 with the rollout baseline), seed 42, float32 on the CPU ("32-true": Lightning
# would turn 16-mixed on a CPU into bf16-mixed), one thread. The venv (git-ignored), once, from the repository root:
#   python -m venv .rl4co_venv --system-site-packages && .rl4co_venv/bin/pip install rl4co==0.7.0 -c <(echo torch==2.13.0)
# Resumable: Ctrl-C or SIGTERM saves runs/seed42/state.pt at the end of the batch, and rerunning this script
# continues at the next batch (a finished run says so and does nothing). More epochs: pass --epochs N.
# From scratch: rm -r results/rl4co_tsp100/runs/seed42, then run it again.
# Then: python results/rl4co_tsp100/table.py > results/rl4co_tsp100/table.md   # per-epoch validation, RL4CO vs ours
# On CUDA, the paper's own precision: add --device cuda --precision 16-mixed and another --out.
set -euo pipefail
cd "$(dirname "$0")/../.."
OMP_NUM_THREADS=1 exec nice -n 10 .rl4co_venv/bin/python results/rl4co_tsp100/driver.py --seed 42 \
  --out results/rl4co_tsp100/runs/seed42 "$@"
