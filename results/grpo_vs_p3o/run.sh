#!/usr/bin/env bash
# GRPO against P3O on tsp20 with 5 seeds (issue 30, item 5): the search ranking has seeds 42 and 123; this
# trains seeds 7, 1 and 2 of both at the CPU grid's size (3 layers, 5 epochs of 5,120 instances, one thread
# each as the search ranking's runs had: another thread count gives other numbers), then evaluates each
# best.pt under the search ranking's decodings (results/search_ranking/evaluate.sh, one evaluation at a time
# with torch's default threads). Resumable: a finished run or part is skipped. About 6 runs x 5 minutes of
# training and 40 minutes of evaluation per core.
#   bash results/grpo_vs_p3o/run.sh
#   then: python results/grpo_vs_p3o/table.py > results/grpo_vs_p3o/table.md
# From scratch: move results/grpo_vs_p3o/runs away first.
set -euo pipefail
cd "$(dirname "$0")/../.."
root=results/grpo_vs_p3o/runs  # ignored by git (runs/): commit result.json, events and search_*.jsonl with git add -f
OMP_NUM_THREADS=1 nice -n 10 python -m benchmarks.grid --scale cpu --only table=epoch-matched env=tsp20 algo=grpo,p3o \
  --seeds 7 1 2 --root "$root" --jobs 2
nice -n 10 bash results/search_ranking/evaluate.sh "$root" tsp20
