"""The tables of the shipped checkpoints in docs/using.md, from the files checkpoints/evaluate.sh and
checkpoints/kool/evaluate.sh write (ours, then Kool et al.'s pretrained models).

python checkpoints/table.py
"""

import json
import os

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
NEXT = {"tsp20": "tsp50", "tsp50": "tsp100", "cvrp20": "cvrp50", "cvrp50": "cvrp100"}


def rows(path):
    with open(path) as f:
        return {row["mode"]: row for row in map(json.loads, f)}


def cell(row):
    return "–" if row is None else f"{row['mean_cost']:.3f} ({row['gap_percent']:.2f}%)"


print("| checkpoint | trained | greedy | x8 aug | multistart (N) | x8 aug x N | reference (first 1000) |")
print("|---|---|---|---|---|---|---|")
for env in ("tsp20", "tsp50", "cvrp20", "cvrp50"):
    folder = os.path.join(HERE, env)
    if not os.path.exists(os.path.join(folder, "test1000.jsonl")):
        continue
    with open(os.path.join(folder, "result.json")) as f:
        result = json.load(f)
    test = rows(os.path.join(folder, "test1000.jsonl"))
    with open(os.path.join(os.path.dirname(HERE), "results", "reference", f"{env}_test.json")) as f:
        reference = json.load(f)
    ref_mean = sum(reference["costs"][:1000]) / 1000
    best = torch.load(os.path.join(folder, "best.pt"), map_location="cpu", weights_only=True)
    trained = (
        f"{result['algorithm'].upper()}, {result['wall_time_s'] / 60:.0f} min: {result['gradient_updates']:,} updates, "
        f"{result['instances'] / 1000:.0f}K instances; best at epoch {best['epoch']} ({best['gradient_updates']:,} updates)"
    )
    modes = " | ".join(cell(test.get(m)) for m in ("greedy", "aug", "multistart", "aug_multistart"))
    print(f"| `checkpoints/{env}/best.pt` | {trained} | {modes} | {ref_mean:.4f} {reference['solver']} |")
print()
print("| checkpoint | tested on | greedy | x8 aug | gap against |")
print("|---|---|---|---|---|")
for env, target in NEXT.items():
    path = os.path.join(HERE, env, f"on_{target}.jsonl")
    if os.path.exists(path):
        test = rows(path)
        against = test["greedy"]["gap_against"]
        print(f"| {env} | {target} (first 1000) | {cell(test['greedy'])} | {cell(test['aug'])} | {against} |")
for env, group in (
    ("tsp50", "tsplib"),
    ("cvrp50", "cvrplib"),
    ("kool/tsp_100", "tsplib"),
    ("kool/cvrp_100", "cvrplib"),
):
    path = os.path.join(HERE, env, f"{group}.jsonl")
    if not os.path.exists(path):
        continue
    with open(path) as f:
        *instances, summary = map(json.loads, f)
    modes = list(summary["mean_gap_percent"])
    name = f"checkpoints/{env}/{'epoch-99' if env.startswith('kool') else 'best'}.pt"
    print(f"\n`{name}` on {group.upper()} (`data/{group}/`), cost (gap to the published optimum):\n")
    print("| instance | nodes | optimum | " + " | ".join(modes) + " |")
    print("|---|---|---|" + "---|" * len(modes))
    for row in instances:
        cells = " | ".join(f"{row['costs'][m]:.0f} ({row['gaps_percent'][m]:.1f}%)" for m in modes)
        print(f"| {row['name']} | {row['nodes']} | {row['optimum']:g} | {cells} |")
    print("| mean gap | | | " + " | ".join(f"{summary['mean_gap_percent'][m]:.2f}%" for m in modes) + " |")

# Kool et al.'s pretrained models (checkpoints/kool/), run by our code
KOOL_NEXT = {"tsp_20": "tsp50", "tsp_50": "tsp100", "cvrp_20": "cvrp50", "cvrp_50": "cvrp100"}
PAPER = {"tsp_20": 3.85, "tsp_50": 5.80, "tsp_100": 8.12, "cvrp_20": 6.40, "cvrp_50": 10.98, "cvrp_100": 16.80}
print("\n| Kool et al.'s model | greedy, all 10,000 (Kool's paper) | greedy | x8 aug | multistart (N) | x8 aug x N |")
print("|---|---|---|---|---|---|")
for name, paper in PAPER.items():
    folder = os.path.join(HERE, "kool", name)
    if not os.path.exists(os.path.join(folder, "test1000.jsonl")):
        continue
    full, test = rows(os.path.join(folder, "test10000.jsonl"))["greedy"], rows(os.path.join(folder, "test1000.jsonl"))
    modes = " | ".join(cell(test.get(m)) for m in ("greedy", "aug", "multistart", "aug_multistart"))
    print(f"| `kool/{name}` | {full['mean_cost']:.3f} ({paper:.2f}) | {modes} |")
print("\n| Kool et al.'s model | tested on | greedy | x8 aug | gap against |")
print("|---|---|---|---|---|")
for name, target in KOOL_NEXT.items():
    path = os.path.join(HERE, "kool", name, f"on_{target}.jsonl")
    if os.path.exists(path):
        test = rows(path)
        against = test["greedy"]["gap_against"]
        print(f"| `kool/{name}` | {target} (first 1000) | {cell(test['greedy'])} | {cell(test['aug'])} | {against} |")
