#!/usr/bin/env bash
# The TSP-100 collapse check at the paper's size: REINFORCE with the rollout baseline, the paper's model
# and batch (6 layers, batch 256), 100,000 instances per epoch (391 batches), the warm-up epoch and 3 more.
#   (a) rl4co_fp16: --rl4co (eval mode after epoch 0) in fp16 (CPU autocast with a GradScaler), the
#       closest we come to the paper's run on a CPU;
#   (b) textbook_fp32: the textbook algorithm in fp32.
# Each run starts, or resumes from its last.pt (SIGTERM saves one mid-epoch); a finished run (its
# result.json exists) is left as it is. Hours on 2 cores:
#   nice -n 10 bash results/tsp100_collapse/run.sh rl4co_fp16 &   nice -n 10 bash results/tsp100_collapse/run.sh textbook_fp32 &
# Controls from the committed state at the end of (a)'s epoch 0, each one change, through epoch 3:
#   train_mode_fp16: --no-rl4co-eval-mode (fp16): with (a), the pair that tests "eval mode, then ahead";
#   fp16_logits_fp32: --rl4co-fp16-logits --dtype fp32: RL4CO's fp16 pointer logits, fp32 elsewhere;
#   fp32_control: --dtype fp32, the same state without the flag: fp16_logits_fp32's control.
# From scratch, beside RL4CO's own CPU run (results/rl4co_tsp100, float32):
#   rl4co_fp32: --rl4co in fp32, seed 42 (eval mode starts at epoch 1: on one thread, as (b) ran, its epoch 0
#   is (b)'s batch for batch).
# Then: python results/tsp100_collapse/curves.py > results/tsp100_collapse/paper_size/epochs.md   # and the figure
# To rerun a finished run from scratch, move its folder away; to redo its epochs 1-3, delete its result.json.
set -euo pipefail
cd "$(dirname "$0")/../.."
name=${1:?which run: rl4co_fp16, textbook_fp32, rl4co_fp32, train_mode_fp16, fp16_logits_fp32 or fp32_control}
case $name in
  rl4co_fp16) flags=(--rl4co --device cpu --dtype fp16); export CPU_AUTOCAST_FOR_TESTS=1 ;;
  textbook_fp32) flags=(--device cpu --dtype fp32) ;;
  rl4co_fp32) flags=(--rl4co --device cpu --dtype fp32) ;;
  train_mode_fp16) flags=(--no-rl4co-eval-mode); export CPU_AUTOCAST_FOR_TESTS=1 ;;
  fp16_logits_fp32) flags=(--rl4co-fp16-logits --dtype fp32) ;;
  fp32_control) flags=(--dtype fp32) ;;
  *) echo "unknown run $name: expected rl4co_fp16, textbook_fp32, rl4co_fp32, train_mode_fp16, fp16_logits_fp32 or fp32_control" >&2; exit 2 ;;
esac
root=results/tsp100_collapse/runs/$name
for done in "$root"/tsp100__*/result.json; do
  if [ -f "$done" ]; then echo "$name has finished: $done (its best.pt is committed; to rerun it from scratch, move $root away)"; exit 0; fi
done
existing=$(for d in "$root"/tsp100__*/; do [ -f "$d/last.pt" ] && echo "$d"; done 2>/dev/null | head -1 || true)
# A fresh clone has run (a)'s log but not its last.pt (29 MB): it continues from the committed state at
# the end of epoch 0 (a resumed CPU run repeats the same batches, given the same thread count).
state=results/tsp100_collapse/epoch0_state/rl4co_fp16_epoch0_last.pt
committed=$(ls -d "$root"/tsp100__*/ 2>/dev/null | head -1 || true)
if [ -z "$existing" ] && [ "$name" = rl4co_fp16 ] && [ -n "$committed" ] && [ -f "$state" ]; then
  cp "$state" "$committed/last.pt"
  existing=$committed
fi
if [ -n "$existing" ]; then
  exec python reinforce.py --resume "$existing" --epochs 4
fi
state_run=$root/tsp100__reinforce__42__1797419724  # the controls: a copy of (a)'s epoch-0 state, one change
case $name in
  train_mode_fp16 | fp16_logits_fp32 | fp32_control)
    mkdir -p "$state_run" && cp "$state" "$state_run/last.pt"
    # best.pt so far is the epoch-0 policy (the state's best val cost): the run's end reloads best.pt
    python -c 'import sys, torch, common; s = torch.load(sys.argv[1], weights_only=True); common.save_atomic(
      {"model": s["model"], "args": s["args"], "script": s["script"], "epoch": 0,
       "gradient_updates": s["loop"]["gradient_updates"], "val_cost": s["loop"]["best_val_cost"]}, sys.argv[2])' \
      "$state" "$state_run/best.pt"
    exec python reinforce.py --resume "$state_run" --epochs 4 "${flags[@]}" ;;
esac
exec python reinforce.py --env tsp100 --epochs 4 --seed 42 --run-dir "$root" "${flags[@]}"
