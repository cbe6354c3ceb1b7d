"""The GPU check: one command, at most about 8 minutes on one GPU, recording what has not yet been
measured on a GPU, into one JSON file under results/gpu/ (docs/performance.md quotes it).

    python -m benchmarks.gpu_check                     # on a CUDA machine: results/gpu/<gpu>_<date>.json
    python -m benchmarks.gpu_check --smoke --device cpu --out /tmp/gpu_check.json   # the same steps, toy size

Steps, in order of value, each skipped (and listed under "skipped") once the time budget is spent:
1. every script's training throughput at the paper's config (6 layers, batch 256, fp16 autocast) on
   tsp100 and cvrp100: ms per batch, instances/s, gradient updates/s, the epoch's peak GPU memory
   (benchmarks/throughput.py's measurement: the real script, median batch time after 2 warm-up
   batches); then the greedy evaluation rate (instances/s, batch 1024) and the encoder's forward +
   backward of an untrained AM, in the same fp16 autocast;
2. one REINFORCE epoch of tsp100 at the paper's config (100,000 instances, rollout baseline, 10,000
   validation instances), with and without --rl4co: the wall time of the epoch and its costs;
3. the throughput of step 1 again with --compile (torch.compile of the encoders), tsp100 first.

Every measurement runs in a subprocess with a timeout from the time left, and the JSON is rewritten
after every step: a kill at any moment (the end of a short GPU window) keeps what was measured.
"""

import argparse
import datetime
import json
import os
import re
import sys
import tempfile
import time

import torch

from benchmarks.cli import ArgumentParser
from benchmarks.throughput import UPDATES_PER_BATCH, run_with_timeout, time_script, training_rates
from common import machine_info, write_atomic

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def throughput_case(algo, env_name, opts, compile_encoder: bool, timeout_s: float) -> dict:
    case = argparse.Namespace(**{**vars(opts), "compile": compile_encoder})
    with tempfile.TemporaryDirectory() as run_dir:
        batch_ms, peak_mb = time_script(algo, env_name, case, run_dir, timeout_s)
    return {
        "algo": algo,
        "env": env_name,
        "compile": compile_encoder,
        "dtype": opts.dtype,
        **training_rates(algo, batch_ms, peak_mb, opts.batch_size),
    }


def greedy_eval(env_name, opts, timeout_s: float) -> dict:
    """Greedy evaluation rate and encoder pass (benchmarks/throughput.py --eval-only) in a subprocess."""
    cmd = [sys.executable, "-m", "benchmarks.throughput", "--eval-only", "--envs", env_name]
    cmd += ["--device", opts.device, "--dtype", opts.dtype, "--n-layers", str(opts.n_layers)]
    cmd += ["--batch-size", str(opts.batch_size), "--eval-size", str(opts.eval_size), "--warmup", str(opts.warmup)]
    status, output, _ = run_with_timeout(cmd, timeout_s)
    if status != 0:
        raise RuntimeError(f"{' '.join(cmd[1:])} exited {status}: {output[-2000:]}")
    row = json.loads(output.strip().splitlines()[-1])
    keep = ("env", "greedy_eval_instances_per_s", "encoder_fwd_bwd_ms", "precision")
    return {key: row[key] for key in keep}


