#!/usr/bin/env bash
# The batch-norm ratio's effect on outcomes (issue 22, item 3): GRPO, P3O and PPO with exact ratios
# (each minibatch sampled in its own forward pass, the default) against --rl4co-full-batch-rollout alone
# (RL4CO's one sampling pass over the whole batch: the old log-likelihoods under other batch
# statistics), 3 seeds, tsp20 and cvrp20 at the CPU grid's size (3 layers, batch 256, 5 epochs of
# 5,120 instances, validation and test on 1,000 of Kool's instances). 36 runs; a finished run keeps
# its result.json and TensorBoard log (the table reads losses/first_clipfrac and first_approx_kl, the
# ratio at each batch's first update, before any step), its checkpoints are deleted.
#   bash results/bn_ratio/run.sh
#   then: python results/bn_ratio/table.py > results/bn_ratio/table.md
#   and:  python results/bn_ratio/table.py summary > results/bn_ratio/summary.md
set -euo pipefail
cd "$(dirname "$0")/../.."
for env in tsp20 cvrp20; do
  for seed in 42 123 7; do
    for algo in grpo p3o ppo; do
      for ratio in exact full_batch; do
        root=results/bn_ratio/runs/${algo}_${ratio}
        flags=()
        if [ $ratio = full_batch ]; then flags+=(--rl4co-full-batch-rollout); fi
        # the folder with a result.json (finished) or else a last.pt (to resume); none: a new run
        finished=$(for d in "$root"/${env}__${algo}__${seed}__*/; do [ -f "$d/result.json" ] && echo "$d"; done 2>/dev/null | head -1 || true)
        existing=$(for d in "$root"/${env}__${algo}__${seed}__*/; do [ -f "$d/last.pt" ] && echo "$d"; done 2>/dev/null | head -1 || true)
        if [ -n "$finished" ]; then echo "finished, left as it is: $finished (to rerun from scratch, move $root away)"; continue; fi
        if [ -n "$existing" ]; then
          python $algo.py --resume "$existing"
        else
          python $algo.py --env $env --epochs 5 --n-layers 3 --train-size 5120 --val-size 1000 --test-size 1000 \
            --seed $seed --device cpu --dtype fp32 --run-dir "$root" ${flags[@]+"${flags[@]}"}
        fi
        rm -f "$root"/${env}__${algo}__${seed}__*/best.pt "$root"/${env}__${algo}__${seed}__*/last.pt
      done
    done
  done
done
