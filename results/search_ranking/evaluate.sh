#!/usr/bin/env bash
# Every finished run's best.pt under a root (run folders <env>__<algo>__s<seed>__e<epochs>/<run>/), on the first
# 1,000 of Kool's test set under the search ranking's decodings, with gaps to results/reference/: one
# <run>/search_<part>.jsonl per part (benchmarks.evaluate --json), written whole or not at all; a finished part is
# skipped. The cheap parts first for every run, sampling 1,280 (80% of the time) last.
#   bash results/search_ranking/evaluate.sh <root> [tsp20|cvrp20]
set -euo pipefail
cd "$(dirname "$0")/../.."
root=${1:?the root of the run folders}
only=${2:-}
for part in decode sample128 sample1280; do
  case $part in
    decode) modes=(--modes greedy multistart aug aug_multistart beam aug_beam --beam-width 16) ;;
    sample128) modes=(--modes sample --num-samples 128) ;;
    sample1280) modes=(--modes sample --num-samples 1280) ;;
  esac
  for best in "$root"/${only:-*}__*/*/best.pt; do
    run=$(dirname "$best")
    out=$run/search_$part.jsonl
    if [ -f "$out" ]; then continue; fi
    # a run that is still training (another grid process holds it) has a best.pt that is not yet its last
    if [ ! -f "$run/result.json" ]; then echo "$run: still training, not evaluated" >&2; continue; fi
    env=$(basename "$(dirname "$run")" | cut -d_ -f1)
    echo "$run: $part" >&2
    python -m benchmarks.evaluate "$best" "${modes[@]}" --test-size 1000 \
      --reference "results/reference/${env}_test.json" --json > "$out.tmp"
    mv "$out.tmp" "$out"
  done
done
