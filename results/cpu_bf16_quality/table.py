"""The bf16-against-fp32 quality table of docs/performance.md, from the runs of results/cpu_bf16_quality/run.sh.

python results/cpu_bf16_quality/table.py > results/cpu_bf16_quality/table.md
"""

import glob
import json
import os

HERE = os.path.dirname(os.path.abspath(__file__))

# No wall times: the runs shared the machine with other work (speed: benchmarks.throughput --compare-dtypes).
print("| algorithm | fp32 test cost | bf16 test cost | bf16 / fp32 | fp32 val (best epoch) | bf16 val (best epoch) |")
print("|---|---|---|---|---|---|")
for algo in ("reinforce", "grpo"):
    results = {}
    for dtype in ("fp32", "bf16"):
        paths = glob.glob(os.path.join(HERE, "runs", f"{algo}_{dtype}", "tsp20__*", "result.json"))
        if paths:
            with open(paths[0]) as f:
                results[dtype] = json.load(f)
    if len(results) < 2:
        print(f"| {algo} | " + " | ".join("(running)" if d not in results else f"{results[d]['test_cost']:.4f}"
                                          for d in ("fp32", "bf16")) + " | | | |")  # fmt: skip
        continue
    f, b = results["fp32"], results["bf16"]
    print(
        f"| {algo} | {f['test_cost']:.4f} | {b['test_cost']:.4f} | {100 * (b['test_cost'] / f['test_cost'] - 1):+.2f}% "
        f"| {f['best_val_cost']:.4f} ({f['best_epoch']}) | {b['best_val_cost']:.4f} ({b['best_epoch']}) |"
    )
