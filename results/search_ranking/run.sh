#!/usr/bin/env bash
# The ranking under search (issue 23, item 2). The CPU grid's epoch-matched runs (5 algorithms x
# tsp20/cvrp20 x seeds 42 and 123: 3 layers, 5 epochs of 5,120 instances; about 30 minutes on 2 cores),
# then each run's best.pt on the first 1,000 of Kool's test set under greedy, multi-start (POMO's own
# inference: every node as a start), x8 augmentation (alone and with multi-start), beam 16, x8
# augmentation x beam 16 and sampling (128 and 1,280 samples), with gaps to the per-instance references
# of results/reference/. Each run's evaluations go to <run>/search_<part>.jsonl (benchmarks.evaluate
# --json), one file per part, written whole or not at all. The cheap parts go first for every run and
# sampling 1,280 (80% of the evaluation time) last; a finished run or part is skipped, so the script
# resumes where it stopped. On a fresh clone every run and part is committed, so it does nothing: to rerun
# from scratch, move results/search_ranking/runs away first.
#   bash results/search_ranking/run.sh          # all 20 runs
#   bash results/search_ranking/run.sh tsp20    # one env's 10 runs only (tsp20 or cvrp20)
#   then: python results/search_ranking/table.py > results/search_ranking/table.md
set -euo pipefail
cd "$(dirname "$0")/../.."
root=results/search_ranking/runs  # ignored by git (runs/): commit the search_*.jsonl files with git add -f
only=${1:-}
case $only in
  "" | tsp20 | cvrp20) ;;
  *) echo "unknown env $only: expected tsp20, cvrp20 or nothing (both)" >&2; exit 2 ;;
esac
python -m benchmarks.grid --scale cpu --only table=epoch-matched ${only:+env=$only} --root "$root"
bash results/search_ranking/evaluate.sh "$root" "$only"
