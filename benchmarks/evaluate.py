"""Score a checkpoint of any of the five scripts with the field's inference modes, and print cost and
optimality gap per mode: on Kool et al.'s fixed test set (of the checkpoint's size or, with --env,
another size: the tsp50 -> tsp100 generalization table), or on TSPLIB/CVRPLIB files against their
published optima.

    python -m benchmarks.evaluate runs/tsp50__grpo__42__1700000000/best.pt
    python -m benchmarks.evaluate best.pt --test-size 1000 --modes greedy aug_multistart --json
    python -m benchmarks.evaluate best.pt --reference refs/tsp50_test.json   # exact per-instance gaps
    python -m benchmarks.evaluate checkpoints/tsp50/best.pt --env tsp100     # trained on 50, tested on 100
    python -m benchmarks.evaluate checkpoints/tsp50/best.pt --files data/tsplib/*.tsp   # gaps to optima

Modes: `greedy` (one trajectory), `multistart` (greedy from N forced starts, the best; N = all nodes
by default), `aug` (greedy on the 8 dihedral transforms of the unit square, the best), `aug_multistart`
(both: 8 x N trajectories), `sample` (the best of S samples at temperature 1), `beam` (the cheapest of
K beams, `--beam-width`, benchmarks/beam.py), `aug_beam` (beam search on the 8 transforms). Every solution passes
`check_tours` before it is scored. Gap = mean cost / mean reference cost - 1, against per-instance
reference costs when `--reference` is given (benchmarks/reference_solver.py writes them), else against
the published mean over the full 10K set (Kool et al. 2019, Table 1: Concorde for TSP, LKH-3 for CVRP;
marked approximate when fewer than 10,000 instances are scored). With --files, each instance's cost is
in the file's units and convention (TSPLIB's rounded EUC_2D), its gap against the optimum of
`--optima` (data/optima.json: the published optima of the stored instances, data/README.md), and the
mean gap is the mean of the instances' gaps. A --json row also gives the instances per pass (fewer
above 100 nodes: benchmarks.solve.instances_per_pass) and the peak memory (`peak_memory_mib`); a file
row gives each mode's seconds; every row names its machine (`common.machine_info`: cpu, gpu, torch, threads,
cpu_count). Bad input is one line and exit status 2.
"""

import argparse
import json
import math
import os
import sys
import time

try:
    from benchmarks.instances import format_cost, read_instances
except ModuleNotFoundError as missing:  # `python benchmarks/evaluate.py`: the repository root is not on the path
    if missing.name not in ("benchmarks", "common"):
        raise
    print(
        "error: run this tool from the repository root as a module: python -m benchmarks.evaluate ...", file=sys.stderr
    )
    sys.exit(2)
import torch

