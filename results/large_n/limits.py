"""Where time and memory become the limit on this machine (issue 23, item 3): the shipped tsp50 policy
at growing n, each measurement in its own process so that its peak resident memory is its own.

  greedy     inference, 16 instances per pass (eval mode, no autograd): seconds per instance, peak memory;
  reinforce  one training step of REINFORCE's kind, 8 instances: sampling with autograd, backward;
  score      one training step of GRPO/P3O/PPO's kind, 8 instances: sampling without autograd, then the
             re-scoring pass over all steps at once (its (B, M, T, n) log-probabilities), backward.

Peak memory is the process's resident high-water mark less that of the same process before the first
pass (Python, torch, the model): the memory the pass itself needs. Every row also gives what the two
bounds predict, in float32: the encoder's attention scores of one layer, (instances, heads, n, n), and
the scoring pass's (B, M, T, n) log-probabilities with T = n, and, for training, the memory at the
paper's batch of 256 by linear extrapolation from the 8 measured (the memory is linear in the batch).
Run it on a quiet machine; rows go to results/large_n/limits.jsonl.

    python results/large_n/limits.py            # then: python results/large_n/table.py > results/large_n/table.md
"""

import json
import os
import subprocess
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
from benchmarks.checkpoints import load_policy  # noqa: E402
from benchmarks.evaluate import peak_memory_mib  # noqa: E402
from common import generate, machine_info, make_env  # noqa: E402

CHECKPOINT = os.path.join(ROOT, "checkpoints", "tsp50", "best.pt")
OUT = os.path.join(ROOT, "results", "large_n", "limits.jsonl")
INSTANCES = {"greedy": 16, "reinforce": 8, "score": 8}
SIZES = {"greedy": [100, 200, 500, 1000, 2000], "reinforce": [100, 200, 500, 1000], "score": [100, 200, 500, 1000]}
PAPER_BATCH = 256


def measure(kind: str, n: int) -> dict:
    """One pass of `kind` at n nodes in this process: seconds and the memory the pass added."""
    torch.manual_seed(0)
    policy = load_policy(CHECKPOINT, torch.device("cpu"))
    env, batch = make_env(f"tsp{n}"), INSTANCES[kind]
    instance = generate(env, batch, "cpu", torch.Generator().manual_seed(n))
    heads = 8  # the paper's AM, as every shipped checkpoint
    before = peak_memory_mib(torch.device("cpu"))
    start = time.perf_counter()
    if kind == "greedy":
        with torch.inference_mode():
            policy.greedy(instance)
    else:
        policy.train()
        if kind == "reinforce":
            decoded = policy.sample(instance)
        else:
            with torch.no_grad():
                actions = policy.sample(instance, need_log_likelihood=False).actions
            decoded = policy.score(instance, actions)
        decoded.log_likelihood.mean().backward()
    seconds = time.perf_counter() - start
    attention_mib = batch * heads * n * n * 4 / 2**20
    row = {
        "kind": kind,
        "n": n,
        "instances": batch,
        "seconds_per_instance": seconds / batch,
        "peak_added_mib": peak_memory_mib(torch.device("cpu")) - before,
        "baseline_mib": before,
        "attention_scores_one_layer_mib": attention_mib,
        **machine_info(),
    }
    if kind != "greedy":
        row["scoring_tensor_mib"] = batch * n * n * 4 / 2**20  # (B, M=1, T=n, n) float32
        row["paper_batch_estimate_gib"] = row["peak_added_mib"] * PAPER_BATCH / batch / 2**10
    return row


def main():
    if len(sys.argv) == 3:  # the child: one measurement, one JSON line
        print(json.dumps(measure(sys.argv[1], int(sys.argv[2]))))
        return
    done = set()
    if os.path.exists(OUT):
        with open(OUT) as f:
            done = {(row["kind"], row["n"]) for row in map(json.loads, f)}
    for kind, sizes in SIZES.items():
        for n in sizes:
            if (kind, n) in done:
                continue
            child = subprocess.run([sys.executable, __file__, kind, str(n)], capture_output=True, text=True)
            if child.returncode != 0:
                print(f"{kind} n={n} failed: {child.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
                break  # a larger n fails the same way
            row = json.loads(child.stdout.strip().splitlines()[-1])
            print(json.dumps(row), flush=True)
            with open(OUT, "a") as f:
                f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
