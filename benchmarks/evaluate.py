"""Score a checkpoint of any of the five scripts on Kool et al.'s fixed test set, with the field's
inference modes, and print cost and optimality gap per mode.

    python -m benchmarks.evaluate runs/tsp50__grpo__42__1700000000/best.pt
    python -m benchmarks.evaluate best.pt --test-size 1000 --modes greedy aug_multistart --json
    python -m benchmarks.evaluate best.pt --reference refs/tsp50_test.json   # exact per-instance gaps

Modes: `greedy` (one trajectory), `multistart` (greedy from N forced starts, the best; N = all nodes
by default), `aug` (greedy on the 8 dihedral transforms of the unit square, the best), `aug_multistart`
(both: 8 x N trajectories), `sample` (the best of S samples at temperature 1). Every solution passes
`check_tours` before it is scored. Gap = mean cost / mean reference cost - 1, against per-instance
reference costs when `--reference` is given (benchmarks/reference_solver.py writes them), else against
the published mean over the full 10K set (Kool et al. 2019, Table 1: Concorde for TSP, LKH-3 for CVRP;
marked approximate when fewer than 10,000 instances are scored).
"""

import argparse
import json
import time

import torch

from common import (
    AttentionModel,
    check_tours,
    dihedral8,
    index_instances,
    instances_to,
    kool_dataset,
    make_env,
    tour_cost,
)

# Mean optimal / near-optimal cost on Kool et al.'s 10K test sets (seed 1234), their Table 1.
PUBLISHED_REFERENCE = {
    "tsp20": ("Concorde", 3.84),
    "tsp50": ("Concorde", 5.70),
    "tsp100": ("Concorde", 7.76),
    "cvrp20": ("LKH-3", 6.14),
    "cvrp50": ("LKH-3", 10.38),
    "cvrp100": ("LKH-3", 15.65),
}
MODES = ["greedy", "multistart", "aug", "aug_multistart", "sample"]


@torch.no_grad()
def best_costs(policy: AttentionModel, instance: dict, mode: str, num_starts: int, num_samples: int) -> torch.Tensor:
    """Best cost per instance (B,) under `mode`, every solution checked."""
    env, batch = policy.env, instance["locs"].shape[0]
    copies = 8 if mode.startswith("aug") else 1
    if copies > 1:
        instance = dihedral8(instance)
    if mode == "sample":
        out = policy.sample(instance, num_traj=num_samples, need_log_likelihood=False)
    elif mode.endswith("multistart"):
        out = policy.greedy(instance, num_traj=num_starts, multistart=True)
    else:
        out = policy.greedy(instance)
    check_tours(env, instance, out.actions)
    cost = tour_cost(env, instance, out.actions).min(dim=1).values  # (copies * B,) best trajectory
    return cost.view(copies, batch).min(dim=0).values  # (B,) best transform


def load_policy(path: str, device) -> AttentionModel:
    checkpoint = torch.load(path, map_location=device, weights_only=True)
    args = checkpoint["args"]
    policy = AttentionModel(
        make_env(args["env"]),
        args["embed_dim"],
        args["n_layers"],
        args["n_heads"],
        normalization=args["normalization"],
        graph_context=args.get("graph_context", True),
    )
    policy.load_state_dict(checkpoint["model"])
    return policy.to(device).eval()


def gap_percent(mean_cost: float, env_name: str, size: int, reference) -> tuple:
    """(gap in %, what it is measured against)."""
    if reference is not None:
        return 100 * (mean_cost / float(reference[:size].mean()) - 1), "per-instance reference"
    if env_name in PUBLISHED_REFERENCE:
        solver, value = PUBLISHED_REFERENCE[env_name]
        exact = "" if size == 10_000 else f", approximate on {size} of 10000"
        return 100 * (mean_cost / value - 1), f"{solver} mean {value}{exact}"
    return float("nan"), "no reference"


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="best.pt (or last.pt) of any of the five scripts")
    parser.add_argument("--test-size", type=int, default=10_000, help="the first K of the 10K test instances")
    parser.add_argument("--modes", nargs="+", default=MODES, choices=MODES)
    parser.add_argument("--num-starts", type=int, default=0, help="multi-start N (0: every node / customer)")
    parser.add_argument("--num-samples", type=int, default=100, help="S for the sample mode")
    parser.add_argument("--batch-size", type=int, default=256, help="trajectories per pass are about this x 4")
    parser.add_argument("--reference", help="JSON list of per-instance reference costs for the test set")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--json", action="store_true", help="one JSON line per mode instead of the table")
    opts = parser.parse_args()
    device = torch.device(opts.device)
    try:
        policy = load_policy(opts.checkpoint, device)
    except (OSError, KeyError, RuntimeError) as error:
        parser.error(f"cannot load {opts.checkpoint}: {error}")
    env = policy.env
    num_starts = opts.num_starts or env.num_loc
    if not 1 <= num_starts <= env.num_loc:
        parser.error(f"--num-starts {opts.num_starts} is invalid for {env.name}: expected 1..{env.num_loc}")
    data = kool_dataset(env, "test", opts.test_size)
    reference = None
    if opts.reference:
        with open(opts.reference) as f:
            reference = torch.tensor(json.load(f)["costs"], dtype=torch.float64)
        if len(reference) < opts.test_size:
            parser.error(f"--reference has {len(reference)} costs, fewer than --test-size {opts.test_size}")
    rows = []
    for mode in opts.modes:
        per_instance = {
            "greedy": 1,
            "multistart": num_starts,
            "aug": 8,
            "aug_multistart": 8 * num_starts,
            "sample": opts.num_samples,
        }[mode]
        batch_size = max(1, 4 * opts.batch_size // per_instance)
        start, costs = time.perf_counter(), []
        for begin in range(0, opts.test_size, batch_size):
            batch = instances_to(index_instances(data, slice(begin, begin + batch_size)), device)
            costs.append(best_costs(policy, batch, mode, num_starts, opts.num_samples).cpu())
        seconds = time.perf_counter() - start
        mean_cost = torch.cat(costs).double().mean().item()
        gap, against = gap_percent(mean_cost, env.name, opts.test_size, reference)
        rows.append(
            {
                "checkpoint": opts.checkpoint,
                "env": env.name,
                "mode": mode,
                "trajectories": per_instance,
                "instances": opts.test_size,
                "mean_cost": mean_cost,
                "gap_percent": gap,
                "gap_against": against,
                "instances_per_s": opts.test_size / seconds,
            }
        )
    if opts.json:
        for row in rows:
            print(json.dumps(row))
        return
    print(
        f"{opts.checkpoint}: {env.name}, first {opts.test_size} of Kool's test set, gap against {rows[0]['gap_against']}"
    )
    print("| mode | trajectories per instance | mean cost | gap | instances/s |\n|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['mode']} | {row['trajectories']} | {row['mean_cost']:.4f} | {row['gap_percent']:.2f}% | "
            f"{row['instances_per_s']:.0f} |"
        )


if __name__ == "__main__":
    main()