from benchmarks.checkpoints import load_policy
from benchmarks.cli import ArgumentParser
from benchmarks.solve import (
    MODES,
    best_solutions,
    check_options,
    instances_per_pass,
    solve_instances,
    trajectories_per_instance,
)
from common import (
    AttentionModel,
    Progress,
    index_instances,
    instances_to,
    kool_dataset,
    machine_info,
    make_env,
    resolve_device,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Mean optimal / near-optimal cost on Kool et al.'s 10K test sets (seed 1234), their Table 1.
PUBLISHED_REFERENCE = {
    "tsp20": ("Concorde", 3.84),
    "tsp50": ("Concorde", 5.70),
    "tsp100": ("Concorde", 7.76),
    "cvrp20": ("LKH-3", 6.14),
    "cvrp50": ("LKH-3", 10.38),
    "cvrp100": ("LKH-3", 15.65),
}


def best_costs(policy: AttentionModel, instance: dict, mode: str, num_starts: int, num_samples: int, beam_width=16):
    """Best cost per instance (B,) under `mode`, every solution checked (benchmarks.solve.best_solutions)."""
    return best_solutions(policy, instance, mode, num_starts, num_samples, beam_width)[1]


def peak_memory_mib(device: torch.device) -> float:
    """The memory high-water mark in MiB. CUDA: the allocator's peak since the last
    torch.cuda.reset_peak_memory_stats() (the tensors alone). CPU: the process's peak resident set, which
    also holds Python, torch, the model and the data, and never goes down: one mode per process gives
    that mode's peak. NaN where the platform does not say (Windows)."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    try:
        import resource
    except ImportError:
        return math.nan
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return peak / (2**20 if sys.platform == "darwin" else 2**10)


def gap_percent(mean_cost: float, env_name: str, size: int, reference) -> tuple:
    """(gap in %, what it is measured against)."""
    if reference is not None:
        return 100 * (mean_cost / float(reference[:size].mean()) - 1), "per-instance reference"
    if env_name in PUBLISHED_REFERENCE:
        solver, value = PUBLISHED_REFERENCE[env_name]
        exact = "" if size == 10_000 else f", approximate on {size} of 10000"
        return 100 * (mean_cost / value - 1), f"{solver} mean {value}{exact}"
    return float("nan"), "no reference"


def read_optima(path: str) -> dict:
    """{instance name: optimum} from a JSON file of {name: value} or {group: {name: value}}."""
    with open(path) as f:
        data = json.load(f)
    flat = {}
    for key, value in data.items():
        flat.update(value if isinstance(value, dict) else {key: value})
    return {name: float(value) for name, value in flat.items()}


def evaluate_files(parser, policy, opts) -> None:
    """TSPLIB/CVRPLIB (or any instance files): per-instance cost and gap to the optimum, per mode."""
    try:
        instances = [inst for path in opts.files for inst in read_instances(path)]
        default = os.path.join(ROOT, "data", "optima.json")
        optima = read_optima(opts.optima or default) if opts.optima or os.path.exists(default) else {}
    except (OSError, ValueError) as error:  # json.JSONDecodeError and InstanceError are ValueErrors
        parser.error(str(error))
    check_options(parser, policy, instances, opts)  # the same checks as solve's
    costs, seconds = {}, {}
    for mode in opts.modes:
        start = time.perf_counter()
        try:
            results = solve_instances(
                policy,
                instances,
                mode,
                opts.num_starts,
                opts.num_samples,
                opts.batch_size,
                opts.device,
                beam_width=opts.beam_width,
            )
        except ValueError as error:  # an overloaded route in the file's units (InstanceError)
            parser.error(str(error))
        costs[mode], seconds[mode] = [row["cost"] for row in results], [row["time_s"] for row in results]
        print(f"{mode}: {len(results)} instances in {time.perf_counter() - start:.1f}s", file=sys.stderr, flush=True)
    rows = []
    for i, inst in enumerate(instances):
        optimum = optima.get(inst.name)
        gaps = {m: 100 * (costs[m][i] / optimum - 1) if optimum else float("nan") for m in opts.modes}
        rows.append(
            {
                "name": inst.name,
                "nodes": len(inst.coords),
                "optimum": optimum,
                "costs": {m: costs[m][i] for m in opts.modes},
                "gaps_percent": gaps,
                "seconds": {m: seconds[m][i] for m in opts.modes},
                **machine_info(opts.device),
            }
        )
    known = [r for r in rows if r["optimum"]]  # the mean gap is over the instances with a known optimum
    mean_gap = {m: sum(r["gaps_percent"][m] for r in known) / len(known) if known else float("nan") for m in opts.modes}
    if opts.json:
        for row in rows:
            print(json.dumps(row))
        summary = {"mean_gap_percent": mean_gap, "instances": len(rows), "with_optimum": len(known)}
        print(json.dumps({**summary, **machine_info(opts.device)}))
        return
    print(f"{opts.checkpoint} ({policy.env.name} policy): cost (gap to the published optimum)")
    print("| instance | nodes | optimum | " + " | ".join(opts.modes) + " |\n|---|---|---|" + "---|" * len(opts.modes))
    for row in rows:
        cells = " | ".join(f"{format_cost(row['costs'][m])} ({percent(row['gaps_percent'][m])})" for m in opts.modes)
        optimum = "-" if row["optimum"] is None else f"{row['optimum']:g}"
        print(f"| {row['name']} | {row['nodes']} | {optimum} | {cells} |")
    print(
        f"| mean gap ({len(known)} of {len(rows)} with an optimum) | | | "
        + " | ".join(percent(mean_gap[m]) for m in opts.modes)
        + " |"
    )


def percent(gap: float) -> str:
    """A gap for a table: 2.51%, or - where there is no optimum to measure against."""
    return "-" if math.isnan(gap) else f"{gap:.2f}%"


def read_reference(parser, path: str, size: int, env_name: str) -> torch.Tensor:
    try:
        with open(path) as f:
            data = json.load(f)
        reference = torch.tensor([float(c) for c in data["costs"]], dtype=torch.float64)
    except (OSError, ValueError, KeyError, TypeError) as error:  # JSONDecodeError is a ValueError
        parser.error(
            f"--reference {path}: cannot read it ({type(error).__name__}: {error}); expected JSON "
            '{"costs": [...]} as benchmarks/reference_solver.py writes'
        )
    if data.get("env", env_name) != env_name:
        parser.error(f"--reference {path} holds references for {data['env']}, not for the test set of {env_name}")
    if len(reference) < size:
        parser.error(f"--reference has {len(reference)} costs, fewer than --test-size {size}")
    return reference


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="best.pt (or last.pt) of any of the five scripts")
    parser.add_argument(
        "--env",
        help="Kool's test set of this env (same problem, any size); default: the checkpoint's (needed where it does not "
        "say its size: Kool et al.'s model without its args.json)",
    )
    parser.add_argument("--test-size", type=int, default=10_000, help="the first K of the 10K test instances")
    parser.add_argument("--files", nargs="+", help="instance files (.tsp, .vrp, .pkl, .npz) instead of Kool's set")
    parser.add_argument("--optima", help="with --files: JSON of optima by instance name (default: data/optima.json)")
    parser.add_argument("--modes", nargs="+", default=MODES, choices=MODES)
    parser.add_argument("--num-starts", type=int, default=0, help="multi-start N (0: every node / customer)")
    parser.add_argument("--num-samples", type=int, default=100, help="S for the sample mode")
    parser.add_argument("--beam-width", type=int, default=16, help="K for the beam modes")
    parser.add_argument(
        "--batch-size", type=int, default=256, help="trajectories per pass are about this x 4 (fewer above 100 nodes)"
    )
    parser.add_argument("--reference", help="JSON list of per-instance reference costs for the test set")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--json", action="store_true", help="one JSON line per mode instead of the table")
    opts = parser.parse_args()
    if opts.num_samples < 1 or opts.batch_size < 1 or opts.beam_width < 1:
        parser.error(
            f"--num-samples {opts.num_samples} / --batch-size {opts.batch_size} / --beam-width {opts.beam_width}: "
            "expected integers >= 1"
        )
    try:
        opts.device, _ = resolve_device(opts.device, "fp32")
        policy = load_policy(opts.checkpoint, opts.device)
        env = make_env(opts.env) if opts.env else policy.env
    except (ValueError, RuntimeError) as error:
        parser.error(str(error))
    if opts.files:
        return evaluate_files(parser, policy, opts)
    if env.num_loc is None:  # Kool et al.'s TSP model without its args.json: the test set is not ours to guess
        parser.error(
            f"--env is needed: {opts.checkpoint} does not say the size it was trained on (no args.json beside it); "
            "name the test set, for example --env tsp20"
        )
    if env.problem != policy.env.problem:
        parser.error(f"--env {env.name} is not a {policy.env.problem.upper()} env: the checkpoint is {policy.env.name}")
    if not 1 <= opts.test_size <= 10_000:
        parser.error(f"--test-size {opts.test_size} is invalid: expected 1..10000 (the first K of Kool's 10K test set)")
    if not 0 <= opts.num_starts <= env.num_loc:
        parser.error(f"--num-starts {opts.num_starts} is invalid for {env.name}: expected 0 (all) or 1..{env.num_loc}")
    num_starts = opts.num_starts or env.num_loc
    data = kool_dataset(env, "test", opts.test_size)
    reference = read_reference(parser, opts.reference, opts.test_size, env.name) if opts.reference else None
    rows = []
    for mode in opts.modes:
        per_instance = trajectories_per_instance(mode, env.num_loc, num_starts, opts.num_samples, opts.beam_width)
        batch_size = instances_per_pass(
            opts.batch_size, mode, env.num_loc, num_starts, opts.num_samples, opts.beam_width
        )
        if opts.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(opts.device)
        start, costs, done, total = time.perf_counter(), [], 0, 0.0
        progress = Progress(mode, opts.test_size, file=sys.stderr)
        for begin in range(0, opts.test_size, batch_size):
            batch = instances_to(index_instances(data, slice(begin, begin + batch_size)), opts.device)
            costs.append(best_costs(policy, batch, mode, num_starts, opts.num_samples, opts.beam_width).cpu())
            done, total = done + len(costs[-1]), total + costs[-1].double().sum().item()
            progress.update(done, total / done, unit="instance")  # the running mean, not a re-concatenation
        seconds = time.perf_counter() - start
        mean_cost = torch.cat(costs).double().mean().item()
        gap, against = gap_percent(mean_cost, env.name, opts.test_size, reference)
        rows.append(
            {
                "checkpoint": opts.checkpoint,
                "trained_on": policy.env.name,
                "env": env.name,
                "mode": mode,
                "trajectories": per_instance,
                "instances": opts.test_size,
                "mean_cost": mean_cost,
                "gap_percent": gap,
                "gap_against": against,
                "instances_per_s": opts.test_size / seconds,
                "instances_per_pass": batch_size,
                "peak_memory_mib": peak_memory_mib(opts.device),
                **machine_info(opts.device),
            }
        )
    if opts.json:
        for row in rows:
            print(json.dumps(row))
        return
    print(
        f"{opts.checkpoint} ({policy.env.name} policy): {env.name}, first {opts.test_size} of Kool's test set, "
        f"gap against {rows[0]['gap_against']}"
    )
    print("| mode | trajectories per instance | mean cost | gap | instances/s |\n|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['mode']} | {row['trajectories']} | {row['mean_cost']:.4f} | {row['gap_percent']:.2f}% | "
            f"{row['instances_per_s']:.0f} |"
        )


if __name__ == "__main__":
    main()
