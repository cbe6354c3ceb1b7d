"""Solve your own instances with a trained policy: Kool's pickles, RL4CO's .npz, TSPLIB .tsp, CVRPLIB .vrp.

    python -m benchmarks.solve checkpoints/tsp50/best.pt data/tsplib/eil51.tsp data/tsplib/kroA100.tsp
    python -m benchmarks.solve checkpoints/cvrp50/best.pt my_instances.pkl --mode aug_multistart --out sol.json

Any checkpoint of the five scripts (best.pt or last.pt) solves instances of any size of its problem.
Modes, as in benchmarks/evaluate.py: `greedy` (one trajectory), `multistart` (greedy from N forced
starts, the best; N = every node by default), `aug` (greedy on the 8 dihedral transforms, the best),
`aug_multistart` (both), `sample` (the best of S samples at temperature 1). Coordinates go into the
unit square with one factor for both axes (benchmarks/instances.py); every solution is checked, then
its cost is computed in the file's own units and convention (TSPLIB's rounded EUC_2D where the file
says so). The output (--out, JSON) has per instance: its file and name, the tour (TSP: node ids of
the file) or routes (CVRP: lists of the file's customer ids), the cost, and the seconds it took (the
batch's time divided by its instances). Bad input is one line and exit status 2.
"""

import argparse
import json
import sys
import time
from collections import defaultdict

import torch

from benchmarks.instances import file_cost, read_instances, solution_in_file_ids, to_batch
from common import ArgumentParser, AttentionModel, Progress, check_tours, dihedral8, load_policy, tour_cost

MODES = ["greedy", "multistart", "aug", "aug_multistart", "sample"]


@torch.inference_mode()
def best_solutions(policy: AttentionModel, instance: dict, mode: str, num_starts: int, num_samples: int):
    """(actions (B, T), cost (B,)): the best solution per instance under `mode`, every one checked.
    num_starts: multi-start N (0: every node, for CVRP every customer)."""
    env, (batch, nodes) = policy.env, instance["locs"].shape[:2]
    num_starts = num_starts or nodes - (env.problem == "cvrp")
    copies = 8 if mode.startswith("aug") else 1
    if copies > 1:
        instance = dihedral8(instance)  # (8B, ...), transform-major; the same node indices in all 8
    if mode == "sample":
        out = policy.sample(instance, num_traj=num_samples, need_log_likelihood=False)
    elif mode.endswith("multistart"):
        out = policy.greedy(instance, num_traj=num_starts, multistart=True)
    else:
        out = policy.greedy(instance)
    check_tours(env, instance, out.actions)
    num_traj, steps = out.actions.shape[1:]
    cost = tour_cost(env, instance, out.actions).view(copies, batch, num_traj)  # (copies, B, M)
    cost = cost.permute(1, 0, 2).reshape(batch, copies * num_traj)  # (B, copies * M)
    actions = out.actions.view(copies, batch, num_traj, steps).permute(1, 0, 2, 3)  # (B, copies, M, T)
    actions = actions.reshape(batch, copies * num_traj, steps)  # (B, copies * M, T)
    best = cost.argmin(dim=1)  # (B,)
    return actions[torch.arange(batch), best], cost[torch.arange(batch), best]


def trajectories_per_instance(mode: str, nodes: int, num_starts: int, num_samples: int) -> int:
    starts = num_starts or nodes
    return {"greedy": 1, "multistart": starts, "aug": 8, "aug_multistart": 8 * starts, "sample": num_samples}[mode]


