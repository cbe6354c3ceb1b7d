#!/usr/bin/env bash
# How the shipped checkpoints were trained: POMO (the fastest learner per CPU minute, docs/reproducing.md: Table 4)
# at the paper's model and batch (6-layer AM, batch 256, lr 1e-4, G = 4), 25,600 fresh instances per
# epoch (100 batches), validated on 1,000 of Kool's validation instances after every epoch. Each run
# gets a wall-clock budget in minutes; at the budget SIGTERM stops it with last.pt saved, and a
# `--resume --epochs <epochs done>` reloads best.pt, tests it and writes result.json.
#   bash checkpoints/train.sh tsp20 45      # two runs side by side, one thread each
# The shipped tsp20/cvrp20: 45 minutes. tsp50/cvrp50: 72 minutes, then extended by 24 more in the same
# way: timeout -s TERM 24m python pomo.py --resume <run> --epochs 1000, and the same final resume.
set -euo pipefail
env=$1 minutes=$2
root=runs/ckpt/$env
OMP_NUM_THREADS=1 timeout -s TERM "${minutes}m" nice python pomo.py --env "$env" --seed 42 --epochs 1000 \
  --train-size 25600 --val-size 1000 --test-size 1000 --device cpu --run-dir "$root" || true
run=$(ls -d "$root"/*/ | head -1)
done_epochs=$(python -c "import torch,sys; print(torch.load(sys.argv[1], weights_only=True)['loop']['epoch'])" "$run/last.pt")
OMP_NUM_THREADS=1 python pomo.py --resume "$run" --epochs "$done_epochs"
