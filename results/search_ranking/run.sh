#!/usr/bin/env bash
# The ranking under search (issue 23, item 2). The CPU grid's epoch-matched runs (5 algorithms x
# tsp20/cvrp20 x seeds 42 and 123: 3 layers, 5 epochs of 5,120 instances; about 45 minutes on 2 cores),
# then each run's best.pt on the first 1,000 of Kool's test set under greedy, x8 augmentation, beam 16,
# x8 augmentation x beam 16 and sampling (128 and 1,280 samples), with gaps to the per-instance
# references of results/reference/. Each run's modes go to <run>/search.jsonl (benchmarks.evaluate
# --json); a finished run and a finished evaluation are skipped, so the script resumes.
#   bash results/search_ranking/run.sh   # then: python results/search_ranking/table.py
set -euo pipefail
cd "$(dirname "$0")/../.."
root=results/search_ranking/runs  # ignored by git (runs/): commit the search.jsonl files with git add -f
python -m benchmarks.grid --scale cpu --only table=epoch-matched --root "$root"
for best in "$root"/*/*/best.pt; do
  run=$(dirname "$best")
  out=$run/search.jsonl
  if [ -f "$out" ]; then continue; fi
  env=$(basename "$(dirname "$run")" | cut -d_ -f1)
  common=(--test-size 1000 --reference "results/reference/${env}_test.json" --json)
  {
    python -m benchmarks.evaluate "$best" --modes greedy aug beam aug_beam --beam-width 16 "${common[@]}"
    python -m benchmarks.evaluate "$best" --modes sample --num-samples 128 "${common[@]}"
    python -m benchmarks.evaluate "$best" --modes sample --num-samples 1280 "${common[@]}"
  } > "$out.tmp"
  mv "$out.tmp" "$out"
done
