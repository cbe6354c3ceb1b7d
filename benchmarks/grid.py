"""Run the paper's experiment grid, one folder per run, skipping finished runs and resuming
interrupted ones: one run at a time, one run per device from a queue, or as a Slurm job array.

    python -m benchmarks.grid --dry-run                           # list the 44 runs and what would happen
    python -m benchmarks.grid                                     # all of them, one after the other (GPU: days)
    python -m benchmarks.grid --devices cuda:0 cuda:1 cuda:2 cuda:3   # one run per GPU, from a queue
    python -m benchmarks.grid --scale cpu --jobs 2                # two runs at once on the CPU (1 thread each)
    python -m benchmarks.grid --slurm grid.sbatch --slurm-time 24:00:00 && sbatch grid.sbatch   # a job array
    python -m benchmarks.grid --only algo=grpo,pomo env=tsp100    # a subset
    python -m benchmarks.grid --scale cpu                         # the same grid at CPU size (about an hour)
    python -m benchmarks.grid --rl4co                             # the paper's RL4CO configuration (runs/grid_rl4co)
    python -m benchmarks.report runs/grid                         # then the tables and figures

The grid: 5 algorithms x {tsp50, tsp100, cvrp50, cvrp100} x seeds {42, 123} at 100 epochs (Table 1),
plus POMO and REINFORCE at 8x the epochs on tsp100 and cvrp100, seed 42 (Table 2: the gradient updates
of 100 GRPO epochs). `--scale cpu` keeps the structure with tsp20/cvrp20 in place of the 50/100 sizes,
5 epochs (40 for the matched runs), a 3-layer model and 5,120 instances per epoch; `--scale smoke`
(tsp10/cvrp10, a 2-layer model of width 32, 2 epochs of 640 instances) checks the machinery in seconds.

Each run goes to `<root>/<env>__<algo>__s<seed>__e<epochs>/` (given to the script as --run-dir; the
script makes its run folder inside). A run whose `result.json` exists is skipped; one that has a
`last.pt` but no result (interrupted) is resumed with --resume; one whose folder a live process has
locked is skipped as running. `--rl4co` passes --rl4co to every script (docs/rl4co.md) and
keeps its runs in a root of their own, so the report of a root shows one configuration.

Many devices. `--devices D1 D2 ...` starts one run per device (`--device Di`) and the next run from
the queue on whichever device comes free; `--jobs K` runs K at a time on the scripts' default
device (on a CPU each with cores / K threads). Each run's output goes to a `grid_<time>.log` in its
folder; the grid prints a line as each starts and ends. Ctrl-C or SIGTERM is passed on to every run,
which saves last.pt and stops (rerun the command to resume). A failed run does not stop the others;
the grid exits 1 at the end and names it.

Slurm. `--slurm FILE` writes a job array with one task per selected run: task i runs
`python -m benchmarks.grid ... --index i`, which becomes the training script itself (exec). The array
asks Slurm for SIGUSR1 120 s before the time limit (`--signal=B:USR1@120`); the batch shell sends
SIGTERM to the run, which saves last.pt and exits, and the task requeues itself (`scontrol requeue`;
`--requeue` lets Slurm bring preempted tasks back too). Started again, the task resumes from last.pt;
a task whose run has finished exits at once. `scancel` (SIGTERM) also saves last.pt but does not
requeue: the task stops for good.
"""

import argparse
import glob
import os
import shlex
import signal
import subprocess
import sys
import time
from typing import NamedTuple

import torch

