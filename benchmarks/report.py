"""Write report.md with the paper's Tables 1-3 (and a Table 4 of time) and Figures 1-3 from a folder of
run folders.

    python -m benchmarks.report runs/grid                  # -> runs/grid/report.md, fig1/2/3_<env>.png
    python -m benchmarks.report results/cpu/runs --out results/cpu
    python -m benchmarks.report results/cpu/runs --stdout  # report.md's text on stdout, nothing written

Reads every `result.json` below the folder and, for the curves, the runs' TensorBoard event files
(`val/cost` against epochs, `val/cost_vs_updates` against gradient updates).
- Which configuration the runs used: the textbook defaults or `--rl4co` (the paper's RL4CO setup).
- Table 1: test cost of the best checkpoint at the grid's base epoch count (the smallest one found),
  mean +- sample std over seeds, lowest mean per column in bold; the paper's value beside ours.
  POMO has two rows: the best of its G greedy starts (its `test_cost`) and one greedy trajectory
  (`test_cost_single`), which is what every other row is.
- Table 2: gradient-update-matched: POMO and REINFORCE at 8x the base epochs against GRPO at the base
  epochs; and at the base epochs, GRPO's validation cost at the first epoch by whose end GRPO has
  made at least as many gradient updates as POMO made in all its base epochs (from its log): a
  ceiling rule, never the closest epoch below. At the paper's tsp100 numbers, where epochs 11 and
  12 are equally far from POMO's count, it gives epoch 12, as the paper reads it.
- Table 3: the epoch of the best checkpoint per method (range over seeds).
- Table 4: validation cost against wall-clock training time (`charts/wall_time_s`, per epoch): the
  best validation cost reached within 1/4, 1/2 and all of the shortest method's training time.
- Figures (need matplotlib, optional): validation cost vs epoch, vs gradient updates and vs hours of
  training, mean +- std band over seeds, one PNG per env and x-axis.
"""

import argparse
import glob
import json
import os
import statistics
import sys
from collections import defaultdict

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from benchmarks.checkpoints import run_folder_holder
from benchmarks.cli import ArgumentParser
from common import write_atomic

ORDER = ["grpo", "p3o", "pomo", "reinforce", "ppo"]
# "Baseline-Free Policy Optimization for NCO", Table 1 (mean, std over 2 seeds, 100 epochs, 10K greedy).
PAPER_TABLE1 = {
    "grpo": {"tsp50": (5.81, 0.00), "tsp100": (8.20, 0.07), "cvrp50": (10.98, 0.04), "cvrp100": (16.78, 0.04)},
    "p3o": {"tsp50": (5.88, 0.01), "tsp100": (8.41, 0.07), "cvrp50": (11.71, 0.17), "cvrp100": (18.47, 0.52)},
    "pomo": {"tsp50": (5.90, 0.00), "tsp100": (8.48, 0.01), "cvrp50": (11.23, 0.04), "cvrp100": (16.91, 0.02)},
    "reinforce": {"tsp50": (5.89, 0.00), "tsp100": (9.79, 0.00), "cvrp50": (11.25, 0.00), "cvrp100": (17.15, 0.01)},
    "ppo": {"tsp50": (5.90, 0.00), "tsp100": (8.97, 0.06), "cvrp50": (11.81, 0.12), "cvrp100": (19.54, 0.95)},
}
# Table 2 of the paper: (algorithm, epochs) -> test cost.
PAPER_TABLE2 = {
    "tsp100": {
        ("pomo", 800): 8.07,
        ("grpo", 100): 8.20,
        ("reinforce", 800): 9.79,
        ("pomo", 100): 8.48,
        ("reinforce", 100): 9.79,
        ("grpo", 12): 11.00,
    },
    "cvrp100": {
        ("pomo", 800): 16.51,
        ("grpo", 100): 16.78,
        ("reinforce", 800): 16.59,
        ("pomo", 100): 16.91,
        ("reinforce", 100): 17.15,
        ("grpo", 12): 21.09,
    },
}
# Table 3 of the paper (TSP-100): best epoch, test cost.
PAPER_TABLE3 = {
    "grpo": ("97-99/100", 8.20),
    "pomo": ("94-98/100", 8.48),
    "p3o": ("94-95/100", 8.41),
    "ppo": ("9-18/100", 8.97),
    "reinforce": ("0/800", 9.79),
}
# Kool et al. 2019, Table 1: near-optimal references and the AM (greedy) on the same 10K test sets.
LITERATURE = {
    "tsp20": (3.84, 3.85),
    "tsp50": (5.70, 5.80),
    "tsp100": (7.76, 8.12),
    "cvrp20": (6.14, 6.40),
    "cvrp50": (10.38, 10.98),
    "cvrp100": (15.65, 16.80),
}

