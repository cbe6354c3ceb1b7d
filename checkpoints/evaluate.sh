#!/usr/bin/env bash
# The numbers of the README's table of shipped checkpoints, written next to each best.pt:
# greedy, x8 augmentation and POMO's multi-start on the first 1000 of Kool's test set, with
# per-instance gaps to the reference solver (results/reference/, benchmarks/reference_solver.py);
# each checkpoint on Kool's set of the next size (generalization; gaps to the reference where it has one,
# else to the published mean), and the tsp50 / cvrp50 checkpoints on TSPLIB / CVRPLIB.
#   bash checkpoints/evaluate.sh
set -euo pipefail
cd "$(dirname "$0")/.."
for env in tsp20 cvrp20 tsp50 cvrp50; do
  python -m benchmarks.evaluate checkpoints/$env/best.pt --test-size 1000 --modes greedy aug multistart aug_multistart \
    --reference results/reference/${env}_test.json --json > checkpoints/$env/test1000.jsonl
done
for pair in tsp20:tsp50 tsp50:tsp100 cvrp20:cvrp50 cvrp50:cvrp100; do
  trained=${pair%%:*} target=${pair##*:}
  reference=results/reference/${target}_test.json
  python -m benchmarks.evaluate checkpoints/$trained/best.pt --env $target --test-size 1000 --modes greedy aug \
    $([ -f $reference ] && echo --reference $reference) --json > checkpoints/$trained/on_${target}.jsonl
done
python -m benchmarks.evaluate checkpoints/tsp50/best.pt --files data/tsplib/*.tsp --modes greedy aug aug_multistart \
  --json > checkpoints/tsp50/tsplib.jsonl
python -m benchmarks.evaluate checkpoints/cvrp50/best.pt --files data/cvrplib/*.vrp --modes greedy aug aug_multistart \
  --json > checkpoints/cvrp50/cvrplib.jsonl
