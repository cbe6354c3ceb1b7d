#!/usr/bin/env bash
# The numbers of docs/using.md's table of shipped checkpoints, written next to each best.pt:
# greedy, x8 augmentation and multi-start on the first 1000 of Kool's test set, with per-instance
# gaps to the reference solver (results/reference/, benchmarks/reference_solver.py); each checkpoint
# on Kool's set of the next size (generalization; gaps to the reference where it has one, else to
# the published mean); the tsp50 / cvrp50 checkpoints on TSPLIB / CVRPLIB. Then: python checkpoints/table.py
#   bash checkpoints/evaluate.sh                 # all four
#   bash checkpoints/evaluate.sh tsp50 cvrp50    # some
set -euo pipefail
cd "$(dirname "$0")/.."
declare -A NEXT=([tsp20]=tsp50 [tsp50]=tsp100 [cvrp20]=cvrp50 [cvrp50]=cvrp100)
for env in "${@:-tsp20 cvrp20 tsp50 cvrp50}"; do
  for e in $env; do
    python -m benchmarks.evaluate checkpoints/$e/best.pt --test-size 1000 --modes greedy aug multistart aug_multistart \
      --reference results/reference/${e}_test.json --json > checkpoints/$e/test1000.jsonl
    target=${NEXT[$e]} reference=results/reference/${NEXT[$e]}_test.json
    python -m benchmarks.evaluate checkpoints/$e/best.pt --env $target --test-size 1000 --modes greedy aug \
      $([ -f $reference ] && echo --reference $reference) --json > checkpoints/$e/on_${target}.jsonl
    case $e in
      tsp50) python -m benchmarks.evaluate checkpoints/tsp50/best.pt --files data/tsplib/*.tsp \
               --modes greedy aug aug_multistart --json > checkpoints/tsp50/tsplib.jsonl ;;
      cvrp50) python -m benchmarks.evaluate checkpoints/cvrp50/best.pt --files data/cvrplib/*.vrp \
               --modes greedy aug aug_multistart --json > checkpoints/cvrp50/cvrplib.jsonl ;;
    esac
  done
done
