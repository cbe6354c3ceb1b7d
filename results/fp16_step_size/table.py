"""The fp16 step-size table and figure, from the runs of results/fp16_step_size/run.sh.

    python results/fp16_step_size/table.py > results/fp16_step_size/table.md   # and update_norm.png with matplotlib

Per epoch and run: the mean update norm (`charts/update_norm`: the L2 norm of the weights' change over
a batch's 8 updates), the clipped runs' norm over the unclipped ones', the GradScaler's loss scale at
the epoch's end, the mean pre-clip gradient norm (`losses/grad_norm`: loss-scaled where the clip acts
on loss-scaled gradients; batches with a non-finite norm, the GradScaler's overflows, left out) and
the greedy validation cost; then each run's test cost.
"""

import glob
import json
import math
import os
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

HERE = os.path.dirname(os.path.abspath(__file__))
RUNS = [(algo, clip) for algo in ("ppo", "grpo") for clip in ("scaled", "unscaled")]


def load(algo, clip):
    """(scalars, result or None) of the run's folder: the finished one if there is one, else the newest."""
    paths = sorted(glob.glob(os.path.join(HERE, "runs", f"{algo}_{clip}", "tsp20__*")), reverse=True)
    paths.sort(key=lambda path: not os.path.exists(os.path.join(path, "result.json")))  # stable: finished first
    if not paths:
        return None
    events = EventAccumulator(paths[0])
    events.Reload()
    scalars = {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}
    result_path = os.path.join(paths[0], "result.json")
    result = json.load(open(result_path)) if os.path.exists(result_path) else None
    return scalars, result


def per_epoch(scalars, tag, train_size, how="mean"):
    """The epoch's mean (or last value) of a per-batch scalar; batches whose value is not finite
    (an fp16 overflow the GradScaler skipped) do not count."""
    values = {}
    for step, value in scalars.get(tag, []):
        if math.isfinite(value):
            values.setdefault((step - 1) // train_size, []).append(value)
    return {e: (sum(v) / len(v) if how == "mean" else v[-1]) for e, v in sorted(values.items())}


runs = {key: load(*key) for key in RUNS}
# the epoch size the runs were made with (run.sh), from a finished run's flags
train_size = next((run[1]["args"]["train_size"] for run in runs.values() if run and run[1]), 6400)
print("| algorithm | epoch | update norm, clip of scaled grads | update norm, clip of true grads | ratio "
      "| loss scale (end) | grad norm, scaled / true clip | val cost, scaled / true clip |")  # fmt: skip
print("|---|---|---|---|---|---|---|---|")
for algo in ("ppo", "grpo"):
    scaled, unscaled = runs[algo, "scaled"], runs[algo, "unscaled"]
    if scaled is None or unscaled is None:
        print(f"| {algo} | (not run) | | | | | | |")
        continue
    s_norm, u_norm = (per_epoch(r[0], "charts/update_norm", train_size) for r in (scaled, unscaled))
    scale = per_epoch(scaled[0], "charts/loss_scale", train_size, "last")
    s_grad, u_grad = (per_epoch(r[0], "losses/grad_norm", train_size) for r in (scaled, unscaled))
    s_val, u_val = (dict(r[0].get("val/cost", [])) for r in (scaled, unscaled))
    for epoch in sorted(set(s_norm) & set(u_norm)):
        print(
            f"| {algo} | {epoch} | {s_norm[epoch]:.4f} | {u_norm[epoch]:.4f} | {s_norm[epoch] / u_norm[epoch]:.2f} "
            f"| {scale.get(epoch, float('nan')):.0f} | {s_grad[epoch]:.3g} / {u_grad[epoch]:.3g} "
            f"| {s_val.get(epoch, float('nan')):.4f} / {u_val.get(epoch, float('nan')):.4f} |"
        )
print()
print("| run | test cost (2,000 of Kool's tsp20) | gradient updates | fp16 skipped steps |")
print("|---|---|---|---|")
for (algo, clip), run in runs.items():
    if run and run[1]:
        r = run[1]
        cells = f"{r['test_cost']:.4f} | {r['gradient_updates']} | {r['scaler_skips']}"
        print(f"| {algo}, clip of {'true' if clip == 'unscaled' else clip} gradients | {cells} |")
try:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
except ImportError:
    print("(no figure: matplotlib is not installed; pip install matplotlib)", file=sys.stderr)
    sys.exit()  # the table is complete: not a failure
fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
for ax, algo in zip(axes, ("ppo", "grpo")):
    for clip, style in (("scaled", "-"), ("unscaled", "--")):
        run = runs[algo, clip]
        if run is None:
            continue
        updates = dict(run[0]["charts/gradient_updates"])
        points = [(updates[step], value) for step, value in run[0]["charts/update_norm"] if step in updates]
        label = "clip of loss-scaled gradients (RL4CO)" if clip == "scaled" else "clip of true gradients"
        ax.plot(*zip(*points), style, label=label)
    ax.set_title(f"{algo.upper()} --rl4co, fp16, tsp20")
    ax.set_xlabel("gradient updates")
    ax.set_yscale("log")
    ax.legend()
axes[0].set_ylabel("update norm per batch (L2 of the weights' change)")
fig.tight_layout()
fig.savefig(os.path.join(HERE, "update_norm.png"), dpi=110)
print(f"wrote {os.path.join(HERE, 'update_norm.png')}", file=sys.stderr)  # not into the table when stdout is redirected
