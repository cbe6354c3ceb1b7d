#!/usr/bin/env bash
# The rows of docs/using.md for Kool et al.'s pretrained models, written next to each epoch-99.pt: greedy on
# all 10,000 of Kool's test set; greedy, x8 augmentation and multi-start on the first 1000, with
# per-instance gaps where results/reference/ has the reference (20 and 50 nodes); the next size
# (20 -> 50, 50 -> 100, first 1000); tsp_100 on TSPLIB, cvrp_100 on CVRPLIB. Then: python checkpoints/table.py
#   bash checkpoints/kool/evaluate.sh                  # all six
#   bash checkpoints/kool/evaluate.sh tsp_20 cvrp_20   # some
set -euo pipefail
cd "$(dirname "$0")/../.."
declare -A NEXT=([tsp_20]=tsp50 [tsp_50]=tsp100 [cvrp_20]=cvrp50 [cvrp_50]=cvrp100)
for names in "${@:-tsp_20 cvrp_20 tsp_50 cvrp_50 tsp_100 cvrp_100}"; do
  for name in $names; do
    ckpt=checkpoints/kool/$name/epoch-99.pt out=checkpoints/kool/$name env=${name/_/}
    python -m benchmarks.evaluate $ckpt --test-size 10000 --modes greedy --json > $out/test10000.jsonl
    reference=results/reference/${env}_test.json
    python -m benchmarks.evaluate $ckpt --test-size 1000 --modes greedy aug multistart aug_multistart \
      $([ -f $reference ] && echo --reference $reference) --json > $out/test1000.jsonl
    if [ -n "${NEXT[$name]:-}" ]; then
      target=${NEXT[$name]} reference=results/reference/${NEXT[$name]}_test.json
      python -m benchmarks.evaluate $ckpt --env $target --test-size 1000 --modes greedy aug \
        $([ -f $reference ] && echo --reference $reference) --json > $out/on_${target}.jsonl
    fi
    case $name in
      tsp_100) python -m benchmarks.evaluate $ckpt --files data/tsplib/*.tsp --modes greedy aug aug_multistart \
                 --json > $out/tsplib.jsonl ;;
      cvrp_100) python -m benchmarks.evaluate $ckpt --files data/cvrplib/*.vrp --modes greedy aug aug_multistart \
                  --json > $out/cvrplib.jsonl ;;
    esac
  done
done
