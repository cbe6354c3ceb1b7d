"""Run the paper's experiment grid, sequentially, one folder per run, skipping finished runs.

    python -m benchmarks.grid --dry-run                           # list the 44 runs and what would happen
    python -m benchmarks.grid                                     # all of them (GPU: days)
    python -m benchmarks.grid --only algo=grpo,pomo env=tsp100    # a subset
    python -m benchmarks.grid --scale cpu                         # the same grid at CPU size (about an hour)
    python -m benchmarks.grid --rl4co                             # the paper's RL4CO configuration (runs/grid_rl4co)
    python -m benchmarks.report runs/grid                         # then the tables and figures

The grid: 5 algorithms x {tsp50, tsp100, cvrp50, cvrp100} x seeds {42, 123} at 100 epochs (Table 1),
plus POMO and REINFORCE at 8x the epochs on tsp100 and cvrp100, seed 42 (Table 2: the gradient updates
of 100 GRPO epochs). `--scale cpu` keeps the structure with tsp20/cvrp20 in place of the 50/100 sizes,
5 epochs (40 for the matched runs), a 3-layer model and 5,120 instances per epoch.

Each run goes to `<root>/<env>__<algo>__s<seed>__e<epochs>/` (given to the script as --run-dir; the
script makes its run folder inside). A run whose `result.json` exists is skipped; one that has a
`last.pt` but no result (interrupted) is resumed with --resume. `--rl4co` passes --rl4co to every
script (README: RL4CO behaviour) and keeps its runs in a root of their own, so the report of a root
shows one configuration.
"""

import argparse
import glob
import os
import subprocess
import sys
from typing import NamedTuple

from common import ArgumentParser, run_folder_holder

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ALGOS = ["reinforce", "pomo", "grpo", "p3o", "ppo"]
SCALES = {
    "paper": {
        "envs": ["tsp50", "tsp100", "cvrp50", "cvrp100"],
        "matched_envs": ["tsp100", "cvrp100"],
        "epochs": 100,
        "flags": [],
    },
    "cpu": {
        "envs": ["tsp20", "cvrp20"],
        "matched_envs": ["tsp20", "cvrp20"],
        "epochs": 5,
        "flags": ["--n-layers", "3", "--train-size", "5120", "--val-size", "1000", "--test-size", "1000"],
    },
}
SEEDS = [42, 123]
MATCHED_FACTOR = 8  # GRPO's gradient updates per batch over POMO's and REINFORCE's


class Run(NamedTuple):
    algo: str
    env: str
    seed: int
    epochs: int
    table: str  # "epoch-matched" or "update-matched"


def grid(scale: str):
    spec = SCALES[scale]
    runs = [
        Run(algo, env, seed, spec["epochs"], "epoch-matched")
        for env in spec["envs"]
        for algo in ALGOS
        for seed in SEEDS
    ]
    runs += [
        Run(algo, env, 42, MATCHED_FACTOR * spec["epochs"], "update-matched")
        for env in spec["matched_envs"]
        for algo in ("pomo", "reinforce")
    ]
    return runs


def select(runs, only):
    """Keep the runs matching every `key=value[,value]` filter (keys: algo, env, seed, epochs, table)."""
    for item in only:
        key, _, values = item.partition("=")
        if key not in Run._fields or not values:
            raise SystemExit(f"error: --only {item!r} is invalid: expected key=value[,value] with key in {Run._fields}")
        allowed = set(values.split(","))
        runs = [run for run in runs if str(getattr(run, key)) in allowed]
    return runs


def run_dir(root: str, run: Run) -> str:
    return os.path.join(root, f"{run.env}__{run.algo}__s{run.seed}__e{run.epochs}")


def status(root: str, run: Run):
    """('running' | 'done' | 'resume' | 'new', the run folder inside run_dir or None). A folder whose
    lock a live process holds is running (common.lock_run_folder), whatever files it has."""
    folders = sorted(glob.glob(os.path.join(run_dir(root, run), "*")))
    for folder in folders:
        if run_folder_holder(folder):
            return "running", folder
    for folder in folders:
        if os.path.exists(os.path.join(folder, "result.json")):
            return "done", folder
    for folder in folders:
        if os.path.exists(os.path.join(folder, "last.pt")):
            return "resume", folder
    return "new", None


def command(root: str, run: Run, scale: str, rl4co: bool = False):
    state, folder = status(root, run)
    if state in ("done", "running"):
        return None
    if state == "resume":
        return [sys.executable, os.path.join(ROOT, f"{run.algo}.py"), "--resume", folder, "--epochs", str(run.epochs)]
    flags = list(SCALES[scale]["flags"]) + (["--rl4co"] if rl4co else [])
    if run.algo == "reinforce" and scale == "cpu":
        flags += ["--bl-eval-size", "1000"]
    return [
        sys.executable,
        os.path.join(ROOT, f"{run.algo}.py"),
        "--env",
        run.env,
        "--seed",
        str(run.seed),
        "--epochs",
        str(run.epochs),
        "--run-dir",
        run_dir(root, run),
        *flags,
    ]


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", default=None, help="where the run folders go (default runs/grid or runs/grid_cpu)")
    parser.add_argument("--scale", choices=sorted(SCALES), default="paper")
    parser.add_argument("--only", nargs="*", default=[], help="filters like algo=grpo,pomo env=tsp100 seed=42")
    parser.add_argument("--dry-run", action="store_true", help="print what would run and stop")
    parser.add_argument("--rl4co", action="store_true", help="run every script with --rl4co (the paper's RL4CO setup)")
    opts = parser.parse_args()
    root = opts.root or os.path.join(
        "runs", ("grid" if opts.scale == "paper" else f"grid_{opts.scale}") + ("_rl4co" if opts.rl4co else "")
    )
    runs = select(grid(opts.scale), opts.only)
    for index, run in enumerate(runs, 1):
        cmd = command(root, run, opts.scale, opts.rl4co)
        label = f"[{index}/{len(runs)}] {run.table}: {run.algo} {run.env} seed {run.seed}, {run.epochs} epochs"
        if cmd is None:  # done or running: say which
            state, folder = status(root, run)
            running = f"running in {folder} (process {run_folder_holder(folder)})" if state == "running" else ""
            print(f"{label}: {running or 'done'}, skipped")
            continue
        print(f"{label}: {' '.join(cmd[1:])}", flush=True)
        if not opts.dry_run:
            finished = subprocess.run(cmd, cwd=ROOT)
            if finished.returncode != 0:
                raise SystemExit(
                    f"error: {label} exited with status {finished.returncode}; rerun the same command to "
                    "resume it (finished runs are skipped)"
                )


if __name__ == "__main__":
    main()
