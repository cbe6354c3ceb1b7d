"""The batch-norm ratio table, from the runs of results/bn_ratio/run.sh.

    python results/bn_ratio/table.py > results/bn_ratio/table.md
    python results/bn_ratio/table.py summary > results/bn_ratio/summary.md   # the README's view

Per algorithm, env and ratio (exact: each minibatch sampled in its own forward pass; full batch:
--rl4co-full-batch-rollout): the test cost over the seeds (mean ± sample std), the clip fraction and
approx KL at each batch's first update, before any step (`losses/first_clipfrac`, `first_approx_kl`;
the mean over all batches of all seeds), and the difference of the mean test costs with Welch's t.
The summary: one row per algorithm, the test costs to 3 decimals and the full batch's clip fraction.
"""

import glob
import json
import math
import os
import statistics
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

HERE = os.path.dirname(os.path.abspath(__file__))


def runs(algo, ratio, env):
    out = []
    for path in sorted(glob.glob(os.path.join(HERE, "runs", f"{algo}_{ratio}", f"{env}__{algo}__*"))):
        if not os.path.exists(os.path.join(path, "result.json")):
            continue
        events = EventAccumulator(path)
        events.Reload()
        first = {key: [e.value for e in events.Scalars(f"losses/first_{key}")] for key in ("clipfrac", "approx_kl")}
        out.append((json.load(open(os.path.join(path, "result.json"))), first))
    return out


def mean_std(values):
    return statistics.mean(values), (statistics.stdev(values) if len(values) > 1 else float("nan"))


ENVS, ALGOS, RATIOS = ("tsp20", "cvrp20"), ("grpo", "p3o", "ppo"), ("exact", "full_batch")
cells = {}  # (algo, env, ratio) -> (test costs per seed, mean first-update clipfrac, mean first-update approx KL)
for env in ENVS:
    for algo in ALGOS:
        for ratio in RATIOS:
            found = runs(algo, ratio, env)
            if found:
                clipfrac = statistics.mean(v for _, first in found for v in first["clipfrac"])
                approx_kl = statistics.mean(v for _, first in found for v in first["approx_kl"])
                cells[algo, env, ratio] = ([r["test_cost"] for r, _ in found], clipfrac, approx_kl)

if sys.argv[1:] == ["summary"]:
    seeds = sorted({len(costs) for costs, _, _ in cells.values()})
    print(
        f"| test cost, {'/'.join(map(str, seeds))} seeds | "
        + " | ".join(f"{env} {ratio.replace('_', ' ')}" for env in ENVS for ratio in RATIOS)
        + " | first-update clipfrac, full batch: tsp20 / cvrp20 (exact: "
        + "/".join(sorted({f"{cells[key][1]:.2g}" for key in cells if key[2] == "exact"}))
        + ") |"
    )
    print("|---|" + "---|" * (len(ENVS) * len(RATIOS) + 1))
    for algo in ALGOS:
        costs = [cells.get((algo, env, ratio)) for env in ENVS for ratio in RATIOS]
        text = ["(not run)" if c is None else "{:.3f} ± {:.3f}".format(*mean_std(c[0])) for c in costs]
        clip = " / ".join(
            f"{cells[algo, env, 'full_batch'][1]:.2f}" if (algo, env, "full_batch") in cells else "" for env in ENVS
        )
        print(f"| {algo.upper()} | " + " | ".join(text) + f" | {clip} |")
    sys.exit()

print("| algorithm | env | ratio | seeds | test cost | first-update clipfrac | first-update approx KL |")
print("|---|---|---|---|---|---|---|")
verdicts = []
for env in ENVS:
    for algo in ALGOS:
        costs = {}
        for ratio in RATIOS:
            if (algo, env, ratio) not in cells:
                print(f"| {algo} | {env} | {ratio} | 0 | (not run) | | |")
                continue
            costs[ratio], clipfrac, approx_kl = cells[algo, env, ratio]
            mean, std = mean_std(costs[ratio])
            print(
                f"| {algo} | {env} | {ratio.replace('_', ' ')} | {len(costs[ratio])} | {mean:.4f} ± {std:.4f} "
                f"| {clipfrac:.3f} | {approx_kl:.2e} |"
            )
        if len(costs) == 2 and min(len(c) for c in costs.values()) > 1:
            (m1, s1), (m2, s2) = mean_std(costs["exact"]), mean_std(costs["full_batch"])
            n1, n2 = len(costs["exact"]), len(costs["full_batch"])
            t = (m2 - m1) / math.sqrt(s1**2 / n1 + s2**2 / n2) if s1 + s2 > 0 else float("nan")
            verdicts.append(
                f"{algo} {env}: full batch - exact = {m2 - m1:+.4f} ({100 * (m2 / m1 - 1):+.2f}%), t = {t:.2f}"
            )
print()
for line in verdicts:
    print(f"- {line}")
