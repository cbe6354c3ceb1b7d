#!/usr/bin/env bash
# Larger instances (issue 23, item 3): the shipped tsp50 and cvrp50 checkpoints, and Kool et al.'s pretrained
# tsp_50 and cvrp_50 (checkpoints/kool/), on Kool's generator and
# test seed (1234) at n = 20, 50, 100, 200, 500; 1,000 instances up to 100 nodes, 200 at 200, 100 at 500.
#   bash results/large_n/run.sh references   # LKH (elkai) / HGS (hygese) costs, cached in results/reference/
#   bash results/large_n/run.sh evaluate     # greedy and x8 per n, one process per mode (its own peak memory)
#   python results/large_n/table.py > results/large_n/table.md   # and gap.png; gaps.md: table.py
# References: pip install elkai hygese. Their settings grow with n so that each stays near-optimal
# (LKH runs per instance: 10 up to 100 nodes, 5 at 200, 3 at 500; HGS seconds per instance: 0.3 up to
# 50 customers, 0.5 at 100, 2 at 200, 5 at 500); each cache file records its solver and settings.
# `evaluate` times the policy: run it on a quiet machine (docs/performance.md); rows go to
# results/large_n/rows.jsonl, a finished (env, mode) is skipped, so both steps resume.
set -euo pipefail
cd "$(dirname "$0")/../.."
step=${1:?which step: references or evaluate}
sizes() { case $1 in 20 | 50 | 100) echo 1000 ;; 200) echo 200 ;; 500) echo 100 ;; esac; }
runs() { case $1 in 20 | 50 | 100) echo 10 ;; 200) echo 5 ;; 500) echo 3 ;; esac; }
seconds() { case $1 in 20 | 50) echo 0.3 ;; 100) echo 0.5 ;; 200) echo 2 ;; 500) echo 5 ;; esac; }
out=results/large_n/rows.jsonl
touch "$out"
for problem in tsp cvrp; do
  for n in 20 50 100 200 500; do
    env=$problem$n size=$(sizes $n) ref=results/reference/${env}_test.json
    case $step in
      references)
        if [ $problem = tsp ]; then settings=(--runs "$(runs $n)"); else settings=(--time-limit "$(seconds $n)"); fi
        python -m benchmarks.reference_solver --env "$env" --size "$size" --out "$ref" "${settings[@]}"
        ;;
      evaluate)
        # ours (shipped, CPU-trained) and Kool et al.'s pretrained 50-node model (100 epochs on a GPU)
        for ckpt in "checkpoints/${problem}50/best.pt" "checkpoints/kool/${problem}_50/epoch-99.pt"; do
          for mode in greedy aug; do
            if grep -q "\"checkpoint\": \"$ckpt\", \"trained_on\": \"${problem}50\", \"env\": \"$env\", \"mode\": \"$mode\"" "$out"; then
              continue
            fi
            python -m benchmarks.evaluate "$ckpt" --env "$env" --test-size "$size" --modes $mode --reference "$ref" \
              --json >> "$out"
          done
        done
        ;;
      *) echo "unknown step $step: expected references or evaluate" >&2; exit 2 ;;
    esac
  done
done
# TSPLIB from 280 to 1,002 nodes (data/tsplib_large/, optima in data/optima.json), gaps to the optima
if [ "$step" = evaluate ]; then
  for pair in "checkpoints/tsp50/best.pt tsplib_large" "checkpoints/kool/tsp_50/epoch-99.pt tsplib_large_kool"; do
    read -r ckpt name <<< "$pair"
    if [ -s "results/large_n/$name.jsonl" ]; then continue; fi
    python -m benchmarks.evaluate "$ckpt" --files data/tsplib_large/*.tsp --modes greedy aug --json \
      > "results/large_n/$name.jsonl.tmp"
    mv "results/large_n/$name.jsonl.tmp" "results/large_n/$name.jsonl"
  done
fi