POMO_FOOTNOTE = (
    "¹ POMO's `test_cost` is the best of its G greedy trajectories from forced starts (with `--augment`, "
    "of 8 transforms x G); every other row, and POMO's single-start row, is one greedy trajectory, and bold "
    'marks the best of those. The paper\'s POMO row (one "greedy" column for all five '
    "methods) is most likely RL4CO's logged `test/reward`, which for POMO is the *mean* over its G multi-start "
    "greedy trajectories (and over 8 augmentations at RL4CO's default `num_augment=8`), not their best: its "
    "TSP-50 value, 5.90, is worse than a single-trajectory AM's 5.80 (Kool et al.), which a best-of-4 hardly is. "
    "The source does not settle it: it depends on the metrics the paper's RL4CO config logged "
    "(docs/rl4co.md)."
)


def configuration(runs):
    """One line: which configuration the runs used (textbook defaults or --rl4co)."""
    flagged = sum(bool(r["args"].get("rl4co")) for r in runs)
    if flagged == 0:
        return f"Configuration: the textbook defaults (all {len(runs)} runs without --rl4co)."
    if flagged == len(runs):
        return f"Configuration: the paper's RL4CO setup (all {len(runs)} runs with --rl4co; docs/rl4co.md)."
    return (
        f"Configuration: MIXED, {flagged} of {len(runs)} runs with --rl4co: the tables mix two setups; "
        "keep each in a root of its own (benchmarks/grid.py --rl4co does)."
    )


