#!/usr/bin/env bash
# bf16 against fp32 at equal work: REINFORCE and GRPO, tsp20 at the paper's model and batch (6 layers,
# batch 256), 5 epochs of 51,200 instances, seed 42, validation on 1,000 and the test on 2,000 of Kool's
# instances; the same seed in both precisions. Resumes a run that has a last.pt.
#   bash results/cpu_bf16_quality/run.sh
#   then: python results/cpu_bf16_quality/table.py > results/cpu_bf16_quality/table.md
set -euo pipefail
cd "$(dirname "$0")/../.."
for algo in reinforce grpo; do
  for dtype in fp32 bf16; do
    root=results/cpu_bf16_quality/runs/${algo}_${dtype}
    # the folder with a result.json (finished) or else a last.pt (to resume); none: a new run
    finished=$(for d in "$root"/tsp20__*/; do [ -f "$d/result.json" ] && echo "$d"; done 2>/dev/null | head -1 || true)
    existing=$(for d in "$root"/tsp20__*/; do [ -f "$d/last.pt" ] && echo "$d"; done 2>/dev/null | head -1 || true)
    if [ -n "$finished" ]; then echo "finished, left as it is: $finished (to rerun from scratch, move $root away)"; continue; fi
    if [ -n "$existing" ]; then
      python $algo.py --resume "$existing"
    else
      python $algo.py --env tsp20 --epochs 5 --train-size 51200 --val-size 1000 --test-size 2000 --seed 42 \
        --device cpu --dtype $dtype --run-dir "$root"
    fi
  done
done
