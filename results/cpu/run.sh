#!/usr/bin/env bash
# The paper's grid at CPU size (Tables 1-4 and the figures of docs/reproducing.md): 5 algorithms x tsp20/cvrp20
# x seeds 42 and 123 (3 layers, 5 epochs of 5,120 instances) and the 4 gradient-update-matched runs (POMO and
# REINFORCE, 40 epochs, seed 42), two runs at a time with one thread each and nothing else on the 2 cores (Table
# 4 compares wall times). About 45 minutes on a 2-core Xeon. Resumable: a finished run is skipped, an interrupted
# one resumes from its last.pt.
#   bash results/cpu/run.sh
# On a fresh clone every run's result.json and event files are committed, so it only rewrites the report: to
# rerun from scratch, move results/cpu/runs away first. The report (and, with matplotlib, the figures):
#   python -m benchmarks.report results/cpu/runs --out results/cpu
set -euo pipefail
cd "$(dirname "$0")/../.."
root=results/cpu/runs  # ignored by git (runs/): commit result.json and events.out.tfevents.* with git add -f
OMP_NUM_THREADS=1 nice -n 10 python -m benchmarks.grid --scale cpu --root "$root" --jobs 2
python -m benchmarks.report "$root" --out results/cpu