def reinforce_epoch(opts, rl4co: bool, timeout_s: float) -> dict:
    """One REINFORCE epoch in a subprocess: its wall time and costs from result.json."""
    with tempfile.TemporaryDirectory() as run_dir:
        cmd = [sys.executable, os.path.join(ROOT, "reinforce.py"), "--env", opts.epoch_env, "--epochs", "1"]
        cmd += ["--device", opts.device, "--dtype", opts.dtype, "--run-dir", run_dir, *opts.epoch_flags]
        cmd += ["--rl4co"] if rl4co else []
        start = time.time()
        status, output, _ = run_with_timeout(cmd, timeout_s)
        if status != 0:
            raise RuntimeError(f"{' '.join(cmd[1:])} exited {status}: {output[-3000:]}")
        (folder,) = os.listdir(run_dir)
        with open(os.path.join(run_dir, folder, "result.json")) as f:
            result = json.load(f)
    epoch_line = next(line for line in output.splitlines() if line.startswith("epoch 0:"))
    return {
        "rl4co": rl4co,
        "env": opts.epoch_env,
        "train_wall_time_s": round(result["wall_time_s"], 1),
        "process_wall_time_s": round(time.time() - start, 1),
        "epoch_line": epoch_line,
        "val_cost": result["best_val_cost"],
        "test_cost": result["test_cost"],
        "gradient_updates": result["gradient_updates"],
    }


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--budget-s", type=float, default=450.0, help="stop starting new steps after this")
    parser.add_argument("--smoke", action="store_true", help="toy sizes: checks the steps, measures nothing")
    parser.add_argument("--out", help="default: results/gpu/<device name>_<date>.json")
    opts = parser.parse_args()
    if opts.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error("--device cuda: CUDA is not available here (for a dry run on the CPU: --smoke --device cpu)")
    start = time.time()
    device = torch.device(opts.device)
    if opts.smoke:  # the same steps, toy sizes
        opts.envs, opts.batch_size, opts.n_layers, opts.batches, opts.warmup, opts.eval_size = (
            ["tsp10", "cvrp10"], 32, 2, 3, 1, 64)  # fmt: skip
        opts.epoch_env, opts.epoch_flags = (
            "tsp10",
            "--n-layers 2 --train-size 256 --batch-size 64 --val-size 64 --test-size 64 --bl-eval-size 64".split(),
        )
    else:
        opts.envs, opts.batch_size, opts.n_layers, opts.batches, opts.warmup, opts.eval_size = (
            ["tsp100", "cvrp100"], 256, 6, 5, 2, 10_000)  # fmt: skip
        opts.epoch_env, opts.epoch_flags = "tsp100", ["--val-size", "10000", "--test-size", "1000"]
    opts.dtype = "fp16" if device.type == "cuda" else "fp32"
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    report = {
        "machine": {
            "device": name,
            **machine_info(device),  # cpu, gpu, torch, threads, cpu_count
            "cuda": torch.version.cuda,
            "dtype": opts.dtype,
            "batch_size": opts.batch_size,
            "n_layers": opts.n_layers,
            "smoke": opts.smoke,
            "date": datetime.datetime.now().isoformat(timespec="seconds"),
        },
        "throughput": [],
        "greedy_eval": [],
        "reinforce_epoch": [],
        "throughput_compile": [],
        "skipped": [],
        "errors": [],
    }

    def left() -> float:
        return opts.budget_s - (time.time() - start)

    out = opts.out or os.path.join(
        ROOT, "results", "gpu", f"{re.sub(r'[^A-Za-z0-9]+', '_', name)}_{datetime.date.today().isoformat()}.json"
    )
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)

    def save():  # after every step, atomically: a kill keeps every step before it
        report["total_s"] = round(time.time() - start, 1)
        write_atomic(out, lambda f: json.dump(report, f, indent=1), "w")

    def step(label, key, work):
        """work(timeout_s) -> a result for report[key]; skipped once the budget is spent."""
        if left() <= 0:
            report["skipped"].append(label)
            save()
            return
        try:
            report[key].append(work(left()))
            outcome = report[key][-1]
        except Exception as error:  # record and go on: one failed case must not lose the others
            outcome = f"{type(error).__name__}: {str(error)[-1500:]}"
            report["errors"].append(f"{label}: {outcome}")
        save()
        print(f"{time.time() - start:6.0f}s {label}: {outcome}", flush=True)

    try:
        save()  # a bad --out is found now, not after the measurements
    except OSError as error:
        parser.error(f"--out {out}: cannot write it ({error.strerror})")
    for env_name in opts.envs:  # step 1
        for algo in UPDATES_PER_BATCH:
            step(
                f"{algo} {env_name}", "throughput", lambda t, a=algo, e=env_name: throughput_case(a, e, opts, False, t)
            )
    for env_name in opts.envs:
        step(f"greedy evaluation {env_name}", "greedy_eval", lambda t, e=env_name: greedy_eval(e, opts, t))
    print(f"{time.time() - start:6.0f}s step 1 done", flush=True)
    for rl4co in (False, True):  # step 2
        step(
            f"reinforce epoch {opts.epoch_env}{' --rl4co' if rl4co else ''}",
            "reinforce_epoch",
            lambda t, r=rl4co: reinforce_epoch(opts, r, t),
        )
    print(f"{time.time() - start:6.0f}s step 2 done", flush=True)
    for env_name in opts.envs:  # step 3
        for algo in UPDATES_PER_BATCH:
            if opts.smoke:  # torch.compile is for CUDA; on a CPU it only costs minutes of compilation
                report["skipped"].append(f"{algo} {env_name} --compile (--smoke)")
                continue
            step(
                f"{algo} {env_name} --compile",
                "throughput_compile",
                lambda t, a=algo, e=env_name: throughput_case(a, e, opts, True, t),
            )
    save()
    print(f"{out}: {len(report['throughput'])} + {len(report['throughput_compile'])} throughput cases, "
          f"{len(report['skipped'])} skipped, {len(report['errors'])} errors, {report['total_s']}s")  # fmt: skip


if __name__ == "__main__":
    main()
