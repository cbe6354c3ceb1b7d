#!/usr/bin/env bash
# The fp16 step size under RL4CO's clipping (issue 22, item 2): PPO and GRPO with --rl4co, under fp16
# (CPU autocast with a GradScaler), with the clip on the loss-scaled gradients (RL4CO's manual
# optimization) and with it on the true gradients (--no-rl4co-clip-scaled-gradients), the same seed.
# tsp20 at the paper's model and batch (6 layers, batch 256), 5 epochs of 6,400 instances (25 batches,
# 200 gradient updates per epoch; 1,000 in all, under the GradScaler's growth interval of 2,000, so the
# scale stays at 2^16 unless an overflow halves it), validation on 1,000 and the test on 2,000 of
# Kool's instances. CPU fp16 is slow (no fp16 matrix units): about 10 minutes per run on one core.
# Resumes a run that has a last.pt; a finished run keeps its result.json and TensorBoard log, and its
# checkpoints are deleted (5 MB each; the table needs only the logs).
#   bash results/fp16_step_size/run.sh
#   then: python results/fp16_step_size/table.py > results/fp16_step_size/table.md
set -euo pipefail
cd "$(dirname "$0")/../.."
export CPU_AUTOCAST_FOR_TESTS=1  # lets --device cpu --dtype fp16 through
for algo in ppo grpo; do
  for clip in scaled unscaled; do
    root=results/fp16_step_size/runs/${algo}_${clip}
    flags=(--rl4co)
    if [ $clip = unscaled ]; then flags+=(--no-rl4co-clip-scaled-gradients); fi
    # the folder with a result.json (finished) or else a last.pt (to resume); none: a new run
    finished=$(for d in "$root"/tsp20__*/; do [ -f "$d/result.json" ] && echo "$d"; done 2>/dev/null | head -1 || true)
    existing=$(for d in "$root"/tsp20__*/; do [ -f "$d/last.pt" ] && echo "$d"; done 2>/dev/null | head -1 || true)
    if [ -n "$finished" ]; then echo "finished, left as it is: $finished (to rerun from scratch, move $root away)"; continue; fi
    if [ -n "$existing" ]; then
      python $algo.py --resume "$existing"
    else
      python $algo.py --env tsp20 --epochs 5 --train-size 6400 --val-size 1000 --test-size 2000 --seed 42 \
        --device cpu --dtype fp16 --run-dir "$root" "${flags[@]}"
    fi
    rm -f "$root"/tsp20__*/best.pt "$root"/tsp20__*/last.pt
  done
done
