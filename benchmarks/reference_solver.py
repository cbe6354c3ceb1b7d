"""Near-optimal reference costs for the first K instances of Kool et al.'s test set, for exact
per-instance gaps in benchmarks/evaluate.py (`--reference`).

    pip install elkai      # TSP: LKH through elkai
    pip install hygese     # CVRP: HGS-CVRP through hygese
    python -m benchmarks.reference_solver --env tsp50 --size 1000 --out refs/tsp50_test.json
    python -m benchmarks.reference_solver --env cvrp50 --size 200 --time-limit 2 --out refs/cvrp50_test.json
    python -m benchmarks.evaluate runs/.../best.pt --test-size 1000 --reference refs/tsp50_test.json

Neither package is a requirement of the training scripts. elkai rounds distances to integers, so the
distance matrix is scaled by 1e6 first; hygese rounds unit-square distances to 0 unless told
`rounding=False`. Each returned solution is checked with `check_tours` and its cost recomputed with
our `tour_cost` (float32 on the original coordinates), so the reference is measured exactly like our
policies. The output file is a cache: run the command again with a larger --size to extend it.
"""

import argparse
import json
import os
import time

import numpy as np
import torch

from benchmarks.cli import ArgumentParser
from common import check_tours, kool_dataset, make_env, tour_cost, write_atomic

ELKAI_SCALE = 1e6  # elkai works on integer distances


def solve_tsp(locs: np.ndarray, runs: int):
    """Tour (node order) of one TSP instance with LKH (elkai)."""
    import elkai

    dist = np.linalg.norm(locs[:, None] - locs[None], axis=-1)
    tour = elkai.DistanceMatrix(np.rint(dist * ELKAI_SCALE).astype(int).tolist()).solve_tsp(runs=runs)
    return tour[:-1] if len(tour) == len(locs) + 1 else tour  # elkai closes the loop


def solve_cvrp(locs: np.ndarray, demand_units: np.ndarray, capacity: float, time_limit: float, seed: int):
    """Actions (customers, 0 between routes) of one CVRP instance with HGS (hygese)."""
    import hygese

    solver = hygese.Solver(parameters=hygese.AlgorithmParameters(timeLimit=time_limit, seed=seed), verbose=False)
    data = {
        "x_coordinates": locs[:, 0],
        "y_coordinates": locs[:, 1],
        "demands": demand_units,
        "vehicle_capacity": int(capacity),
        "depot": 0,
        "distance_matrix": np.linalg.norm(locs[:, None] - locs[None], axis=-1),
    }
    solution = solver.solve_cvrp(data, rounding=False)  # the default rounds unit-square distances to 0
    actions = []
    for route in solution.routes:
        actions += [int(node) for node in route] + [0]
    return actions


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True, help="tsp<N> or cvrp<N>")
    parser.add_argument("--size", type=int, default=100, help="the first K test instances")
    parser.add_argument("--out", required=True, help="JSON cache file (extended if it exists)")
    parser.add_argument("--runs", type=int, default=10, help="elkai (LKH) runs per TSP instance")
    parser.add_argument("--time-limit", type=float, default=1.0, help="HGS seconds per CVRP instance")
    parser.add_argument("--seed", type=int, default=0)
    opts = parser.parse_args()
    try:
        env = make_env(opts.env)
        data = kool_dataset(env, "test", opts.size)
    except ValueError as error:
        parser.error(str(error))
    cache = {"env": env.name, "split": "test", "costs": []}
    if os.path.exists(opts.out):
        with open(opts.out) as f:
            cache = json.load(f)
        if cache["env"] != env.name:
            parser.error(f"{opts.out} holds references for {cache['env']}, not {env.name}")
    cache["solver"] = "elkai (LKH)" if env.problem == "tsp" else "hygese (HGS-CVRP)"
    cache["settings"] = (
        {"runs": opts.runs} if env.problem == "tsp" else {"time_limit": opts.time_limit, "seed": opts.seed}
    )
    start = time.time()
    for index in range(len(cache["costs"]), opts.size):
        instance = {k: v[index : index + 1] for k, v in data.items()}
        locs = instance["locs"][0].double().numpy()
        if env.problem == "tsp":
            actions = solve_tsp(locs, opts.runs)
        else:
            units = np.rint(instance["demand"][0].double().numpy() * env.capacity).astype(int)
            actions = solve_cvrp(locs, units, env.capacity, opts.time_limit, opts.seed)
        actions = torch.tensor(actions)[None, None]  # (1, 1, T)
        check_tours(env, instance, actions)
        cache["costs"].append(tour_cost(env, instance, actions).item())
        if (index + 1) % 50 == 0 or index + 1 == opts.size:
            os.makedirs(os.path.dirname(opts.out) or ".", exist_ok=True)
            write_atomic(opts.out, lambda f: json.dump(cache, f), "w")  # an interrupted write keeps the old cache
            print(
                f"{index + 1}/{opts.size}: mean {np.mean(cache['costs']):.4f} ({time.time() - start:.0f}s)", flush=True
            )


if __name__ == "__main__":
    main()
