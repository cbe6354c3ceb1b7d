"""Solve your own instances with a trained policy: Kool's pickles, RL4CO's .npz, TSPLIB .tsp, CVRPLIB .vrp.

    python -m benchmarks.solve checkpoints/tsp50/best.pt data/tsplib/eil51.tsp data/tsplib/kroA100.tsp
    python -m benchmarks.solve checkpoints/cvrp50/best.pt my_instances.pkl --mode aug_multistart --out sol.json
    python -m benchmarks.solve checkpoints/kool/cvrp_100/epoch-99.pt data/cvrplib/*.vrp --write-solutions sols/

Run it from the repository root as a module (`python -m benchmarks.solve`).

Any checkpoint of the five scripts (best.pt or last.pt) solves instances of any size of its problem.
Modes, as in benchmarks/evaluate.py: `greedy` (one trajectory), `multistart` (greedy from N forced
starts, the best; N = every node by default), `aug` (greedy on the 8 dihedral transforms, the best),
`aug_multistart` (both), `sample` (the best of S samples at temperature 1), `beam` (the cheapest of
the K beams of a beam search, `--beam-width`, benchmarks/beam.py), `aug_beam` (beam search on the 8
transforms). Width 1 is greedy (aug_beam: aug), exactly; a wider beam keeps the K most likely partial
tours, not the cheapest, so on some instances it ends above greedy's cost (the greedy prefix can fall
out of the K). Each instance goes into
the unit square by its own bounding box, one factor for both axes (benchmarks/instances.py;
`--no-rescale`: as they are); every solution is checked, CVRP routes again exactly in the file's
units against its capacity (an overloaded route is refused, exit 2, never printed), then its cost
is computed in the file's own units and convention (TSPLIB's rounded EUC_2D where the file says so:
an integer); of a mode's candidates the one kept is the cheapest by that cost, the one reported. The
output (--out, JSON) holds the checkpoint, the mode (the beam modes: and `beam_width`), the machine
(`common.machine_info`: what the seconds were measured on) and per instance: its file and name, the tour (TSP: node ids
of the file) or routes (CVRP: lists of the file's customer ids), the cost, the seconds it took (the
batch's time divided by its instances) and the scaling the policy saw (policy coordinates = (file
coordinates - offset) x factor). `--write-solutions DIR` also writes one TSPLIB `.tour` or CVRPLIB
`.sol` file per instance. `--plot FILE.png` draws every solution (nodes, the tour or one colour per
route, the depot as a square, the cost and the gap where `data/optima.json` knows the optimum) and,
beside it, the optimal tour or solution where one is stored next to the file (`<name>.opt.tour`,
`<name>.sol`); it needs matplotlib (optional: without it, --plot is one line and exit 2). Bad input
is one line and exit status 2, before any solving.

A .tsp/.vrp file that is another problem is refused that way: other sections, types or distances,
several depots, and header keys that add a constraint the policy cannot keep: DISTANCE and
SERVICE_TIME (a route-length limit, as in CVRPLIB's CMT6-10, 13, 14), VEHICLES below one per customer
(a fleet limit: routes are not counted), NODE_COORD_TYPE other than TWOD_COORDS. Keys that change
nothing are read (NAME, COMMENT, TYPE, DIMENSION, EDGE_WEIGHT_TYPE, CAPACITY, DISPLAY_DATA_TYPE,
EDGE_WEIGHT_FORMAT, EDGE_DATA_FORMAT, OPTIMAL). A key not in these lists is refused too, not warned
about: the reader cannot tell a note from a constraint, and a dropped constraint would be a wrong
answer with exit status 0 (its gap taken against another problem's optimum); delete the line if it is
a note.
"""

import argparse
import json
import math
import os
import re
import sys
import time
from collections import defaultdict

try:
    from benchmarks.instances import InstanceError, bounding_box, check_routes, file_cost, file_costs, format_cost
except ModuleNotFoundError as missing:  # `python benchmarks/solve.py`: the repository root is not on the path
    if missing.name not in ("benchmarks", "common"):
        raise
    print("error: run this tool from the repository root as a module: python -m benchmarks.solve ...", file=sys.stderr)
    sys.exit(2)
import numpy as np
import torch

from benchmarks.beam import beam_search
from benchmarks.checkpoints import load_policy
from benchmarks.cli import ArgumentParser
from benchmarks.instances import (
    read_instances,
    read_sol,
    read_tour,
    sol_actions,
    sol_routes,
    solution_in_file_ids,
    to_batch,
    write_sol,
    write_tour,
)
from common import AttentionModel, Progress, check_tours, dihedral8, machine_info, resolve_device, tour_cost

