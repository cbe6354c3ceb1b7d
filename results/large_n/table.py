"""The larger-instances table and figure (issue 23, item 3) from results/large_n/rows.jsonl (run.sh
evaluate), tsplib_large.jsonl and limits.jsonl (limits.py): prints results/large_n/table.md and, where
matplotlib is installed, writes results/large_n/gap.png (gap against n, one line per problem and mode).

    python results/large_n/table.py > results/large_n/table.md        # and gap.png
    python results/large_n/table.py gaps > results/large_n/gaps.md   # the gaps against n, one row per problem
"""

import json
import math
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))


LABELS = {"checkpoints/tsp50/best.pt": "ours", "checkpoints/cvrp50/best.pt": "ours"}
LABELS.update({f"checkpoints/kool/{p}_50/epoch-99.pt": "Kool's" for p in ("tsp", "cvrp")})


def label(checkpoint: str) -> str:
    return LABELS.get(checkpoint, checkpoint)


def fmt(value, spec: str) -> str:
    return "" if value is None else format(value, spec)


def read_jsonl(name: str) -> list:
    path = os.path.join(HERE, name)
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def reference_note(env: str) -> str:
    with open(os.path.join(ROOT, "results", "reference", f"{env}_test.json")) as f:
        cache = json.load(f)
    settings = ", ".join(f"{k} {v}" for k, v in cache["settings"].items() if k != "seed")
    return f"{cache['solver'].split(' ')[0]} ({settings})"


def percent(value: float) -> str:
    """Three significant figures, at most two decimals: 0.05%, 9.09%, 13.4%, 151%."""
    return f"{value:.2f}%" if value < 10 else f"{value:.1f}%" if value < 100 else f"{value:.0f}%"


def gaps(by: dict) -> list:
    """The greedy (x8) gap of each problem and checkpoint against n: one row per problem and checkpoint."""
    sizes = sorted({int(env.lstrip("tscvrp")) for _, env, _ in by})
    columns = [f"{n} (trained)" if n == 50 else str(n) for n in sizes]  # the checkpoints are 50-node ones
    columns[0] = f"n = {columns[0]}"
    lines = ["| greedy gap (x8 gap) | " + " | ".join(columns) + " |", "|---|" + "---|" * len(sizes)]
    for problem in ("tsp", "cvrp"):
        for name in ("Kool's", "ours"):
            cells = []
            for n in sizes:
                greedy, aug = by.get((name, f"{problem}{n}", "greedy")), by.get((name, f"{problem}{n}", "aug"))
                cells.append(
                    f"{percent(greedy['gap_percent'])} ({percent(aug['gap_percent'])})" if greedy and aug else ""
                )
            lines.append(f"| {problem.upper()}, {name} | " + " | ".join(cells) + " |")
    return lines


