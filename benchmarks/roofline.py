"""How close is a training batch to this machine's matmul peak, in fp32 and in bf16? One process,
the two precisions alternating.

    python -m benchmarks.roofline --env tsp50            # REINFORCE's batch at the paper's config

Counts the floating-point operations of one REINFORCE batch (encode with gradients, sample under
no_grad, score, backward, the rollout baseline's greedy pass) with torch.utils.flop_counter
(matmuls and attention; elementwise work is not counted), times the batch in each precision, and
times a matmul of the encoder's feed-forward shape ((B*n) x 128 @ 128 x 512) in each: GFLOP/s
achieved against GFLOP/s the matmul units give.
"""

import argparse
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.cli import ArgumentParser
from common import AttentionModel, generate, machine_info, make_env, tour_cost


def batch_step(policy, frozen, env, instance, amp_dtype):
    autocast = lambda: torch.autocast("cpu", dtype=amp_dtype, enabled=amp_dtype is not None)  # noqa: E731
    with autocast():
        cache = policy.encode(instance)
    with torch.no_grad(), autocast():
        actions = policy.sample(instance, cache=cache.detach(), need_log_likelihood=False).actions
    with autocast():
        log_likelihood = policy.score(instance, actions, cache=cache).log_likelihood[:, 0]
    with torch.no_grad(), autocast():
        baseline = tour_cost(env, instance, frozen.greedy(instance).actions)[:, 0]
    cost = tour_cost(env, instance, actions)[:, 0]
    ((cost - baseline) * log_likelihood).mean().backward()


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="tsp50")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3)
    opts = parser.parse_args()
    env = make_env(opts.env)
    torch.manual_seed(0)
    policy, frozen = AttentionModel(env), AttentionModel(env).eval()
    instance = generate(env, opts.batch_size, "cpu", torch.Generator().manual_seed(0))
    with FlopCounterMode(display=False) as counter:
        batch_step(policy, frozen, env, instance, None)
    flops = counter.get_total_flops()
    rows = opts.batch_size * env.num_nodes
    a32, b32 = torch.randn(rows, 128), torch.randn(128, 512)
    times = {"fp32": [], "bf16": [], "matmul fp32": [], "matmul bf16": []}
    for _ in range(opts.repeats + 1):  # the first round warms up
        for name, dtype in (("fp32", None), ("bf16", torch.bfloat16)):
            start = time.perf_counter()
            batch_step(policy, frozen, env, instance, dtype)
            times[name].append(time.perf_counter() - start)
            a, b = (a32, b32) if dtype is None else (a32.to(dtype), b32.to(dtype))
            start = time.perf_counter()
            for _ in range(20):
                a @ b
            times[f"matmul {name}"].append((time.perf_counter() - start) / 20)
    median = {key: statistics.median(values[1:]) for key, values in times.items()}
    matmul_flops = 2 * rows * 128 * 512
    print(
        f"{env.name}, batch {opts.batch_size}, on {machine_info()['cpu']}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads"
    )
    print(f"  REINFORCE batch: {flops / 1e9:.1f} GFLOP counted (matmuls and attention)")
    for name in ("fp32", "bf16"):
        peak = matmul_flops / median[f"matmul {name}"] / 1e9
        achieved = flops / median[name] / 1e9
        print(
            f"  {name}: batch {1000 * median[name]:.0f} ms, {achieved:.0f} GFLOP/s achieved; matmul "
            f"{rows}x128 @ 128x512: {peak:.0f} GFLOP/s; {100 * achieved / peak:.0f}% of it"
        )


if __name__ == "__main__":
    main()