MODES = ["greedy", "multistart", "aug", "aug_multistart", "sample", "beam", "aug_beam"]


@torch.inference_mode()
def best_solutions(
    policy: AttentionModel, instance: dict, mode: str, num_starts: int, num_samples: int, beam_width=16, files=None
):
    """(actions (B, T), cost (B,)): the best solution per instance under `mode`, every one checked.
    num_starts: multi-start N (0: every node, for CVRP every customer); beam modes: the cheapest of
    the beam_width beams (benchmarks/beam.py). Cheapest in the policy's units, or with files (the B
    FileInstances of the batch) in each file's units and convention, the cost that solve reports
    (float64, on the CPU): TSPLIB rounds each edge, which can order two tours unlike their lengths."""
    env, (batch, nodes) = policy.env, instance["locs"].shape[:2]
    num_starts = num_starts or nodes - (env.problem == "cvrp")
    copies = 8 if mode.startswith("aug") else 1
    if copies > 1:
        instance = dihedral8(instance)  # (8B, ...), transform-major; the same node indices in all 8
    if mode == "sample":
        out = policy.sample(instance, num_traj=num_samples, need_log_likelihood=False)
    elif mode.endswith("beam"):
        out = beam_search(policy, instance, beam_width)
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
    if files is not None:
        candidates = actions.cpu().numpy()  # (B, copies * M, T)
        cost = torch.tensor(np.stack([file_costs(inst, c) for inst, c in zip(files, candidates)]))  # (B, copies * M)
    best = cost.argmin(dim=1)  # (B,)
    return actions[torch.arange(batch), best.to(actions.device)], cost[torch.arange(batch), best]


def trajectories_per_instance(mode: str, nodes: int, num_starts: int, num_samples: int, beam_width=16) -> int:
    starts, width = num_starts or nodes, beam_width
    per_mode = {"greedy": 1, "multistart": starts, "aug": 8, "aug_multistart": 8 * starts, "sample": num_samples}
    return {**per_mode, "beam": width, "aug_beam": 8 * width}[mode]


