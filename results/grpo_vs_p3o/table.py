"""GRPO against P3O on tsp20 at the CPU grid's size, seed by seed, under every decoding of the search
ranking: per decoding, each seed's test cost (first 1,000 of Kool's test set) for both, and the paired
difference GRPO - P3O (same seed, same instances) with its 95% t-interval; "not distinguishable" when
the interval holds 0. Seeds 42 and 123 are the search ranking's runs, the others results/grpo_vs_p3o/run.sh's.

    python results/grpo_vs_p3o/table.py > results/grpo_vs_p3o/table.md
"""

import importlib.util
import math
import os
import statistics

HERE = os.path.dirname(os.path.abspath(__file__))
ROOTS = [os.path.join(HERE, "..", "search_ranking", "runs"), os.path.join(HERE, "runs")]
# t quantiles at 0.975 by degrees of freedom (the seeds' pairs minus one)
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}


def search_table():
    """results/search_ranking/table.py as a module: its decodings (COLUMNS) and its loader."""
    spec = importlib.util.spec_from_file_location(
        "search_table", os.path.join(HERE, "..", "search_ranking", "table.py")
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def paired_interval(differences: list) -> tuple:
    """(mean, half-width of the 95% t-interval) of paired differences; half-width nan for fewer than 2."""
    n = len(differences)
    if n < 2:
        return statistics.mean(differences), float("nan")
    return statistics.mean(differences), T975[n - 1] * statistics.stdev(differences) / math.sqrt(n)


def verdict(mean: float, half: float, n: int) -> str:
    if math.isnan(half) or abs(mean) <= half:
        return f"not distinguishable with {n} seeds"
    return "GRPO lower" if mean < 0 else "P3O lower"


def main():
    search = search_table()
    cells = {}
    for root in ROOTS:
        for key, by_seed in search.load_by_seed("tsp20", root).items():
            cells.setdefault(key, {}).update(by_seed)
    print("| decoding | seeds | GRPO per seed | P3O per seed | GRPO - P3O: mean [95% interval] | |")
    print("|---|---|---|---|---|---|")
    for label, _, _ in search.COLUMNS:
        grpo, p3o = cells.get(("grpo", label), {}), cells.get(("p3o", label), {})
        seeds = sorted(set(grpo) & set(p3o))
        if not seeds:
            continue
        mean, half = paired_interval([grpo[s][0] - p3o[s][0] for s in seeds])
        per_seed = lambda side: ", ".join(f"{side[s][0]:.4f}" for s in seeds)  # noqa: E731
        print(
            f"| {label} | {', '.join(map(str, seeds))} | {per_seed(grpo)} | {per_seed(p3o)} | "
            f"{mean:+.4f} [{mean - half:+.4f}, {mean + half:+.4f}] | {verdict(mean, half, len(seeds))} |"
        )


if __name__ == "__main__":
    main()