def main():
    rows = read_jsonl("rows.jsonl")
    if not rows:
        sys.exit("no results/large_n/rows.jsonl: run `bash results/large_n/run.sh evaluate` first")
    by = {(label(r["checkpoint"]), r["env"], r["mode"]): r for r in rows}
    if sys.argv[1:] == ["gaps"]:
        print("\n".join(gaps(by)))
        return
    lines = [
        "### Kool's generator and test seed at growing n: 50-node checkpoints, ours and Kool et al.'s",
        "",
        "Ours: the shipped checkpoints/tsp50 and cvrp50 (POMO, trained on this CPU); Kool's: their pretrained",
        "tsp_50 and cvrp_50 (checkpoints/kool/). Gap = mean cost / mean reference cost - 1 over the same",
        "instances. Time and memory: one process per mode, 2 threads, fp32; peak memory is the process's",
        "resident high-water mark (Python, torch and the model included, ~250 MiB); instances per pass",
        "scaled by 100 / n above 100 nodes.",
        "",
        "| checkpoint | env | instances | reference | greedy gap | x8 gap | greedy s/instance | x8 s/instance | "
        "greedy peak MiB | x8 peak MiB |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    envs = sorted({r["env"] for r in rows}, key=lambda e: (e.rstrip("0123456789"), int(e.lstrip("tscvrp"))))
    for env in envs:
        for name in ("ours", "Kool's"):
            greedy, aug = by.get((name, env, "greedy")), by.get((name, env, "aug"))
            if not greedy or not aug:
                continue
            lines.append(
                f"| {name} | {env} | {greedy['instances']} | {reference_note(env)} | {greedy['gap_percent']:.2f}% | "
                f"{aug['gap_percent']:.2f}% | {1 / greedy['instances_per_s']:.4f} | {1 / aug['instances_per_s']:.4f} | "
                f"{greedy['peak_memory_mib']:.0f} | {aug['peak_memory_mib']:.0f} |"
            )
    for file, name in (("tsplib_large.jsonl", "ours"), ("tsplib_large_kool.jsonl", "Kool's")):
        tsplib = [r for r in read_jsonl(file) if "name" in r]
        if not tsplib:
            continue
        lines += [
            "",
            f"### TSPLIB, 280 to 1,002 nodes, {name} tsp50 checkpoint (gaps to the published optima, data/optima.json)",
            "",
            "| instance | nodes | optimum | greedy | greedy gap | x8 | x8 gap | greedy s | x8 s |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in sorted(tsplib, key=lambda r: r["nodes"]):
            c, g, t = r["costs"], r["gaps_percent"], r.get("seconds", {})
            lines.append(
                f"| {r['name']} | {r['nodes']} | {r['optimum']:.0f} | {c['greedy']:.0f} | {g['greedy']:.2f}% | "
                f"{c['aug']:.0f} | {g['aug']:.2f}% | {t.get('greedy', math.nan):.2f} | {t.get('aug', math.nan):.2f} |"
            )
    limits = read_jsonl("limits.jsonl")
    if limits:
        lines += [
            "",
            "### Where time and memory run out (limits.py: our tsp50 policy, one process per row, 2 threads, fp32)",
            "",
            "Added peak = the pass's resident high-water mark above the loaded process's. Attention if stored =",
            "one encoder layer's (instances, 8 heads, n, n) float32 scores, which the fused kernel (SDPA) does",
            "not store; scoring = one (B, 1, T = n, n) float32 tensor of the re-scoring pass; at batch 256 =",
            "the added peak x 256 / 8 (training memory is linear in the batch).",
            "",
            "| pass | n | instances | s/instance | added peak MiB | attention if stored, MiB | scoring MiB | at batch 256 GiB |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in limits:
            lines.append(
                f"| {r['kind']} | {r['n']} | {r['instances']} | {r['seconds_per_instance']:.3f} | "
                f"{r['peak_added_mib']:.0f} | {r['attention_scores_one_layer_mib']:.0f} | "
                f"{fmt(r.get('scoring_tensor_mib'), '.0f')} | {fmt(r.get('paper_batch_estimate_gib'), '.1f')} |"
            )
    print("\n".join(lines))  # the table on stdout only, so that a check can regenerate it without writing
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: no gap.png (pip install matplotlib)", file=sys.stderr)
        return
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colors = {("tsp", "ours"): "C0", ("tsp", "Kool's"): "C1", ("cvrp", "ours"): "C2", ("cvrp", "Kool's"): "C3"}
    for (problem, name), color in colors.items():
        for mode, style in (("greedy", "-o"), ("aug", "--s")):
            points = sorted(
                (int(r["env"][len(problem) :]), r["gap_percent"])
                for r in rows
                if r["env"].rstrip("0123456789") == problem and r["mode"] == mode and label(r["checkpoint"]) == name
            )
            if points:
                text = f"{problem.upper()}, {name}, {'greedy' if mode == 'greedy' else 'x8'}"
                ax.plot(*zip(*points), style, color=color, label=text, markersize=4)
    ax.axvline(50, color="grey", linewidth=0.8, linestyle=":")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks([20, 50, 100, 200, 500], ["20", "50\n(trained)", "100", "200", "500"])
    ax.set_xticks([], minor=True)
    ax.set_xlabel("n (nodes or customers)")
    ax.set_ylabel("gap to LKH / HGS (%)")
    ax.set_title("50-node checkpoints on 20 to 500 nodes")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(os.path.join(HERE, "gap.png"), dpi=120)
    print("wrote results/large_n/gap.png", file=sys.stderr)  # not into the redirected table


if __name__ == "__main__":
    main()