def instances_per_pass(batch_size: int, mode: str, nodes: int, num_starts: int, num_samples: int, beam_width=16) -> int:
    """Instances decoded together: about 4 x batch_size trajectories up to 100 nodes, then fewer by n / 100.
    Why: a pass's memory is linear in n per trajectory. The decoder's cache holds (instances, n, D)
    tensors, each step's tensors are (trajectories, n), and the encoder's fused attention kernel does not
    store the (instances, heads, n, n) scores (results/large_n/limits.py measures this). So a pass at any n
    needs about the memory of one at n = 100."""
    per_instance = trajectories_per_instance(mode, nodes, num_starts, num_samples, beam_width)
    return max(1, 4 * batch_size // per_instance // max(1, math.ceil(nodes / 100)))


def solve_instances(
    policy,
    instances: list,
    mode: str,
    num_starts=0,
    num_samples=100,
    batch_size=256,
    device="cpu",
    rescale=True,
    beam_width=16,
):
    """One result dict per instance (file order): name, file, nodes, cost (file units), solution, time,
    scaling, and "rows" (the solution as row indices, for the solution files; not written to JSON).
    An overloaded CVRP route in the file's units is an InstanceError naming the instance."""
    groups = defaultdict(list)  # instances of one size share a batch
    for index, inst in enumerate(instances):
        groups[len(inst.coords)].append(index)
    results, done, progress = [None] * len(instances), 0, Progress(mode, len(instances), file=sys.stderr)
    for nodes, indices in groups.items():
        starts = num_starts or nodes - (instances[indices[0]].problem == "cvrp")  # every customer: the depot is none
        per_pass = instances_per_pass(batch_size, mode, nodes, starts, num_samples, beam_width)
        for begin in range(0, len(indices), per_pass):
            chunk = indices[begin : begin + per_pass]
            files = [instances[i] for i in chunk]
            batch = to_batch(files, device, rescale)
            start = time.perf_counter()
            actions, _ = best_solutions(policy, batch, mode, num_starts, num_samples, beam_width, files)
            seconds = (time.perf_counter() - start) / len(chunk)
            for i, row in zip(chunk, actions.cpu().tolist()):
                inst = instances[i]
                check_routes(inst, row)  # exact, in the file's units: the mask's float slack is not the last word
                offset, factor = bounding_box(inst.coords) if rescale else ([0.0, 0.0], 1.0)
                results[i] = {
                    "file": inst.source,
                    "name": inst.name,
                    "problem": inst.problem,
                    "nodes": len(inst.coords),
                    "cost": file_cost(inst, row),
                    "distance": inst.distance,
                    ("tour" if inst.problem == "tsp" else "routes"): solution_in_file_ids(inst, row),
                    "time_s": seconds,
                    "scale": {"offset": [float(v) for v in offset], "factor": factor},
                    "rows": row,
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
    if opts.num_samples < 1 or opts.batch_size < 1 or opts.beam_width < 1:
        parser.error(
            f"--num-samples {opts.num_samples} / --batch-size {opts.batch_size} / --beam-width {opts.beam_width}: "
            "expected integers >= 1"
        )


def check_output_paths(parser, opts) -> None:
    """--out, --plot and --write-solutions must be writable now, not after a long solve."""
    for flag, path in (("--out", opts.out), ("--plot", opts.plot)):
        if not path:
            continue
        existed = os.path.exists(path)
        try:
            with open(path, "a"):
                pass
            if not existed:
                os.remove(path)
        except OSError as error:
            parser.error(f"{flag} {path}: cannot write it ({error.strerror})")
    if opts.write_solutions:
        try:
            os.makedirs(opts.write_solutions, exist_ok=True)
            probe = os.path.join(opts.write_solutions, f".write_test_{os.getpid()}")
            open(probe, "w").close()
            os.remove(probe)
        except OSError as error:
            parser.error(f"--write-solutions {opts.write_solutions}: cannot write there ({error.strerror})")


def stored_optimum(inst):
    """(row indices, cost) of the optimal solution stored next to the instance's file, or None."""
    stem = os.path.splitext(inst.source)[0]
    try:
        if inst.problem == "tsp" and os.path.exists(stem + ".opt.tour"):
            rows = [inst.node_ids.index(node) for node in read_tour(stem + ".opt.tour")]
        elif inst.problem == "cvrp" and os.path.exists(stem + ".sol"):
            rows = sol_actions(read_sol(stem + ".sol")[0])
        else:
            return None
    except (InstanceError, ValueError):  # a stored file that does not fit this instance: no panel
        return None
    return rows, file_cost(inst, rows)


def plot_solutions(path: str, instances: list, results: list, optima: dict) -> None:
    """One panel per solution (and per stored optimum beside it) into one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = []  # (title, instance, row indices)
    for inst, row in zip(instances, results):
        optimum = optima.get(inst.name)
        gap = f" ({100 * (row['cost'] / optimum - 1):.1f}% gap)" if optimum else ""
        panels.append((f"{inst.name}: {format_cost(row['cost'])}{gap}", inst, row["rows"]))
        stored = stored_optimum(inst)
        if stored is not None:
            panels.append((f"{inst.name}: optimum {format_cost(stored[1])}", inst, stored[0]))
    cols = min(len(panels), 2 if any("optimum" in title for title, _, _ in panels) else 3)
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    for ax, (title, inst, actions) in zip(axes.flat, panels):
        xy = inst.coords
        if inst.problem == "tsp":
            tour = list(actions) + [actions[0]]
            ax.plot(xy[tour, 0], xy[tour, 1], "-", color="tab:blue", linewidth=1)
        else:
            colours = plt.get_cmap("tab20")
            for i, route in enumerate(sol_routes(inst, actions)):  # row indices, depot left out
                ax.plot(xy[[0, *route, 0], 0], xy[[0, *route, 0], 1], "-", color=colours(i % 20), linewidth=1)
            ax.plot(xy[0, 0], xy[0, 1], "s", color="tab:red", markersize=8, label="depot")
        ax.plot(xy[:, 0], xy[:, 1], ".", color="black", markersize=3)
        ax.set_title(title, fontsize=9)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_solution_files(folder: str, instances: list, results: list) -> list:
    """One TSPLIB .tour (TSP) or CVRPLIB .sol (CVRP) per instance, named after it (a name that two
    files share gets _2, _3, ...); the paths."""
    paths, taken = [], set()
    for inst, row in zip(instances, results):
        stem = base = re.sub(r"[^A-Za-z0-9._-]+", "_", inst.name)
        for copy in range(2, len(instances) + 2):
            if stem not in taken:
                break
            stem = f"{base}_{copy}"
        taken.add(stem)
        if inst.problem == "tsp":
            path = os.path.join(folder, f"{stem}.tour")
            write_tour(path, f"{stem}.tour", row["tour"], f"Length {format_cost(row['cost'])}")
        else:
            path = os.path.join(folder, f"{stem}.sol")
            write_sol(path, sol_routes(inst, row["rows"]), row["cost"])
        paths.append(path)
    return paths


def main(argv=None):
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="best.pt or last.pt of any of the five scripts")
    parser.add_argument("files", nargs="+", help=".pkl/.pickle (Kool), .npz (RL4CO), .tsp (TSPLIB), .vrp (CVRPLIB)")
    parser.add_argument("--mode", default="greedy", choices=MODES)
    parser.add_argument("--num-starts", type=int, default=0, help="multi-start N (0: every node / customer)")
    parser.add_argument("--num-samples", type=int, default=100, help="S for the sample mode")
    parser.add_argument("--beam-width", type=int, default=16, help="K for the beam modes")
    parser.add_argument(
        "--batch-size", type=int, default=256, help="trajectories per pass are about this x 4 (fewer above 100 nodes)"
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", help="write the solutions here (JSON)")
    parser.add_argument("--write-solutions", metavar="DIR", help="also write a .tour (TSP) or .sol (CVRP) per instance")
    parser.add_argument("--no-rescale", action="store_true", help="give the policy the coordinates as they are")
    parser.add_argument("--plot", metavar="FILE.png", help="draw every solution (needs matplotlib)")
    parser.add_argument(
        "--optima", help="JSON of optima by instance name, for --plot's gaps (default: data/optima.json)"
    )
    opts = parser.parse_args(argv)
    optima = {}
    if opts.plot:
        try:
            import matplotlib  # noqa: F401 (optional: only --plot needs it)
        except ImportError:
            parser.error(
                "--plot needs matplotlib, which is not installed: pip install matplotlib (or leave out --plot)"
            )
        default = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", "optima.json")
        try:
            if opts.optima or os.path.exists(default):
                with open(opts.optima or default) as f:
                    optima = {name: value for group in json.load(f).values() for name, value in group.items()}
        except (OSError, ValueError, AttributeError) as error:
            parser.error(f"--optima {opts.optima or default}: cannot read it ({type(error).__name__}: {error})")
    check_output_paths(parser, opts)
    try:
        device, _ = resolve_device(opts.device, "fp32")
        policy = load_policy(opts.checkpoint, device)
        instances = [inst for path in opts.files for inst in read_instances(path)]
    except (ValueError, RuntimeError) as error:  # InstanceError is a ValueError
        parser.error(str(error))
    check_options(parser, policy, instances, opts)
    try:
        results = solve_instances(
            policy,
            instances,
            opts.mode,
            opts.num_starts,
            opts.num_samples,
            opts.batch_size,
            device,
            not opts.no_rescale,
            opts.beam_width,
        )
    except InstanceError as error:  # an overloaded route in the file's units
        parser.error(str(error))
    beam = {"beam_width": opts.beam_width} if opts.mode.endswith("beam") else {}  # the width only where it is used
    width = f" (width {opts.beam_width})" if beam else ""
    print(f"{opts.checkpoint} ({policy.env.name} policy), mode {opts.mode}{width}:")
    print("| instance | nodes | cost | seconds |\n|---|---|---|---|")
    for row in results[:50]:
        print(f"| {row['name']} | {row['nodes']} | {format_cost(row['cost'])} | {row['time_s']:.3f} |")
    if len(results) > 50:
        print(f"| ... {len(results) - 50} more | | | |")
    print(f"mean cost {sum(r['cost'] for r in results) / len(results):.9g} over {len(results)} instances")
    if opts.write_solutions:
        paths = write_solution_files(opts.write_solutions, instances, results)
        print(f"{len(paths)} solution files -> {opts.write_solutions}")
    if opts.plot:
        plot_solutions(opts.plot, instances, results, optima)
        print(f"figure -> {opts.plot}")
    if opts.out:
        rows = [{key: value for key, value in row.items() if key != "rows"} for row in results]
        written = {"checkpoint": opts.checkpoint, "mode": opts.mode, **beam, "machine": machine_info(device)}
        try:
            with open(opts.out, "w") as f:
                json.dump({**written, "instances": rows}, f, indent=1)
        except OSError as error:
            print(f"error: cannot write --out {opts.out}: {error.strerror}", file=sys.stderr)
            sys.exit(2)
        print(f"solutions -> {opts.out}")


if __name__ == "__main__":
    main()
