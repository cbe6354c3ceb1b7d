"""Per-epoch summary and per-batch curves of the paper-size REINFORCE tsp100 runs (run.sh's (a) and (b),
and the epoch-1 ablations of ablations.py), from their TensorBoard logs:

    python results/tsp100_collapse/curves.py > results/tsp100_collapse/paper_size/epochs.md   # matplotlib: curves.png

Per run and epoch: batches logged, greedy validation cost (10,000 of Kool's validation instances), the
frozen baseline's greedy cost and whether the baseline was replaced, the sampled training cost (mean,
max, mean of the last 20 batches), the batch-norm drift (mean and max: the running mean against the
batch's own, in running standard deviations), the share of positive advantages, the saturated logits
(|tanh| > 0.99, measured at the epoch's end), the gradient norm before clipping (median and max over the
finite ones: a step the GradScaler skips has an infinite one), the update norm (the norm of the
parameter change, median over the steps taken) and, under fp16, the loss scale at the epoch's end and the steps the
GradScaler skipped in the epoch, and the share of the training pass's feasible logits at +10 in fp16 with the
share of steps where two or more sit there (logged since --rl4co-fp16-logits). The figure: sampled cost, batch-norm drift and gradient norm per batch.
"""

import glob
import math
import os
import statistics
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

HERE = os.path.dirname(os.path.abspath(__file__))
EPOCH_SIZE, QUARTER_EPOCH_SIZE = 100_000, 25_600  # training instances per epoch
RUNS = {  # run folder: (label, instances per epoch); the quarter-size reruns are in the table, not the figure
    "rl4co_fp16": ("(a) --rl4co, fp16", EPOCH_SIZE),
    "textbook_fp32": ("(b) textbook, fp32", EPOCH_SIZE),
    "rl4co_fp32": ("(c) --rl4co, fp32", EPOCH_SIZE),
    "ablate_train_mode_fp16": ("(a) from epoch 0, train mode", EPOCH_SIZE),
    "ablate_eval_mode_fp32": ("(a) from epoch 0, fp32", EPOCH_SIZE),
    "ablate_blend_baseline": ("(a) from epoch 0, --bl-warmup-epochs 2", EPOCH_SIZE),
    "train_mode_fp16": ("(a) from epoch 0, train mode, to epoch 3", EPOCH_SIZE),
    "fp16_logits_fp32": ("(a) from epoch 0, fp32, --rl4co-fp16-logits", EPOCH_SIZE),
    "fp32_control": ("(a) from epoch 0, fp32, to epoch 3", EPOCH_SIZE),
    "quarter_rl4co": ("quarter size, --rl4co, fp32", QUARTER_EPOCH_SIZE),
    "quarter_textbook": ("quarter size, textbook, fp32", QUARTER_EPOCH_SIZE),
}


