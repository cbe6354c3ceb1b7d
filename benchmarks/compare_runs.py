"""Put the validation curves of a few runs side by side: a markdown table and a PNG.

    python -m benchmarks.compare_runs runs/a runs/b --labels textbook rl4co --out results/tsp100_collapse

For each run folder: greedy validation cost per epoch (`val/cost`), the mean sampled training cost of
that epoch's batches (`charts/cost`), and the gradient updates by its end; then, where the runs logged
them (REINFORCE), the per-epoch means of the collapse diagnostics: the baseline's cost beside the
sampled cost, the share of positive advantages, batch-norm drift, gradient and update norms, the fp16
loss scale at the epoch's end, and the share of saturated logits. Epochs in progress count with the
batches logged so far. Writes `<out>/curves.md` and, with matplotlib installed (optional),
`<out>/val_cost.png`.
"""

import argparse
import os

import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from benchmarks.cli import ArgumentParser


def epoch_curves(run_path):
    """[(epoch, val cost, mean training cost of the epoch, gradient updates)] from a run's event files."""
    events = EventAccumulator(run_path)
    events.Reload()
    get = lambda tag: [(e.step, e.value) for e in events.Scalars(tag)]  # noqa: E731
    val, updates = get("val/cost"), get("val/cost_vs_updates")
    train = get("charts/cost")  # step = training instances seen
    train_size = torch.load(os.path.join(run_path, "last.pt"), map_location="cpu", weights_only=True)["args"][
        "train_size"
    ]
    rows = []
    for (epoch, cost), (update_count, _) in zip(val, updates):
        batch_costs = [c for seen, c in train if epoch * train_size < seen <= (epoch + 1) * train_size]
        rows.append((epoch, cost, sum(batch_costs) / max(1, len(batch_costs)), int(update_count)))
    return rows


DIAGNOSTICS = [  # (tag, column, how an epoch is summarised)
    ("charts/cost", "sampled cost", "mean"),
    ("diagnostics/baseline_cost", "baseline cost", "mean"),
    ("diagnostics/positive_advantages", "positive adv.", "mean"),
    ("diagnostics/bn_drift", "BN drift", "mean"),
    ("losses/grad_norm", "grad norm", "mean"),
    ("charts/update_norm", "update norm", "mean"),
    ("charts/loss_scale", "loss scale", "last"),
    ("charts/scaler_skips", "fp16 skips", "last"),
]


def epoch_diagnostics(run_path) -> list:
    """[(label, [value per epoch])] of the DIAGNOSTICS a run logged, epochs by its batches' steps."""
    events = EventAccumulator(run_path)
    events.Reload()
    tags = set(events.Tags()["scalars"])
    args = torch.load(os.path.join(run_path, "last.pt"), map_location="cpu", weights_only=True)["args"]
    out = []
    for tag, label, how in DIAGNOSTICS:
        if tag not in tags:
            continue
        per_epoch = {}
        for e in events.Scalars(tag):
            per_epoch.setdefault((e.step - 1) // args["train_size"], []).append(e.value)
        values = [sum(v) / len(v) if how == "mean" else v[-1] for _, v in sorted(per_epoch.items())]
        out.append((label, values))
    if "diagnostics/saturated_logits" in tags:
        out.append(("saturated logits", [e.value for e in events.Scalars("diagnostics/saturated_logits")]))
    return out


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="run folders (runs/<run_name>)")
    parser.add_argument("--labels", nargs="*", default=None, help="one label per run (default: the folder names)")
    parser.add_argument("--out", required=True, help="output folder")
    opts = parser.parse_args()
    labels = opts.labels or [os.path.basename(os.path.normpath(r)) for r in opts.runs]
    if len(labels) != len(opts.runs):
        raise SystemExit(f"error: {len(labels)} labels for {len(opts.runs)} runs: give one label per run")
    curves = {label: epoch_curves(run) for label, run in zip(labels, opts.runs)}
    os.makedirs(opts.out, exist_ok=True)
    epochs = max(len(rows) for rows in curves.values())
    lines = [
        "| epoch | " + " | ".join(f"{label}: val cost (train cost)" for label in labels) + " | updates |",
        "|---|" + "---|" * len(labels) + "---|",
    ]
    for e in range(epochs):
        cells = [f"{rows[e][1]:.3f} ({rows[e][2]:.2f})" if e < len(rows) else "–" for rows in curves.values()]
        updates = next(rows[e][3] for rows in curves.values() if e < len(rows))
        lines.append(f"| {e} | " + " | ".join(cells) + f" | {updates} |")
    for label, run in zip(labels, opts.runs):
        diagnostics = epoch_diagnostics(run)
        if len(diagnostics) > 1:
            lines += ["", f"{label}: per epoch (means over its batches)", ""]
            lines += ["| epoch | " + " | ".join(name for name, _ in diagnostics) + " |"]
            lines += ["|---|" + "---|" * len(diagnostics)]
            for e in range(max(len(values) for _, values in diagnostics)):
                cells = [f"{values[e]:.4g}" if e < len(values) else "–" for _, values in diagnostics]
                lines.append(f"| {e} | " + " | ".join(cells) + " |")
    with open(os.path.join(opts.out, "curves.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(figure skipped: pip install matplotlib)")
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, rows in curves.items():
        (line,) = ax.plot([r[0] for r in rows], [r[1] for r in rows], marker="o", label=f"{label}: validation (greedy)")
        ax.plot(
            [r[0] for r in rows],
            [r[2] for r in rows],
            linestyle="--",
            alpha=0.6,
            color=line.get_color(),
            label=f"{label}: training (sampled)",
        )
    ax.set_xlabel("epoch")
    ax.set_ylabel("cost")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(opts.out, "val_cost.png"), dpi=110)
    print(f"wrote {os.path.join(opts.out, 'curves.md')} and val_cost.png")


if __name__ == "__main__":
    main()
