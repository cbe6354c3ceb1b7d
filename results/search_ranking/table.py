"""The ranking-under-search table, from the evaluations of results/search_ranking/run.sh.

    python results/search_ranking/table.py > results/search_ranking/table.md

Per env: one row per algorithm, one column per decoding mode; each cell is the mean test cost over the
seeds ± the sample std, with the gap to the per-instance references and the algorithm's rank in that
column (1 = cheapest mean). The last line of each table says whether the ranking moved under search.
"""

import glob
import json
import os
import statistics

HERE = os.path.dirname(os.path.abspath(__file__))
ALGOS = ["grpo", "p3o", "ppo", "pomo", "reinforce"]
COLUMNS = [  # (label, mode, trajectories per instance or None)
    ("greedy", "greedy", None),
    ("multi-start", "multistart", None),
    ("x8 aug", "aug", None),
    ("x8 aug x multi-start", "aug_multistart", None),
    ("sample 128", "sample", 128),
    ("sample 1280", "sample", 1280),
    ("beam 16", "beam", None),
    ("x8 aug x beam 16", "aug_beam", None),
]


def load_by_seed(env, root=os.path.join(HERE, "runs")):
    """{(algo, column label): {seed: (mean cost, gap %)}} from <root>/<env>__<algo>__s<seed>__e<epochs>/*/search_*.jsonl"""
    cells = {}
    for path in sorted(glob.glob(os.path.join(root, f"{env}__*", "*", "search_*.jsonl"))):
        _, algo, seed, _ = os.path.basename(os.path.dirname(os.path.dirname(path))).split("__")
        rows = [json.loads(line) for line in open(path) if line.strip()]
        for label, mode, trajectories in COLUMNS:
            for row in rows:
                if row["mode"] == mode and (trajectories is None or row["trajectories"] == trajectories):
                    cells.setdefault((algo, label), {})[int(seed.lstrip("s"))] = (row["mean_cost"], row["gap_percent"])
    return cells


def load(env):
    """{(algo, column label): [(mean cost, gap %) per seed]}"""
    return {key: list(by_seed.values()) for key, by_seed in load_by_seed(env).items()}


def main():
    for env in ("tsp20", "cvrp20"):
        cells = load(env)
        if not cells:
            print(f"{env}: no evaluations yet (bash results/search_ranking/run.sh)\n")
            continue
        ranks = {}
        for label, _, _ in COLUMNS:
            means = {a: statistics.mean(c for c, _ in cells[a, label]) for a in ALGOS if (a, label) in cells}
            ranks.update({(a, label): i + 1 for i, a in enumerate(sorted(means, key=means.get))})
        print(f"#### {env}: test cost on the first 1,000 of Kool's test set (mean ± std over seeds; gap; rank)\n")
        print("| algorithm | " + " | ".join(label for label, _, _ in COLUMNS) + " |")
        print("|---|" + "---|" * len(COLUMNS))
        for algo in ALGOS:
            out = []
            for label, _, _ in COLUMNS:
                values = cells.get((algo, label))
                if not values:
                    out.append("")
                    continue
                costs = [c for c, _ in values]
                std = statistics.stdev(costs) if len(costs) > 1 else float("nan")
                gap = statistics.mean(g for _, g in values)
                out.append(f"{statistics.mean(costs):.4f} ± {std:.4f} ({gap:.2f}%; #{ranks[algo, label]})")
            print(f"| {algo} | " + " | ".join(out) + " |")
        seeds = max(len(v) for v in cells.values())
        complete = [label for label, _, _ in COLUMNS if all(len(cells.get((a, label), ())) == seeds for a in ALGOS)]
        orders = {label: tuple(sorted(ALGOS, key=lambda a: ranks[a, label])) for label in complete}
        if "greedy" in orders:
            changed = [label for label in orders if orders[label] != orders["greedy"]]
            print(f"\nGreedy order: {' < '.join(orders['greedy'])}. " + (
                "Other orders: " + "; ".join(f"{label}: {' < '.join(orders[label])}" for label in changed) + "."
                if changed else "The same order in every complete column."))  # fmt: skip
        missing = [label for label, _, _ in COLUMNS if label not in complete]
        if missing:
            print(
                f"\nNot every algorithm has {seeds} seeds yet under: {', '.join(missing)} (ranks there are provisional)."
            )
        print()


if __name__ == "__main__":
    main()