def load_runs(root):
    runs = []
    for path in sorted(glob.glob(os.path.join(root, "**", "result.json"), recursive=True)):
        holder = run_folder_holder(os.path.dirname(path))
        if holder:  # a live process writes this run (e.g. extended with --resume): its result.json is old
            print(f"skipped {os.path.dirname(path)}: running (process {holder})", file=sys.stderr)
            continue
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
    hours = dict((epoch, seconds / 3600) for epoch, seconds in get("charts/wall_time_s"))
    time = [(hours[epoch], cost) for epoch, cost in get("val/cost") if epoch in hours]  # (hours, val)
    return {"epoch": get("val/cost"), "updates": get("val/cost_vs_updates"), "time": time}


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
    single = defaultdict(list)  # POMO: one greedy trajectory, like every other row
    for run in runs:
        if run["epochs"] == base_epochs:
            cells[run["algorithm"], run["env"]].append(run["test_cost"])
            if "test_cost_single" in run:
                single[run["algorithm"], run["env"]].append(run["test_cost_single"])
    algos = [a for a in ORDER if any((a, e) in cells for e in envs)]
    # Bold marks the best single greedy trajectory: POMO's best-of-G row takes no part.
    comparable = {
        (a, e): single[a, e] if a == "pomo" else costs
        for (a, e), costs in cells.items()
        if a != "pomo" or (a, e) in single
    }
    best = {
        e: min((statistics.mean(comparable[a, e]), a) for a in algos if (a, e) in comparable)[1]
        for e in envs
        if any((a, e) in comparable for a in algos)
    }
    augmented = any(r["args"].get("augment") for r in runs if r["algorithm"] == "pomo")
    pomo_label = "pomo (best of 8 transforms x G starts)¹" if augmented else "pomo (best of G starts)¹"
    lines = [
        f"### Table 1: test cost at {base_epochs} epochs (mean ± sample std over seeds, greedy; best per column bold)",
        "",
        "| method | " + " | ".join(envs) + " |",
        "|---|" + "---|" * len(envs),
    ]
    for algo in algos:
        row = [fmt(cells[algo, e], best.get(e) == algo and algo != "pomo") if (algo, e) in cells else "–" for e in envs]
        lines.append(f"| {pomo_label if algo == 'pomo' else algo} | " + " | ".join(row) + " |")
        if algo == "pomo" and any(("pomo", e) in single for e in envs):
            lines.append(
                "| pomo (single start)¹ | "
                + " | ".join(
                    fmt(single["pomo", e], best.get(e) == "pomo") if ("pomo", e) in single else "–" for e in envs
                )
                + " |"
            )
    lit = [e for e in envs if e in LITERATURE]
    if lit:
        lines.append(
            "| *Concorde / LKH-3 (Kool et al. 2019)* | "
            + " | ".join(f"{LITERATURE[e][0]:.2f}" if e in LITERATURE else "–" for e in envs)
            + " |"
        )
        lines.append(
            "| *AM greedy (Kool et al. 2019)* | "
            + " | ".join(f"{LITERATURE[e][1]:.2f}" if e in LITERATURE else "–" for e in envs)
            + " |"
        )
    paper_envs = [e for e in envs if e in PAPER_TABLE1["grpo"]]
    if paper_envs and base_epochs == 100:
        lines += [
            "",
            "Ours beside the paper (paper mean ± std; difference of means, ours - paper):",
            "",
            "| method | " + " | ".join(f"{e} paper | {e} ours - paper" for e in paper_envs) + " |",
            "|---|" + "---|---|" * len(paper_envs),
        ]
        for algo in algos:
            row = []
            for e in paper_envs:
                paper_mean, paper_std = PAPER_TABLE1[algo][e]
                diff = f"{statistics.mean(cells[algo, e]) - paper_mean:+.3f}" if (algo, e) in cells else "–"
                row += [f"{paper_mean:.2f} ± {paper_std:.2f}", diff]
            lines.append(f"| {algo} | " + " | ".join(row) + " |")
    if "pomo" in algos:
        lines += ["", POMO_FOOTNOTE]
    return lines, cells


def matched_epoch(updates_curve, epochs, target):
    """(val cost, epoch, updates) at the first epoch by whose end at least `target` gradient updates
    were made: GRPO is never granted fewer updates than POMO. Where two epochs are equally far from
    the target (100 POMO epochs of 391 batches = 39,100 updates; GRPO: 37,536 after epoch 11,
    40,664 after epoch 12) this picks the later one, epoch 12, as the paper reads it. A log that
    never reaches the target gives its last epoch."""
    points = [(cost, epoch, updates) for (updates, cost), epoch in zip(updates_curve, epochs)]
    return next((p for p in points if p[2] >= target), points[-1])


def table2(runs, base_epochs, cells):
    matched = 8 * base_epochs
    matched_envs = sorted({r["env"] for r in runs if r["epochs"] == matched}, key=env_key)
    if not matched_envs:
        return [f"### Table 2: no gradient-update-matched runs ({matched} epochs) found"]
    long = defaultdict(list)
    for run in runs:
        if run["epochs"] == matched:
            long[run["algorithm"], run["env"]].append(run["test_cost"])
    lines = [
        "### Table 2: gradient-update-matched (test cost; GRPO at low budget: validation cost from its log)",
        "",
        "| updates | method | epochs | " + " | ".join(matched_envs) + " |",
        "|---|---|---|" + "---|" * len(matched_envs),
    ]
    show = lambda values: fmt(values) if values else "–"  # noqa: E731
    for algo, epochs, source in [("pomo", matched, long), ("grpo", base_epochs, cells), ("reinforce", matched, long)]:
        lines.append(
            f"| ~{8}x | {algo} | {epochs} | " + " | ".join(show(source.get((algo, e))) for e in matched_envs) + " |"
        )
    for algo in ("pomo", "reinforce"):
        lines.append(
            f"| ~1x | {algo} | {base_epochs} | " + " | ".join(show(cells.get((algo, e))) for e in matched_envs) + " |"
        )
    lines_note = "POMO's rows are the best of its G starts (Table 1's footnote); the others one greedy trajectory."
    row = []
    for e in matched_envs:
        pomo_updates = [
            r["gradient_updates"]
            for r in runs
            if r["algorithm"] == "pomo" and r["env"] == e and r["epochs"] == base_epochs
        ]
        grpo_runs = [r for r in runs if r["algorithm"] == "grpo" and r["env"] == e and r["epochs"] == base_epochs]
        if not pomo_updates or not grpo_runs:
            row.append("–")
            continue
        target, picks = statistics.mean(pomo_updates), []
        for run in grpo_runs:
            points = curves(run["path"])
            picks.append(matched_epoch(points["updates"], [s for s, _ in points["epoch"]], target))
        epochs = sorted({p[1] for p in picks})
        row.append(
            f"{fmt([p[0] for p in picks])} (val, epoch {'/'.join(str(x) for x in epochs)}, "
            f"{int(statistics.mean(p[2] for p in picks))} updates)"
        )
    lines.append("| ~1x | grpo | matched | " + " | ".join(row) + " |")
    lines += ["", lines_note]
    paper = [e for e in matched_envs if e in PAPER_TABLE2]
    if paper and base_epochs == 100:
        lines += [
            "",
            "The paper's Table 2: "
            + "; ".join(
                f"{e}: " + ", ".join(f"{a} {ep} ep. {v:.2f}" for (a, ep), v in PAPER_TABLE2[e].items()) for e in paper
            ),
        ]
    return lines


