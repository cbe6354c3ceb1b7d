"""Per-epoch greedy validation cost, RL4CO 0.7.0 itself (driver.py's epochs.jsonl) beside our
`reinforce.py --rl4co` runs (their TensorBoard `val/cost`, step = epoch), on the same 10,000 instances of
Kool's seed-4321 validation set; for RL4CO also its own validation set and its rollout baseline's decision
(replaced or kept, with the one-sided p-value of its paired t-test); for both the sampled training cost per
epoch, mean and max over the batches run (a partly run epoch shows its batches so far). Does not import rl4co.

    python results/rl4co_tsp100/table.py > results/rl4co_tsp100/table.md

A run whose folder does not exist (yet) is left out.
"""

import glob
import json
import os
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))  # common.py, at the root (as in results/large_n)
from common import fail  # noqa: E402

COLLAPSE = os.path.join(HERE, "..", "tsp100_collapse", "runs")
EPOCH_SIZE = 100_000  # our runs' training instances per epoch (the paper's, and driver.py's default)
RUNS = [  # (label, folder): a folder with epochs.jsonl is RL4CO's, one with event files ours
    ("RL4CO 0.7.0, fp32, seed 42", os.path.join(HERE, "runs", "seed42")),
    ("ours --rl4co, fp32, seed 42", os.path.join(COLLAPSE, "rl4co_fp32")),
    ("ours --rl4co, fp16, seed 42", os.path.join(COLLAPSE, "rl4co_fp16")),
]


def sampled(costs_by_epoch: dict) -> dict:
    """{epoch: "mean / max (batches)"} of the per-batch sampled training cost: where a jump shows first."""
    return {e: f"{sum(c) / len(c):.2f} / {max(c):.2f} ({len(c)})" for e, c in sorted(costs_by_epoch.items())}


def rl4co_columns(label: str, path: str) -> dict:
    """{column: {epoch: text}} from driver.py's epochs.jsonl and batches.jsonl."""
    with open(os.path.join(path, "epochs.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    costs = {}
    if os.path.exists(os.path.join(path, "batches.jsonl")):
        with open(os.path.join(path, "batches.jsonl")) as f:
            for line in f:
                batch = json.loads(line)
                costs.setdefault(batch["epoch"], []).append(-batch["reward"])
    decision = lambda r: f"{'replaced' if r['bl_replaced'] else 'kept'} ({r['bl_p_one_sided']:.3f})"  # noqa: E731
    return {
        f"{label}: Kool val": {r["epoch"]: f"{r['kool_val_cost']:.3f}" for r in rows},
        f"{label}: own val": {r["epoch"]: f"{r['val_cost']:.3f}" for r in rows},
        f"{label}: baseline (p)": {r["epoch"]: decision(r) for r in rows},
        f"{label}: sampled cost, mean / max (batches)": sampled(costs),
    }


def ours_columns(label: str, path: str) -> dict:
    """{column: {epoch: text}} from the `val/cost` of the event files under `path` (one run's folder)."""
    folders = sorted(
        {os.path.dirname(p) for p in glob.glob(os.path.join(path, "**", "events.out.tfevents.*"), recursive=True)}
    )
    if len(folders) != 1:
        fail(f"{path} holds event files in {len(folders)} folders: expected one run's")
    events = EventAccumulator(folders[0], size_guidance={"scalars": 0})  # 0: keep every point
    events.Reload()
    costs = {}
    for e in events.Scalars("charts/cost"):  # step: training instances at the batch's end
        costs.setdefault((e.step - 1) // EPOCH_SIZE, []).append(e.value)
    # A resumed run may log an epoch twice: its last value stands, as in curves.py.
    return {
        f"{label}: Kool val": {e.step: f"{e.value:.3f}" for e in events.Scalars("val/cost")},
        f"{label}: sampled cost, mean / max (batches)": sampled(costs),
    }


def table(runs: list) -> str:
    columns = {}
    for label, path in runs:
        if os.path.exists(os.path.join(path, "epochs.jsonl")):
            columns.update(rl4co_columns(label, path))
        elif os.path.isdir(path):
            columns.update(ours_columns(label, path))
    epochs = sorted({epoch for values in columns.values() for epoch in values})
    lines = ["| epoch | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for epoch in epochs:
        lines.append(f"| {epoch} | " + " | ".join(values.get(epoch, "") for values in columns.values()) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(table(RUNS), end="")  # on stdout only, so that a check can regenerate it without writing
