"""Training and evaluation throughput of the five scripts at the paper's config, one JSON line per case.

    python -m benchmarks.throughput                                   # 5 scripts x tsp50 tsp100 cvrp50 cvrp100
    python -m benchmarks.throughput --algos reinforce grpo --envs tsp50 --batches 8
    python -m benchmarks.throughput --device cuda --dtype fp16 --compile   # on a GPU

Each case runs the real script for `--batches` training batches (one epoch, tiny validation) in a
subprocess and reads the wall time it logs for every batch (`charts/batch_time_ms`, taken after the
batch's host syncs); the first `--warmup` batches are dropped and the median of the rest is reported.
REINFORCE runs with `--bl-warmup-epochs 0`, so its rollout baseline's greedy pass is in every batch.
Greedy evaluation (instances/s, the scripts' evaluation batch size) and, for REINFORCE, the encoder's
forward + backward time are measured here on an untrained model (untrained CVRP policies return to
the depot more often than trained ones, so their evaluation is slower than a trained model's), in
the precision the scripts train in (`--dtype`: fp16 autocast on CUDA by default); `--eval-only`
measures just these. Peak memory: the child's max RSS on the CPU, `torch.cuda.max_memory_allocated`
on CUDA (the epoch's own peak).
"""

import argparse
import ctypes
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from benchmarks.cli import ArgumentParser
from common import (
    AttentionModel,
    evaluate,
    fail,
    generate,
    kool_dataset,
    machine_info,
    make_env,
    resolve_device,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
UPDATES_PER_BATCH = {"reinforce": 1, "pomo": 1, "grpo": 8, "p3o": 8, "ppo": 8}


def median_after_warmup(values, warmup):
    return statistics.median(values[warmup:] if len(values) > warmup else values)


def die_with_parent() -> None:
    """In the child, before exec (Linux): SIGKILL when the parent dies, so that a killed gpu_check (the
    end of a GPU window) leaves no training run holding the GPU."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run_with_timeout(cmd, timeout_s):
    """(exit code, output, resource usage) of a subprocess; after timeout_s it is killed with all it
    started (its own session: torch.compile's workers too), and that is a TimeoutError."""
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        preexec_fn=die_with_parent,
    )
    killed = threading.Event()

    def kill():
        killed.set()
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:  # it had just ended
            pass

    timer = threading.Timer(max(timeout_s, 1.0), kill)
    timer.start()
    try:
        with proc.stdout:
            output = proc.stdout.read()
        _, status, usage = os.wait4(proc.pid, 0)
    finally:
        timer.cancel()
    proc.returncode = code = os.waitstatus_to_exitcode(status)
    if killed.is_set() and code < 0:  # killed by the timer (a run that ended on its own has code >= 0)
        raise TimeoutError(f"{' '.join(cmd[1:3])} ... killed after {timeout_s:.0f} s (the time left)")
    return code, output, usage


def time_script(algo, env_name, opts, run_dir, timeout_s=3600.0):
    """(median ms per batch, peak memory MB) of `algo.py` on env_name, killed after timeout_s."""
    flags = [
        "--env",
        env_name,
        "--batch-size",
        str(opts.batch_size),
        "--train-size",
        str(opts.batch_size * opts.batches),
        "--epochs",
        "1",
        "--val-size",
        "16",
        "--test-size",
        "16",
        "--n-layers",
        str(opts.n_layers),
        "--run-dir",
        run_dir,
        "--device",
        opts.device,
        "--dtype",
        opts.dtype,
    ] + (["--compile"] if opts.compile else [])
    if algo == "reinforce":
        flags += ["--bl-warmup-epochs", "0", "--bl-eval-size", "256"]
    status, output, usage = run_with_timeout([sys.executable, os.path.join(ROOT, f"{algo}.py"), *flags], timeout_s)
    if status != 0:
        raise RuntimeError(f"{algo}.py {' '.join(flags)} failed:\n{output}")
    run_path = os.path.join(run_dir, sorted(os.listdir(run_dir))[-1])
    events = EventAccumulator(run_path)
    events.Reload()
    batch_ms = [e.value for e in events.Scalars("charts/batch_time_ms")]
    if "charts/peak_memory_gb" in events.Tags()["scalars"]:
        peak_mb = 1024 * max(e.value for e in events.Scalars("charts/peak_memory_gb"))
    else:
        peak_mb = usage.ru_maxrss / 1024  # kilobytes on Linux
    return median_after_warmup(batch_ms, opts.warmup), peak_mb


def training_rates(algo, batch_ms, peak_mb, batch_size) -> dict:
    """ms per batch -> the rates each throughput row reports."""
    return {
        "ms_per_batch": round(batch_ms, 1),
        "train_instances_per_s": round(1000 * batch_size / batch_ms, 1),
        "gradient_updates_per_s": round(1000 * UPDATES_PER_BATCH[algo] / batch_ms, 2),
        "peak_memory_mb": round(peak_mb),
    }


def time_eval_and_encoder(env_name, opts, device, amp_dtype):
    """(greedy evaluation instances/s, median encoder forward+backward ms at the training batch),
    both under autocast to amp_dtype (None: float32), as the scripts run them."""
    env = make_env(env_name)
    torch.manual_seed(0)
    policy = AttentionModel(env, n_layers=opts.n_layers).to(device)
    data = kool_dataset(env, "test", opts.eval_size)
    eval_batch = 1024 if device.type == "cuda" else 128
    evaluate(policy, {k: v[:eval_batch] for k, v in data.items()}, eval_batch, amp_dtype=amp_dtype)  # warm-up
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    start = time.perf_counter()
    evaluate(policy, data, eval_batch, amp_dtype=amp_dtype)
    eval_rate = opts.eval_size / (time.perf_counter() - start)
    policy.train()
    generator = torch.Generator(device).manual_seed(0)
    times = []
    for _ in range(opts.warmup + 3):
        instance = generate(env, opts.batch_size, device, generator)
        sync()
        start = time.perf_counter()
        with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            nodes = policy.encode(instance).nodes  # (B, n, D)
        nodes.float().square().mean().backward()
        sync()
        times.append(1000 * (time.perf_counter() - start))
    return eval_rate, median_after_warmup(times, opts.warmup)


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=list(UPDATES_PER_BATCH), choices=list(UPDATES_PER_BATCH))
    parser.add_argument("--envs", nargs="+", default=["tsp50", "tsp100", "cvrp50", "cvrp100"])
    parser.add_argument("--batches", type=int, default=6, help="training batches per case (one epoch)")
    parser.add_argument("--warmup", type=int, default=2, help="batches dropped before the median")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--n-layers", type=int, default=6)
    parser.add_argument("--eval-size", type=int, default=2048)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtype", default="auto")
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--eval-only", action="store_true", help="only greedy evaluation and the encoder pass")
    parser.add_argument(
        "--compare-dtypes", nargs="+", metavar="DTYPE", help="e.g. fp32 bf16: every case in each, alternating"
    )
    parser.add_argument("--rounds", type=int, default=1, help="with --compare-dtypes: rounds of the alternation")
    opts = parser.parse_args()
    dtypes = opts.compare_dtypes or [opts.dtype]
    try:
        resolved = {dtype: resolve_device(opts.device, dtype) for dtype in dtypes}
    except ValueError as error:
        fail(str(error))
    times = {}  # (what, env, dtype) -> [value per round]

    def machine(dtype, round_index):
        device, amp_dtype = resolved[dtype]
        return {
            "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            **machine_info(device),  # cpu, gpu, torch, threads, cpu_count
            "dtype": dtype,
            "precision": "float32" if amp_dtype is None else f"{str(amp_dtype).removeprefix('torch.')} autocast",
            "compile": opts.compile,
            "batch_size": opts.batch_size,
            "n_layers": opts.n_layers,
            "round": round_index,
            "load_avg_1min": round(os.getloadavg()[0], 2),
        }

    for round_index in range(opts.rounds):
        for env_name in opts.envs:
            evals = {}
            for dtype in dtypes:  # side by side: the dtypes alternate, case by case
                case = argparse.Namespace(**{**vars(opts), "dtype": dtype})
                evals[dtype] = time_eval_and_encoder(env_name, case, *resolved[dtype])
                times.setdefault(("greedy eval instances/s", env_name, dtype), []).append(evals[dtype][0])
                times.setdefault(("encoder fwd+bwd ms", env_name, dtype), []).append(evals[dtype][1])
                if opts.eval_only:
                    row = {"env": env_name, "greedy_eval_instances_per_s": round(evals[dtype][0], 1)}
                    print(
                        json.dumps(
                            {**row, **machine(dtype, round_index), "encoder_fwd_bwd_ms": round(evals[dtype][1], 1)}
                        ),
                        flush=True,
                    )
            for algo in [] if opts.eval_only else opts.algos:
                for dtype in dtypes:
                    case = argparse.Namespace(**{**vars(opts), "dtype": dtype})
                    with tempfile.TemporaryDirectory() as run_dir:
                        batch_ms, peak_mb = time_script(algo, env_name, case, run_dir)
                    times.setdefault((f"{algo} ms/batch", env_name, dtype), []).append(batch_ms)
                    eval_rate, encoder_ms = evals[dtype]
                    row = {
                        "algo": algo,
                        "env": env_name,
                        **training_rates(algo, batch_ms, peak_mb, opts.batch_size),
                        "greedy_eval_instances_per_s": round(eval_rate, 1),
                        **machine(dtype, round_index),
                    }
                    if algo == "reinforce":
                        row["encoder_fwd_bwd_ms"] = round(encoder_ms, 1)
                        row["share_outside_encoder"] = round(1 - encoder_ms / batch_ms, 3)
                    print(json.dumps(row), flush=True)
    if len(dtypes) > 1:  # the speed-up of each dtype over the first, per round and as the median
        print(f"speed-up over {dtypes[0]} (per round; median):", file=sys.stderr)
        for (what, env_name, dtype), values in times.items():
            if dtype == dtypes[0]:
                continue
            base = times[(what, env_name, dtypes[0])]
            ratios = [(v / b if "instances/s" in what else b / v) for v, b in zip(values, base)]
            cells = ", ".join(f"{r:.2f}x" for r in ratios)
            print(f"  {what} {env_name} {dtype}: {cells}; median {statistics.median(ratios):.2f}x", file=sys.stderr)


if __name__ == "__main__":
    main()