def table3(runs, envs):
    lines = [
        "### Table 3: epoch of the best checkpoint (range over seeds) and its test cost",
        "",
        "| env | method | best epoch | test cost |",
        "|---|---|---|---|",
    ]
    groups = defaultdict(list)
    for run in runs:
        groups[run["env"], run["algorithm"], run["epochs"]].append(run)
    for (env, algo, epochs), group in sorted(
        groups.items(), key=lambda g: (env_key(g[0][0]), ORDER.index(g[0][1]) if g[0][1] in ORDER else 9, g[0][2])
    ):
        best = sorted(r["best_epoch"] for r in group)
        span = f"{best[0]}" if best[0] == best[-1] else f"{best[0]}-{best[-1]}"
        lines.append(f"| {env} | {algo} | {span}/{epochs} | {fmt([r['test_cost'] for r in group])} |")
    if "tsp100" in envs:
        lines += [
            "",
            "The paper's Table 3 (TSP-100): " + "; ".join(f"{a} {e} ({c:.2f})" for a, (e, c) in PAPER_TABLE3.items()),
        ]
    return lines


def machines(runs):
    """Where the runs' times come from (result.json's `machine`), in words: one machine and thread count,
    or a warning that the times compare runs made on different ones."""
    seen = {(m.get("cpu"), m.get("gpu"), m.get("threads")) for m in (r.get("machine") or {} for r in runs)}
    (cpu, gpu, threads), *others = seen
    if others or cpu is None or threads is None:
        return "on more than one machine or thread count (or not recorded): compare them with care"
    return f"on {gpu or cpu}, {threads} thread(s) per run"


def table4(runs, envs):
    """Best validation cost reached within a share of the shortest method's training time."""
    lines = [
        "### Table 4: validation cost against wall-clock training time (best val cost reached by then, "
        "mean over seeds)",
        "",
        f"Times are the runs' own (`charts/wall_time_s`), {machines(runs)}.",
        "",
        "| env | method | epochs | training minutes | by 1/4 | by 1/2 | by all of the shortest method's time |",
        "|---|---|---|---|---|---|---|",
    ]
    for env in envs:
        groups = defaultdict(list)
        for run in runs:
            if run["env"] == env:
                series = curves(run["path"])["time"]
                if series:
                    groups[run["algorithm"], run["epochs"]].append(series)
        if not groups:
            continue
        shortest = min(statistics.mean(s[-1][0] for s in group) for group in groups.values())
        for (algo, epochs), group in sorted(
            groups.items(), key=lambda g: (ORDER.index(g[0][0]) if g[0][0] in ORDER else 9, g[0][1])
        ):
            cells = []
            for share in (0.25, 0.5, 1.0):
                reached = [min((c for h, c in s if h <= share * shortest), default=None) for s in group]
                cells.append("–" if None in reached else f"{statistics.mean(reached):.3f}")
            total = statistics.mean(s[-1][0] for s in group)
            lines.append(f"| {env} | {algo} | {epochs} | {60 * total:.1f} | " + " | ".join(cells) + " |")
    return lines