from benchmarks.checkpoints import run_folder_holder
from benchmarks.cli import ArgumentParser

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
        "reinforce_flags": ["--bl-eval-size", "1000"],
    },
    "smoke": {
        "envs": ["tsp10", "cvrp10"],
        "matched_envs": ["tsp10"],
        "epochs": 2,
        "flags": "--n-layers 2 --embed-dim 32 --n-heads 4 --batch-size 64 --train-size 640 --val-size 64 "
        "--test-size 64 --eval-batch-size 64".split(),
        "reinforce_flags": ["--bl-eval-size", "64"],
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


def grid(scale: str, seeds=tuple(SEEDS)):
    """The runs of the grid at `scale`; `seeds`: the epoch-matched runs' seeds (the paper's two by default)."""
    spec = SCALES[scale]
    runs = [
        Run(algo, env, seed, spec["epochs"], "epoch-matched")
        for env in spec["envs"]
        for algo in ALGOS
        for seed in seeds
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


def command(root: str, run: Run, scale: str, rl4co: bool = False, device: str = None, extra: tuple = ()):
    """The run's command line (new or --resume), or None if it is done or running; `device`: --device;
    `extra`: more flags for a new run (a resumed run keeps its own)."""
    state, folder = status(root, run)
    if state in ("done", "running"):
        return None
    on_device = ["--device", device] if device else []
    if state == "resume":
        script = os.path.join(ROOT, f"{run.algo}.py")
        return [sys.executable, script, "--resume", folder, "--epochs", str(run.epochs), *on_device]
    flags = list(SCALES[scale]["flags"]) + (["--rl4co"] if rl4co else [])
    if run.algo == "reinforce":
        flags += SCALES[scale].get("reinforce_flags", [])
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
        *extra,
        *on_device,
    ]


def label(index: int, total: int, run: Run) -> str:
    return f"[{index}/{total}] {run.table}: {run.algo} {run.env} seed {run.seed}, {run.epochs} epochs"


def skip_message(root: str, run: Run) -> str:
    state, folder = status(root, run)
    return (
        f"running in {folder} (process {run_folder_holder(folder)}), skipped" if state == "running" else "done, skipped"
    )


def run_queue(root: str, runs: list, opts, slots: list) -> list:
    """Run `runs` with one process per slot (a device name, or None for the scripts' default), the
    next run from the queue on whichever slot comes free. Returns the labels of the failed runs."""
    threads = max(1, (os.cpu_count() or 1) // len(slots))
    queue, active, failed, stopping = list(enumerate(runs, 1)), {}, [], []

    def stop(signum, frame):  # pass the stop on: each run saves last.pt at the end of its batch
        stopping.append(signum)
        for proc, _, _ in active.values():
            proc.send_signal(signal.SIGTERM)

    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        while (queue and not stopping) or active:
            for slot, device in enumerate(slots):
                while slot not in active and queue and not stopping:
                    index, run = queue.pop(0)
                    cmd = command(root, run, opts.scale, opts.rl4co, device, opts.flags)
                    name = label(index, len(runs), run)
                    if cmd is None:
                        print(f"{name}: {skip_message(root, run)}", flush=True)
                        continue
                    os.makedirs(run_dir(root, run), exist_ok=True)
                    log_path = os.path.join(run_dir(root, run), f"grid_{int(time.time())}_{index}.log")
                    env = dict(os.environ)
                    if (device or ("cuda" if torch.cuda.is_available() else "cpu")) == "cpu":
                        env.setdefault("OMP_NUM_THREADS", str(threads))  # K runs share the cores
                    with open(log_path, "a") as log:
                        # A session of its own: a Ctrl-C in the terminal reaches the grid alone, which passes one
                        # SIGTERM on (two signals would stop a run at once, without last.pt).
                        proc = subprocess.Popen(
                            cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
                        )
                    active[slot] = (proc, name, log_path)
                    where = f" on {device}" if device else ""
                    print(
                        f"{name}: started{where} (process {proc.pid}): {' '.join(cmd[1:])}; log {log_path}", flush=True
                    )
            time.sleep(opts.poll_s)
            for slot, (proc, name, log_path) in list(active.items()):
                if proc.poll() is None:
                    continue
                del active[slot]
                if proc.returncode == 0:
                    print(f"{name}: finished", flush=True)
                else:
                    failed.append(name)
                    print(f"{name}: exited with status {proc.returncode}, see {log_path}", flush=True)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if stopping:
        print("stopped: the runs saved last.pt; rerun the same command to resume them", flush=True)
        raise SystemExit(128 + stopping[0])
    return failed


def slurm_script(opts, root: str, total: int) -> str:
    """A Slurm job array with one task per selected run (docs/scale-out.md)."""
    grid = [sys.executable, "-m", "benchmarks.grid", "--root", os.path.abspath(root), "--scale", opts.scale]
    grid += (["--only", *opts.only] if opts.only else []) + (["--rl4co"] if opts.rl4co else [])
    grid += [f"--flags={shlex.join(opts.flags)}"] if opts.flags else []
    logs = os.path.join(os.path.abspath(root), "slurm")
    lines = [
        "#!/bin/bash",
        f"#SBATCH --job-name={opts.slurm_job_name}",
        f"#SBATCH --array=0-{total - 1}" + (f"%{opts.slurm_parallel}" if opts.slurm_parallel else ""),
        f"#SBATCH --time={opts.slurm_time}",
        f"#SBATCH --cpus-per-task={opts.slurm_cpus}",
        *([f"#SBATCH --gres={opts.slurm_gres}"] if opts.slurm_gres else []),
        *([f"#SBATCH --partition={opts.slurm_partition}"] if opts.slurm_partition else []),
        "#SBATCH --requeue",
        "#SBATCH --open-mode=append",
        "#SBATCH --signal=B:USR1@120",
        f"#SBATCH --output={logs}/%A_%a.out",
        f"# Written by: python -m benchmarks.grid {shlex.join(sys.argv[1:])}",
        "# Task i trains run i of the grid's plan (python -m benchmarks.grid ... --index i). 120 s before the",
        "# time limit Slurm sends SIGUSR1 to this shell, which sends SIGTERM to the run: it saves last.pt and",
        "# exits, and the task requeues itself; started again, it resumes from last.pt (a finished run exits at",
        "# once). scancel's SIGTERM is passed on the same way, without a requeue: the task stops for good.",
        f"cd {shlex.quote(ROOT)}",
        f'{shlex.join(grid)} --index "$SLURM_ARRAY_TASK_ID" &',
        "child=$!",
        "stop_run() {",
        '  kill -TERM "$child" 2>/dev/null',
        '  wait "$child"',
        "}",
        "requeue() {",
        "  stop_run",
        '  echo "time limit near: last.pt saved, requeueing ${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"',
        '  scontrol requeue "${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"',
        "  exit 0",
        "}",
        "trap requeue USR1",
        "trap 'stop_run; exit 143' TERM",
        'wait "$child"  # a signal interrupts this wait and runs its trap',
        "exit $?",
    ]
    return "\n".join(lines) + "\n"


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", default=None, help="where the run folders go (default runs/grid or runs/grid_cpu)")
    parser.add_argument("--scale", choices=sorted(SCALES), default="paper")
    parser.add_argument("--only", nargs="*", default=[], help="filters like algo=grpo,pomo env=tsp100 seed=42")
    parser.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=SEEDS,
        help="the epoch-matched runs' seeds (default: the paper's 42 123)",
    )
    parser.add_argument("--dry-run", action="store_true", help="print what would run and stop")
    parser.add_argument("--rl4co", action="store_true", help="run every script with --rl4co (the paper's RL4CO setup)")
    parser.add_argument("--flags", default="", help="more flags for every new run, e.g. --flags='--dtype bf16'")
    parser.add_argument("--devices", nargs="+", help="one run per device at a time, e.g. cuda:0 cuda:1")
    parser.add_argument(
        "--jobs", type=int, default=0, help="runs at a time on the default device (CPU: cores/K threads)"
    )
    parser.add_argument("--poll-s", type=float, default=2.0, help=argparse.SUPPRESS)
    parser.add_argument("--index", type=int, help="run only the i-th run of the plan (0-based), in this process")
    parser.add_argument("--slurm", metavar="FILE", help="write a Slurm job array (one task per run) to FILE")
    parser.add_argument("--slurm-time", default="24:00:00", help="the array tasks' time limit")
    parser.add_argument("--slurm-gres", default="gpu:1", help="generic resources per task ('' for none)")
    parser.add_argument("--slurm-cpus", type=int, default=8, help="CPUs per task")
    parser.add_argument("--slurm-partition", default="", help="the partition, if not the default")
    parser.add_argument("--slurm-parallel", type=int, default=0, help="at most this many tasks at once (0: no limit)")
    parser.add_argument("--slurm-job-name", default="nco-grid")
    opts = parser.parse_args()
    root = opts.root or os.path.join(
        "runs", ("grid" if opts.scale == "paper" else f"grid_{opts.scale}") + ("_rl4co" if opts.rl4co else "")
    )
    runs, opts.flags = select(grid(opts.scale, opts.seeds), opts.only), tuple(shlex.split(opts.flags))
    if not runs:
        parser.error(f"--only {' '.join(opts.only)} selects no run")
    if opts.jobs < 0 or (opts.jobs and opts.devices):
        parser.error(f"--jobs {opts.jobs} is invalid: expected K >= 1, and either --jobs or --devices, not both")
    if opts.slurm:
        script = slurm_script(opts, root, len(runs))
        try:
            os.makedirs(os.path.join(root, "slurm"), exist_ok=True)
            with open(opts.slurm, "w") as f:
                f.write(script)
        except OSError as error:
            parser.error(f"cannot write --slurm {opts.slurm}: {error.strerror}")
        print(f"{opts.slurm}: a job array of {len(runs)} tasks (one per run); submit it with: sbatch {opts.slurm}")
        return
    if opts.index is not None:
        if not 0 <= opts.index < len(runs):
            parser.error(
                f"--index {opts.index} is invalid: expected 0..{len(runs) - 1} (the plan has {len(runs)} runs)"
            )
        run = runs[opts.index]
        cmd = command(root, run, opts.scale, opts.rl4co, opts.devices[0] if opts.devices else None, opts.flags)
        name = label(opts.index + 1, len(runs), run)
        if cmd is None:
            print(f"{name}: {skip_message(root, run)}", flush=True)
            return
        print(f"{name}: {' '.join(cmd[1:])}", flush=True)
        if not opts.dry_run:  # become the run: a signal to this process (Slurm's SIGTERM) reaches the script
            os.execv(sys.executable, cmd)
        return
    if (opts.devices or opts.jobs) and not opts.dry_run:
        failed = run_queue(root, runs, opts, opts.devices or [None] * opts.jobs)
        if failed:
            raise SystemExit(
                f"error: {len(failed)} run(s) failed: {'; '.join(failed)}; rerun the same command to resume"
            )
        return
    for index, run in enumerate(runs, 1):
        cmd = command(root, run, opts.scale, opts.rl4co, extra=opts.flags)
        name = label(index, len(runs), run)
        if cmd is None:  # done or running: say which
            print(f"{name}: {skip_message(root, run)}")
            continue
        print(f"{name}: {' '.join(cmd[1:])}", flush=True)
        if not opts.dry_run:
            finished = subprocess.run(cmd, cwd=ROOT)
            if finished.returncode != 0:
                raise SystemExit(
                    f"error: {name} exited with status {finished.returncode}; rerun the same command to "
                    "resume it (finished runs are skipped)"
                )


if __name__ == "__main__":
    main()