def load(name):
    paths = glob.glob(os.path.join(HERE, "runs", name, "tsp100__reinforce__42__*"))
    if not paths:
        return None
    events = EventAccumulator(paths[0], size_guidance={"scalars": 0})  # 0: keep every point
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def per_batch(run, tag, epoch, epoch_size):
    """The values of a per-batch tag in one epoch (step = training instances seen at the batch's end)."""
    return [v for step, v in run.get(tag, []) if (step - 1) // epoch_size == epoch]


def per_epoch(run, tag, epoch):
    """A per-epoch tag's value (step = the epoch), or None."""
    values = [v for step, v in run.get(tag, []) if step == epoch]
    return values[-1] if values else None


def fmt(value, spec):
    return "" if value is None else format(value, spec)


def top_share(run, epoch, epoch_size) -> str:
    """The training pass's feasible logits at +10 in fp16 and the steps with two or more there (LogitStats):
    mean (max) over the epoch's batches, in percent; blank for the runs logged before these diagnostics."""
    share = per_batch(run, "diagnostics/saturated_positive", epoch, epoch_size)
    ties = per_batch(run, "diagnostics/saturated_ties", epoch, epoch_size)
    if not share:
        return ""
    percent = lambda v: f"{100 * statistics.mean(v):.3f}% ({100 * max(v):.3f}%)"  # noqa: E731
    return f"{percent(share)} / {percent(ties)}"


def main():
    lines = [
        "| run | epoch | batches | val cost | baseline (replaced) | sampled cost: mean / max / last 20 | "
        "BN drift: mean / max | positive adv. | saturated logits | grad norm: median / max | update norm: median | "
        "loss scale (skips) | logits at +10: share / tied steps, mean (max) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    runs = {name: load(name) for name in RUNS}
    for name, (label, epoch_size) in RUNS.items():
        run = runs[name]
        if run is None:
            continue
        epochs = sorted({(step - 1) // epoch_size for step, _ in run.get("charts/cost", [])})
        for epoch in epochs:
            cost = per_batch(run, "charts/cost", epoch, epoch_size)
            drift = per_batch(run, "diagnostics/bn_drift", epoch, epoch_size)
            positive = per_batch(run, "diagnostics/positive_advantages", epoch, epoch_size)
            finite = [g for g in per_batch(run, "losses/grad_norm", epoch, epoch_size) if math.isfinite(g)]
            update = [u for u in per_batch(run, "charts/update_norm", epoch, epoch_size) if u > 0]  # 0: a skipped step
            scale, skips = (
                per_batch(run, "charts/loss_scale", epoch, epoch_size),
                per_batch(run, "charts/scaler_skips", epoch, epoch_size),
            )
            before = per_batch(run, "charts/scaler_skips", epoch - 1, epoch_size)
            skipped = (skips[-1] - (before[-1] if before else 0)) if skips else None
            replaced = per_epoch(run, "baseline/updated", epoch)
            baseline = per_epoch(run, "baseline/baseline_cost", epoch)
            lines.append(
                f"| {label} | {epoch} | {len(cost)} | {fmt(per_epoch(run, 'val/cost', epoch), '.3f')} | "
                f"{fmt(baseline, '.3f')}{'' if replaced is None else (' (yes)' if replaced else ' (no)')} | "
                f"{statistics.mean(cost):.2f} / {max(cost):.2f} / {statistics.mean(cost[-20:]):.2f} | "
                f"{statistics.mean(drift):.3f} / {max(drift):.3f} | {100 * statistics.mean(positive):.1f}% | "
                f"{fmt(per_epoch(run, 'diagnostics/saturated_logits', epoch), '.3f')} | "
                f"{statistics.median(finite):.1f} / {max(finite):.1f} | {statistics.median(update):.4f} | "
                + (f"{scale[-1]:.0f} ({skipped:.0f})" if scale and scale[-1] != 1 else "fp32")
                + f" | {top_share(run, epoch, epoch_size)} |"
            )
    print("\n".join(lines))  # the table on stdout only, so that a check can regenerate it without writing
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: no curves.png", file=sys.stderr)
        return
    fig, (top, middle, bottom) = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for name, (label, epoch_size) in RUNS.items():
        run = runs[name]
        if run is None or epoch_size != EPOCH_SIZE:
            continue
        batches = lambda tag: [(step / EPOCH_SIZE, v) for step, v in run.get(tag, [])]  # noqa: E731 (epochs, value)
        top.plot(*zip(*batches("charts/cost")), linewidth=0.8, label=label)
        middle.plot(*zip(*batches("diagnostics/bn_drift")), linewidth=0.8, label=label)
        finite = [(x, g) for x, g in batches("losses/grad_norm") if math.isfinite(g)]
        bottom.plot(*zip(*finite), linewidth=0.6, label=label)
    top.set_ylabel("sampled training cost")
    top.set_ylim(8, 50)
    top.legend(fontsize=8)
    middle.set_ylabel("batch-norm drift (running std)")
    bottom.set_ylabel("gradient norm (before the clip at 1)")
    bottom.set_yscale("log")
    bottom.set_xlabel("epoch (391 batches each; the warm-up is epoch 0)")
    top.set_title("REINFORCE, tsp100, the paper's model, batch and epoch size (seed 42)")
    fig.tight_layout()
    os.makedirs(os.path.join(HERE, "paper_size"), exist_ok=True)
    fig.savefig(os.path.join(HERE, "paper_size", "curves.png"), dpi=120)
    print("wrote results/tsp100_collapse/paper_size/curves.png", file=sys.stderr)  # not into the redirected table


if __name__ == "__main__":
    main()
