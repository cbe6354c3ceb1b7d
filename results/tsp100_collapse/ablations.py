"""Epoch 1 of the paper-size REINFORCE tsp100 run (--rl4co, fp16) beside its ablations, each resumed
from the same state at the end of epoch 0 (results/tsp100_collapse/epoch0_state/) with one change:

    python results/tsp100_collapse/ablations.py > results/tsp100_collapse/paper_size/ablations.md

Runs (results/tsp100_collapse/runs/*/tsp100__reinforce__42__*): rl4co_fp16 (the run itself: eval mode
after epoch 0, fp16 with RL4CO's set-up), ablate_train_mode_fp16 (--no-rl4co-eval-mode),
ablate_eval_mode_fp32 (--dtype fp32), ablate_blend_baseline (--bl-warmup-epochs 2: epoch 1's
baseline is half the exponential average of the sampled costs, half the frozen policy's greedy
cost). First the run's epoch 0 every 40 batches, then epoch 1 every 5 batches per run: the sampled
cost, the baseline's, the share of positive advantages, the batch-norm drift (running mean against
the batch's own, in running standard deviations), the fp16 loss scale and the update norm (0 when the
GradScaler skipped the step).
"""

from curves import EPOCH_SIZE, load  # the sibling script's loader of these run folders

RUNS = {
    "rl4co_fp16": "--rl4co, fp16 (the run)",
    "ablate_train_mode_fp16": "train mode (--no-rl4co-eval-mode)",
    "ablate_eval_mode_fp32": "fp32 (--dtype fp32)",
    "ablate_blend_baseline": "half exponential baseline (--bl-warmup-epochs 2)",
}
TAGS = [
    ("charts/cost", "sampled cost", "{:.2f}"),
    ("diagnostics/baseline_cost", "baseline cost", "{:.2f}"),
    ("diagnostics/positive_advantages", "positive adv.", "{:.3f}"),
    ("diagnostics/bn_drift", "BN drift", "{:.3f}"),
    ("charts/loss_scale", "loss scale", "{:.0f}"),
    ("charts/update_norm", "update norm", "{:.4f}"),
]
BATCH = 256  # the paper's epoch: 390 batches of 256 and one of 160
BATCHES_PER_EPOCH = -(-EPOCH_SIZE // BATCH)  # 391


def scalars(name):
    run = load(name)
    if run is None:
        return None
    out = {}  # (epoch, batch) -> {tag: value}; step = training instances seen by the batch's end
    for tag, _, _ in TAGS:
        for step, value in run.get(tag, []):
            epoch, within = divmod(step - 1, EPOCH_SIZE)
            out.setdefault((epoch, within // BATCH), {})[tag] = value
    return out


def table(rows, label):
    print(f"| {label} | " + " | ".join(column for _, column, _ in TAGS) + " |")
    print("|---|" + "---|" * len(TAGS))
    for key, values in rows:
        cells = [fmt.format(values[tag]) if tag in values else "" for tag, _, fmt in TAGS]
        print(f"| {key} | " + " | ".join(cells) + " |")
    print()


main = scalars("rl4co_fp16")
if main is None:
    raise SystemExit("no run yet: bash results/tsp100_collapse/run.sh rl4co_fp16")
print("### Epoch 0 of the run (warm-up: exponential baseline, train mode), every 40 batches\n")
table([(f"0:{b}", main[0, b]) for b in range(0, BATCHES_PER_EPOCH, 40) if (0, b) in main], "epoch:batch")
for name, label in RUNS.items():
    run = scalars(name)
    if run is None:
        continue
    rows = [(f"1:{b}", run[1, b]) for b in range(0, BATCHES_PER_EPOCH, 5) if (1, b) in run]
    if rows:
        print(f"### Epoch 1, {label}\n")
        table(rows, "epoch:batch")
