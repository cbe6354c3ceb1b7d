"""Write report.md with the paper's Tables 1-3 and Figures 1-2 from a folder of run folders.

    python -m benchmarks.report runs/grid                  # -> runs/grid/report.md, fig1_*.png, fig2_*.png
    python -m benchmarks.report runs/grid_cpu --out report_cpu

Reads every `result.json` below the folder and, for the curves, the runs' TensorBoard event files
(`val/cost` against epochs, `val/cost_vs_updates` against gradient updates).
- Table 1: test cost of the best checkpoint at the grid's base epoch count (the smallest one found),
  mean +- sample std over seeds, lowest mean per column in bold; the paper's value beside ours.
- Table 2: gradient-update-matched: POMO and REINFORCE at 8x the base epochs against GRPO at the base
  epochs; and at the base epochs, GRPO's validation cost at the epoch whose gradient-update count is
  closest to POMO's at the base epochs (from its log, as the paper does).
- Table 3: the epoch of the best checkpoint per method (range over seeds).
- Figures (need matplotlib, optional): validation cost vs epoch and vs gradient updates, mean +- std
  band over seeds, one PNG per env and x-axis.
"""

import argparse
import glob
import json
import os
import statistics
from collections import defaultdict

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ORDER = ["grpo", "p3o", "pomo", "reinforce", "ppo"]
# "Baseline-Free Policy Optimization for NCO", Table 1 (mean, std over 2 seeds, 100 epochs, 10K greedy).
PAPER_TABLE1 = {
    "grpo": {"tsp50": (5.81, .00), "tsp100": (8.20, .07), "cvrp50": (10.98, .04), "cvrp100": (16.78, .04)},
    "p3o": {"tsp50": (5.88, .01), "tsp100": (8.41, .07), "cvrp50": (11.71, .17), "cvrp100": (18.47, .52)},
    "pomo": {"tsp50": (5.90, .00), "tsp100": (8.48, .01), "cvrp50": (11.23, .04), "cvrp100": (16.91, .02)},
    "reinforce": {"tsp50": (5.89, .00), "tsp100": (9.79, .00), "cvrp50": (11.25, .00), "cvrp100": (17.15, .01)},
    "ppo": {"tsp50": (5.90, .00), "tsp100": (8.97, .06), "cvrp50": (11.81, .12), "cvrp100": (19.54, .95)},
}
# Table 2 of the paper: (algorithm, epochs) -> test cost.
PAPER_TABLE2 = {"tsp100": {("pomo", 800): 8.07, ("grpo", 100): 8.20, ("reinforce", 800): 9.79, ("pomo", 100): 8.48,
                           ("reinforce", 100): 9.79, ("grpo", 12): 11.00},
                "cvrp100": {("pomo", 800): 16.51, ("grpo", 100): 16.78, ("reinforce", 800): 16.59,
                            ("pomo", 100): 16.91, ("reinforce", 100): 17.15, ("grpo", 12): 21.09}}
# Table 3 of the paper (TSP-100): best epoch, test cost.
PAPER_TABLE3 = {"grpo": ("97-99/100", 8.20), "pomo": ("94-98/100", 8.48), "p3o": ("94-95/100", 8.41),
                "ppo": ("9-18/100", 8.97), "reinforce": ("0/800", 9.79)}
# Kool et al. 2019, Table 1: near-optimal references and the AM (greedy) on the same 10K test sets.
LITERATURE = {"tsp20": (3.84, 3.85), "tsp50": (5.70, 5.80), "tsp100": (7.76, 8.12),
              "cvrp20": (6.14, 6.40), "cvrp50": (10.38, 10.98), "cvrp100": (15.65, 16.80)}


def load_runs(root):
    runs = []
    for path in sorted(glob.glob(os.path.join(root, "**", "result.json"), recursive=True)):
        with open(path) as f:
            result = json.load(f)
        result["path"] = os.path.dirname(path)
        result["epochs"] = result["args"]["epochs"]
        runs.append(result)
    return runs


def curves(run_path):
    """{'epoch': [(epoch, val)], 'updates': [(updates, val)]} from a run's event files."""
    events = EventAccumulator(run_path)
    events.Reload()
    tags = events.Tags()["scalars"]
    get = lambda tag: [(e.step, e.value) for e in events.Scalars(tag)] if tag in tags else []  # noqa: E731
    return {"epoch": get("val/cost"), "updates": get("val/cost_vs_updates")}


def env_key(env):
    return (not env.startswith("tsp"), int("".join(c for c in env if c.isdigit())))