def solve_instances(policy, instances: list, mode: str, num_starts=0, num_samples=100, batch_size=256, device="cpu"):
    """One result dict per instance (file order): name, file, nodes, cost (file units), solution, time."""
    groups = defaultdict(list)  # instances of one size share a batch
    for index, inst in enumerate(instances):
        groups[len(inst.coords)].append(index)
    results, done, progress = [None] * len(instances), 0, Progress(mode, len(instances), file=sys.stderr)
    for nodes, indices in groups.items():
        per_pass = max(1, 4 * batch_size // trajectories_per_instance(mode, nodes, num_starts, num_samples))
        for begin in range(0, len(indices), per_pass):
            chunk = indices[begin : begin + per_pass]
            batch = to_batch([instances[i] for i in chunk], device)
            start = time.perf_counter()
            actions, _ = best_solutions(policy, batch, mode, num_starts, num_samples)
            seconds = (time.perf_counter() - start) / len(chunk)
            for i, row in zip(chunk, actions.cpu().tolist()):
                inst = instances[i]
                results[i] = {
                    "file": inst.source,
                    "name": inst.name,
                    "problem": inst.problem,
                    "nodes": len(inst.coords),
                    "cost": file_cost(inst, row),
                    "distance": inst.distance,
                    ("tour" if inst.problem == "tsp" else "routes"): solution_in_file_ids(inst, row),
                    "time_s": seconds,
                }
            done += len(chunk)
            progress.update(done, sum(results[i]["cost"] for i in chunk) / len(chunk), unit="instance")
    return results


def check_options(parser, policy, instances, opts) -> None:
    """One line and exit 2 for options that do not fit the instances."""
    problems = {inst.problem for inst in instances}
    if problems != {policy.env.problem}:
        parser.error(
            f"the checkpoint is a {policy.env.problem.upper()} policy ({policy.env.name}), "
            f"the files hold {'/'.join(sorted(p.upper() for p in problems))} instances"
        )
    smallest = min(len(inst.coords) - (inst.problem == "cvrp") for inst in instances)
    if opts.num_starts < 0 or opts.num_starts > smallest:
        parser.error(f"--num-starts {opts.num_starts} is invalid: expected 0 (every node) or 1..{smallest}")
    if opts.num_samples < 1 or opts.batch_size < 1:
        parser.error(f"--num-samples {opts.num_samples} / --batch-size {opts.batch_size}: expected integers >= 1")


def main(argv=None):
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="best.pt or last.pt of any of the five scripts")
    parser.add_argument("files", nargs="+", help=".pkl/.pickle (Kool), .npz (RL4CO), .tsp (TSPLIB), .vrp (CVRPLIB)")
    parser.add_argument("--mode", default="greedy", choices=MODES)
    parser.add_argument("--num-starts", type=int, default=0, help="multi-start N (0: every node / customer)")
    parser.add_argument("--num-samples", type=int, default=100, help="S for the sample mode")
    parser.add_argument("--batch-size", type=int, default=256, help="trajectories per pass are about this x 4")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", help="write the solutions here (JSON)")
    opts = parser.parse_args(argv)
    try:
        device = torch.device(opts.device)
        policy = load_policy(opts.checkpoint, device)
        instances = [inst for path in opts.files for inst in read_instances(path)]
    except (ValueError, RuntimeError) as error:  # InstanceError is a ValueError
        parser.error(str(error))
    check_options(parser, policy, instances, opts)
    results = solve_instances(policy, instances, opts.mode, opts.num_starts, opts.num_samples, opts.batch_size, device)
    print(f"{opts.checkpoint} ({policy.env.name} policy), mode {opts.mode}:")
    print("| instance | nodes | cost | seconds |\n|---|---|---|---|")
    for row in results[:50]:
        print(f"| {row['name']} | {row['nodes']} | {row['cost']:.6g} | {row['time_s']:.3f} |")
    if len(results) > 50:
        print(f"| ... {len(results) - 50} more | | | |")
    print(f"mean cost {sum(r['cost'] for r in results) / len(results):.6g} over {len(results)} instances")
    if opts.out:
        try:
            with open(opts.out, "w") as f:
                json.dump({"checkpoint": opts.checkpoint, "mode": opts.mode, "instances": results}, f, indent=1)
        except OSError as error:
            print(f"error: cannot write --out {opts.out}: {error.strerror}", file=sys.stderr)
            sys.exit(2)
        print(f"solutions -> {opts.out}")


if __name__ == "__main__":
    main()