def figures(runs, out_dir, envs):
    """Draws fig1/2/3_<env>.png into out_dir (validation cost against epochs, gradient updates and hours)
    where matplotlib is installed (optional), and returns the file names either way."""
    names = [f"{figure}_{env}.png" for figure in ("fig1", "fig2", "fig3") for env in envs]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np
    except ImportError:
        print("figures not drawn: `pip install matplotlib` to draw them", file=sys.stderr)
        return names
    colors = {"grpo": "tab:red", "p3o": "tab:orange", "pomo": "tab:blue", "reinforce": "tab:purple", "ppo": "tab:green"}
    labels = {"epoch": "epoch", "updates": "gradient updates", "time": "hours of training"}
    for axis, figure in (("epoch", "fig1"), ("updates", "fig2"), ("time", "fig3")):
        for env in envs:
            fig, ax = plt.subplots(figsize=(6, 4))
            groups = defaultdict(list)
            for run in runs:
                if run["env"] == env:
                    groups[run["algorithm"], run["epochs"]].append(curves(run["path"])[axis])
            for (algo, epochs), series in sorted(
                groups.items(), key=lambda g: (ORDER.index(g[0][0]) if g[0][0] in ORDER else 9, g[0][1])
            ):
                length = min(len(s) for s in series)
                if length == 0:
                    continue
                # Seeds share epochs and update counts, not times: the time axis is their mean.
                x = np.array([[p[0] for p in s[:length]] for s in series], dtype=float).mean(0)
                y = np.array([[p[1] for p in s[:length]] for s in series])
                mean, std = y.mean(0), y.std(0)
                ax.plot(
                    x,
                    mean,
                    label=f"{algo} ({epochs} ep.)",
                    color=colors.get(algo),
                    linestyle="-" if epochs == min(r["epochs"] for r in runs) else "--",
                )
                ax.fill_between(x, mean - std, mean + std, color=colors.get(algo), alpha=0.2)
            ax.set_xlabel(labels[axis])
            ax.set_ylabel("validation cost (greedy)")
            ax.set_title(f"{env}: validation cost vs {labels[axis]}")
            ax.legend(fontsize=8)
            name = f"{figure}_{env}.png"
            fig.tight_layout()
            fig.savefig(os.path.join(out_dir, name), dpi=110)
            plt.close(fig)
    return names


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", help="folder with the run folders (e.g. runs/grid)")
    parser.add_argument("--out", help="output folder for report.md and the figures (default: the root)")
    parser.add_argument("--stdout", action="store_true", help="print report.md's text instead; write nothing")
    opts = parser.parse_args()
    runs = load_runs(opts.root)
    if not runs:
        raise SystemExit(f"error: no result.json below {opts.root!r}: run benchmarks/grid.py first")
    base_epochs = min(r["epochs"] for r in runs)
    envs = sorted({r["env"] for r in runs}, key=env_key)
    lines1, cells = table1(runs, base_epochs, envs)
    text = [
        f"{len(runs)} runs in `{opts.root}`. {configuration(runs)}",
        "",
        *lines1,
        "",
        *table2(runs, base_epochs, cells),
        "",
        *table3(runs, envs),
        "",
        *table4(runs, envs),
    ]
    if opts.stdout:
        print("\n".join(text))
        return
    out_dir = opts.out or opts.root
    os.makedirs(out_dir, exist_ok=True)
    write_atomic(os.path.join(out_dir, "report.md"), lambda f: f.write("\n".join(text) + "\n"), mode="w")
    print(f"wrote {os.path.join(out_dir, 'report.md')} ({len(runs)} runs)")
    drawn = [name for name in figures(runs, out_dir, envs) if os.path.exists(os.path.join(out_dir, name))]
    if drawn:
        print(f"figures in {out_dir}: {', '.join(drawn)}")


if __name__ == "__main__":
    main()