def mean_std(values):
    return statistics.mean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def fmt(values, bold=False):
    mean, std = mean_std(values)
    text = f"{mean:.3f} ± {std:.3f}" if len(values) > 1 else f"{mean:.3f} (1 seed)"
    return f"**{text}**" if bold else text


def table1(runs, base_epochs, envs):
    cells = defaultdict(list)  # (algo, env) -> test costs over seeds
    for run in runs:
        if run["epochs"] == base_epochs:
            cells[run["algorithm"], run["env"]].append(run["test_cost"])
    algos = [a for a in ORDER if any((a, e) in cells for e in envs)]
    best = {e: min((statistics.mean(cells[a, e]), a) for a in algos if (a, e) in cells)[1]
            for e in envs if any((a, e) in cells for a in algos)}
    lines = [f"### Table 1: test cost at {base_epochs} epochs (mean ± sample std over seeds, greedy; best per column bold)",
             "", "| method | " + " | ".join(envs) + " |", "|---|" + "---|" * len(envs)]
    for algo in algos:
        row = [fmt(cells[algo, e], best.get(e) == algo) if (algo, e) in cells else "–" for e in envs]
        lines.append(f"| {algo} | " + " | ".join(row) + " |")
    lit = [e for e in envs if e in LITERATURE]
    if lit:
        lines.append("| *Concorde / LKH-3 (Kool et al. 2019)* | " + " | ".join(
            f"{LITERATURE[e][0]:.2f}" if e in LITERATURE else "–" for e in envs) + " |")
        lines.append("| *AM greedy (Kool et al. 2019)* | " + " | ".join(
            f"{LITERATURE[e][1]:.2f}" if e in LITERATURE else "–" for e in envs) + " |")
    paper_envs = [e for e in envs if e in PAPER_TABLE1["grpo"]]
    if paper_envs and base_epochs == 100:
        lines += ["", "Ours beside the paper (paper mean ± std; difference of means, ours - paper):", "",
                  "| method | " + " | ".join(f"{e} paper | {e} ours - paper" for e in paper_envs) + " |",
                  "|---|" + "---|---|" * len(paper_envs)]
        for algo in algos:
            row = []
            for e in paper_envs:
                paper_mean, paper_std = PAPER_TABLE1[algo][e]
                diff = f"{statistics.mean(cells[algo, e]) - paper_mean:+.3f}" if (algo, e) in cells else "–"
                row += [f"{paper_mean:.2f} ± {paper_std:.2f}", diff]
            lines.append(f"| {algo} | " + " | ".join(row) + " |")
    return lines, cells


def table2(runs, base_epochs, cells):
    matched = 8 * base_epochs
    matched_envs = sorted({r["env"] for r in runs if r["epochs"] == matched}, key=env_key)
    if not matched_envs:
        return [f"### Table 2: no gradient-update-matched runs ({matched} epochs) found"]
    long = defaultdict(list)
    for run in runs:
        if run["epochs"] == matched:
            long[run["algorithm"], run["env"]].append(run["test_cost"])
    lines = ["### Table 2: gradient-update-matched (test cost; GRPO at low budget: validation cost from its log)", "",
             "| updates | method | epochs | " + " | ".join(matched_envs) + " |",
             "|---|---|---|" + "---|" * len(matched_envs)]
    show = lambda values: fmt(values) if values else "–"  # noqa: E731
    for algo, epochs, source in [("pomo", matched, long), ("grpo", base_epochs, cells), ("reinforce", matched, long)]:
        lines.append(f"| ~{8}x | {algo} | {epochs} | " + " | ".join(show(source.get((algo, e))) for e in matched_envs) + " |")
    for algo in ("pomo", "reinforce"):
        lines.append(f"| ~1x | {algo} | {base_epochs} | " + " | ".join(show(cells.get((algo, e))) for e in matched_envs) + " |")
    row = []
    for e in matched_envs:
        pomo_updates = [r["gradient_updates"] for r in runs if r["algorithm"] == "pomo" and r["env"] == e
                        and r["epochs"] == base_epochs]
        grpo_runs = [r for r in runs if r["algorithm"] == "grpo" and r["env"] == e and r["epochs"] == base_epochs]
        if not pomo_updates or not grpo_runs:
            row.append("–")
            continue
        target, picks = statistics.mean(pomo_updates), []
        for run in grpo_runs:
            points = curves(run["path"])
            (updates, cost), epoch = min(zip(points["updates"], [s for s, _ in points["epoch"]]),
                                         key=lambda p: abs(p[0][0] - target))
            picks.append((cost, epoch, updates))
        epochs = sorted({p[1] for p in picks})
        row.append(f"{fmt([p[0] for p in picks])} (val, epoch {'/'.join(str(x) for x in epochs)}, "
                   f"{int(statistics.mean(p[2] for p in picks))} updates)")
    lines.append("| ~1x | grpo | matched | " + " | ".join(row) + " |")
    paper = [e for e in matched_envs if e in PAPER_TABLE2]
    if paper and base_epochs == 100:
        lines += ["", "The paper's Table 2: " + "; ".join(
            f"{e}: " + ", ".join(f"{a} {ep} ep. {v:.2f}" for (a, ep), v in PAPER_TABLE2[e].items()) for e in paper)]
    return lines


