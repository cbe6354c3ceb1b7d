"""Time one REINFORCE training batch and greedy evaluation at the paper's config.

    python -m benchmarks.step_time --env tsp50 --batch-size 256 --repeats 5

Runs the same calls as reinforce.py's loop (encode with gradients, sample under no_grad, score
in parallel, backward, Adam step, rollout baseline greedy pass) after one warm-up batch and
prints the median of `repeats` batches, then greedy evaluation instances/s on Kool's test set.
"""

import argparse
import statistics
import time

import torch

from benchmarks.cli import ArgumentParser
from common import AttentionModel, evaluate, generate, kool_dataset, machine_info, make_env, tour_cost


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="tsp50")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--n-layers", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--eval-size", type=int, default=2048)
    opts = parser.parse_args()
    env = make_env(opts.env)
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    policy = AttentionModel(env, n_layers=opts.n_layers)
    frozen = AttentionModel(env, n_layers=opts.n_layers).eval()
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-4)
    parts = {"encoder fwd": [], "sample": [], "score": [], "backward+step": [], "baseline": [], "total": []}
    for repeat in range(opts.repeats + 1):
        instance = generate(env, opts.batch_size, "cpu", generator)
        t0 = time.perf_counter()
        cache = policy.encode(instance)
        t1 = time.perf_counter()
        with torch.no_grad():
            actions = policy.sample(instance, cache=cache.detach(), need_log_likelihood=False).actions
        t2 = time.perf_counter()
        log_likelihood = policy.score(instance, actions, cache=cache).log_likelihood
        t3 = time.perf_counter()
        cost = tour_cost(env, instance, actions)[:, 0]
        loss = ((cost - cost.mean()) * log_likelihood[:, 0]).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        t4 = time.perf_counter()
        with torch.no_grad():
            tour_cost(env, instance, frozen.greedy(instance).actions)
        t5 = time.perf_counter()
        if repeat > 0:  # the first batch warms up the allocator and kernels
            for key, value in zip(parts, [t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t5 - t0]):
                parts[key].append(value)
    print(
        f"{env.name}, batch {opts.batch_size}, {opts.n_layers} layers, on {machine_info()['cpu']}, "
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; median of {opts.repeats} batches:"
    )
    for key, values in parts.items():
        print(f"  {key:14s} {statistics.median(values):.3f} s")
    data = kool_dataset(env, "test", opts.eval_size)
    evaluate(frozen, {k: v[:256] for k, v in data.items()}, 256)  # warm-up
    t0 = time.perf_counter()
    evaluate(frozen, data, 1024)
    print(f"  greedy evaluation: {opts.eval_size / (time.perf_counter() - t0):.0f} instances/s (batch 1024)")


if __name__ == "__main__":
    main()