def table3(runs, envs):
    lines = ["### Table 3: epoch of the best checkpoint (range over seeds) and its test cost", "",
             "| env | method | best epoch | test cost |", "|---|---|---|---|"]
    groups = defaultdict(list)
    for run in runs:
        groups[run["env"], run["algorithm"], run["epochs"]].append(run)
    for (env, algo, epochs), group in sorted(groups.items(), key=lambda g: (env_key(g[0][0]), ORDER.index(g[0][1])
                                                                           if g[0][1] in ORDER else 9, g[0][2])):
        best = sorted(r["best_epoch"] for r in group)
        span = f"{best[0]}" if best[0] == best[-1] else f"{best[0]}-{best[-1]}"
        lines.append(f"| {env} | {algo} | {span}/{epochs} | {fmt([r['test_cost'] for r in group])} |")
    if "tsp100" in envs:
        lines += ["", "The paper's Table 3 (TSP-100): " + "; ".join(
            f"{a} {e} ({c:.2f})" for a, (e, c) in PAPER_TABLE3.items())]
    return lines


def figures(runs, out_dir, envs):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np
    except ImportError:
        return ["(Figures skipped: `pip install matplotlib` to draw them.)"]
    lines, colors = [], {"grpo": "tab:red", "p3o": "tab:orange", "pomo": "tab:blue", "reinforce": "tab:purple",
                         "ppo": "tab:green"}
    for axis, figure in (("epoch", "fig1"), ("updates", "fig2")):
        for env in envs:
            fig, ax = plt.subplots(figsize=(6, 4))
            groups = defaultdict(list)
            for run in runs:
                if run["env"] == env:
                    groups[run["algorithm"], run["epochs"]].append(curves(run["path"])[axis])
            for (algo, epochs), series in sorted(groups.items(), key=lambda g: (ORDER.index(g[0][0]) if g[0][0] in ORDER else 9, g[0][1])):
                length = min(len(s) for s in series)
                if length == 0:
                    continue
                x = np.array([p[0] for p in series[0][:length]], dtype=float)
                y = np.array([[p[1] for p in s[:length]] for s in series])
                mean, std = y.mean(0), y.std(0)
                ax.plot(x, mean, label=f"{algo} ({epochs} ep.)", color=colors.get(algo),
                        linestyle="-" if epochs == min(r["epochs"] for r in runs) else "--")
                ax.fill_between(x, mean - std, mean + std, color=colors.get(algo), alpha=0.2)
            ax.set_xlabel("epoch" if axis == "epoch" else "gradient updates")
            ax.set_ylabel("validation cost (greedy)")
            ax.set_title(f"{env}: validation cost vs {'epoch' if axis == 'epoch' else 'gradient updates'}")
            ax.legend(fontsize=8)
            name = f"{figure}_{env}.png"
            fig.tight_layout()
            fig.savefig(os.path.join(out_dir, name), dpi=110)
            plt.close(fig)
            lines.append(f"![{env} vs {axis}]({name})")
    return lines


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", help="folder with the run folders (e.g. runs/grid)")
    parser.add_argument("--out", help="output folder (default: the root)")
    opts = parser.parse_args()
    runs = load_runs(opts.root)
    if not runs:
        raise SystemExit(f"error: no result.json below {opts.root!r}: run benchmarks/grid.py first")
    out_dir = opts.out or opts.root
    os.makedirs(out_dir, exist_ok=True)
    base_epochs = min(r["epochs"] for r in runs)
    envs = sorted({r["env"] for r in runs}, key=env_key)
    lines1, cells = table1(runs, base_epochs, envs)
    text = [f"# Report: {len(runs)} runs in {opts.root}", "", *lines1, "", *table2(runs, base_epochs, cells), "",
            *table3(runs, envs), "", "### Figures", "", *figures(runs, out_dir, envs), ""]
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write("\n".join(text))
    print(f"wrote {os.path.join(out_dir, 'report.md')} ({len(runs)} runs)")


if __name__ == "__main__":
    main()
