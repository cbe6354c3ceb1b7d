"""Our scripts side by side with RL4CO's own AM, losses and trainer, on the same machine, in one process.

RL4CO is not a dependency of this project. In a separate environment:

    python -m venv /tmp/rl4co_env --system-site-packages     # sees the torch==2.13.0 installed here
    /tmp/rl4co_env/bin/pip install rl4co -c <(echo torch==2.13.0)
    /tmp/rl4co_env/bin/python -m benchmarks.vs_rl4co --envs tsp50 cvrp50

Equal work: the same AM (6 layers, 8 heads, dim 128, feed-forward 512, batch norm, graph context),
batch 256, fp32, the same trajectories per batch and gradient updates per batch: REINFORCE with a
greedy rollout baseline (1 update), POMO with 4 starts (1 update), PPO with K = 2 and minibatches of
0.25 (8 updates). For each case the two implementations alternate for `--rounds` rounds of
`--batches` training batches; the first `--warmup` batches of every run are dropped and the median
batch time over all rounds is reported.
- Ours: the real script run in this process (`runpy`), its per-batch time from `charts/batch_time_ms`.
  REINFORCE runs with `--bl-warmup-epochs 0`, so the frozen policy's greedy pass is in every batch.
- RL4CO: `lightning.Trainer.fit` on RL4CO's model, per-batch time from a callback (forward, loss,
  backward, optimizer step). After its warm-up epoch, RL4CO computes the rollout baseline for the
  whole epoch's data up front (`wrap_dataset`, greedy); that pass is timed separately and added per
  batch to its (warm-up epoch) training step.
- Greedy evaluation: ours `common.evaluate` (which also checks every tour), RL4CO's policy with
  `decode_type="greedy"` (under inference_mode), both at the same batch size on untrained models,
  alternating for max(rounds, 3) passes over `--eval-size` instances; median rates.
Also printed: GRPO's batch time over our REINFORCE's, and the share of our REINFORCE batch spent
outside the encoder's forward and backward pass (the part an implementation can still remove).
"""

import argparse
import contextlib
import glob
import io
import json
import os
import runpy
import signal
import statistics
import sys
import tempfile
import time

import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from common import AttentionModel, evaluate, generate, kool_dataset, make_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def ours(algo, env_name, opts):
    """Per-batch seconds of our `algo.py`, after warm-up."""
    flags = ["--env", env_name, "--batch-size", str(opts.batch_size), "--epochs", "1", "--val-size", "16",
             "--test-size", "16", "--train-size", str(opts.batch_size * opts.batches), "--device", "cpu"]
    if algo == "reinforce":
        flags += ["--bl-warmup-epochs", "0", "--bl-eval-size", "256"]
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with tempfile.TemporaryDirectory() as run_dir:
        argv, sys.argv = sys.argv, [f"{algo}.py", "--run-dir", run_dir, *flags]
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                runpy.run_path(os.path.join(ROOT, f"{algo}.py"), run_name="__main__")
        finally:
            sys.argv = argv
            for s, handler in handlers.items():
                signal.signal(s, handler)
        events = EventAccumulator(glob.glob(os.path.join(run_dir, "*"))[0])
        events.Reload()
        return [e.value / 1000 for e in events.Scalars("charts/batch_time_ms")][opts.warmup:]


def rl4co_model(algo, env_name, opts):
    from rl4co.envs import CVRPEnv, TSPEnv
    from rl4co.models import POMO, PPO, AttentionModel as RL4COAttentionModel, AttentionModelPolicy

    env = make_env(env_name)
    rl4co_env = (TSPEnv if env.problem == "tsp" else CVRPEnv)(generator_params={"num_loc": env.num_loc})
    policy = AttentionModelPolicy(env_name=rl4co_env.name, embed_dim=128, num_encoder_layers=6, num_heads=8,
                                  normalization="batch", feedforward_hidden=512)
    data = dict(batch_size=opts.batch_size, val_batch_size=opts.batch_size, train_data_size=opts.batch_size * opts.batches,
                val_data_size=256, test_data_size=256, optimizer_kwargs={"lr": 1e-4})
    if algo == "reinforce":
        # Warm-up baseline as in the paper; its greedy pass is timed on its own below (theirs()).
        model = RL4COAttentionModel(rl4co_env, policy, baseline="rollout", **data)
    elif algo == "pomo":
        model = POMO(rl4co_env, policy, num_starts=4, **data)
    else:
        model = PPO(rl4co_env, policy, clip_range=0.2, ppo_epochs=2, mini_batch_size=0.25, vf_lambda=0.5,
                    entropy_lambda=0.0, max_grad_norm=1.0, **data)
    return model, rl4co_env


def theirs(algo, env_name, opts):
    """Per-batch seconds of RL4CO's training step (+ its rollout-baseline pass per batch), after warm-up."""
    import lightning as L

    class BatchTimer(L.Callback):
        def __init__(self):
            self.times = []

        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            self.start = time.perf_counter()

        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            self.times.append(time.perf_counter() - self.start)

    model, rl4co_env = rl4co_model(algo, env_name, opts)
    timer = BatchTimer()
    trainer = L.Trainer(max_epochs=1, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                        limit_val_batches=0, callbacks=[timer], precision="32-true",
                        gradient_clip_val=None if algo == "ppo" else 1.0)
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        trainer.fit(model)
    times = timer.times[opts.warmup:]
    if algo == "reinforce":
        # After its warm-up epoch RL4CO runs the frozen policy greedily over the epoch's data before
        # training on it (wrap_dataset) and reads the baseline from there: time that pass per batch.
        dataset = rl4co_env.dataset(opts.batch_size * opts.batches, "train")
        start = time.perf_counter()
        model.baseline.baseline.wrap_dataset(dataset, rl4co_env, batch_size=opts.batch_size, device="cpu")
        per_batch = (time.perf_counter() - start) / opts.batches
        times = [t + per_batch for t in times]
    return times


def greedy_rates(env_name, opts, eval_batch_size):
    """Greedy evaluation instances/s: (ours, RL4CO's), same batch size, untrained models; the two
    alternate for `--rounds` passes over `--eval-size` instances and the median rates are returned."""
    from rl4co.models import AttentionModelPolicy

    env = make_env(env_name)
    policy = AttentionModel(env).eval()
    data = kool_dataset(env, "test", opts.eval_size)
    _, rl4co_env = rl4co_model("pomo", env_name, opts)
    their_policy = AttentionModelPolicy(env_name=rl4co_env.name, num_encoder_layers=6).eval()
    batches = [rl4co_env.reset(rl4co_env.generator(batch_size=[eval_batch_size]))
               for _ in range(-(-opts.eval_size // eval_batch_size))]

    def theirs_pass():
        with torch.inference_mode():
            for td in batches:
                their_policy(td.clone(), rl4co_env, phase="test", decode_type="greedy")

    evaluate(policy, {k: v[:eval_batch_size] for k, v in data.items()}, eval_batch_size)  # warm-up
    with torch.inference_mode():
        their_policy(batches[0].clone(), rl4co_env, phase="test", decode_type="greedy")  # warm-up
    ours_rates, theirs_rates = [], []
    for _ in range(max(opts.rounds, 3)):
        start = time.perf_counter()
        evaluate(policy, data, eval_batch_size)
        ours_rates.append(opts.eval_size / (time.perf_counter() - start))
        start = time.perf_counter()
        theirs_pass()
        theirs_rates.append(eval_batch_size * len(batches) / (time.perf_counter() - start))
    return statistics.median(ours_rates), statistics.median(theirs_rates)


def encoder_seconds(env_name, opts):
    env = make_env(env_name)
    policy = AttentionModel(env).train()
    generator = torch.Generator().manual_seed(0)
    times = []
    for _ in range(opts.warmup + 3):
        instance = generate(env, opts.batch_size, "cpu", generator)
        start = time.perf_counter()
        policy.encode(instance).nodes.square().mean().backward()
        times.append(time.perf_counter() - start)
    return statistics.median(times[opts.warmup:])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["tsp50", "cvrp50"])
    parser.add_argument("--algos", nargs="*", default=["reinforce", "pomo", "ppo"], choices=["reinforce", "pomo", "ppo"])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--batches", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--eval-size", type=int, default=2048)
    parser.add_argument("--eval-batch-sizes", type=int, nargs="+", default=[128, 256, 1024])
    opts = parser.parse_args()
    machine = {"torch": torch.__version__, "threads": torch.get_num_threads(), "batch_size": opts.batch_size}
    for env_name in opts.envs:
        results = {}
        for algo in [*opts.algos, "grpo"] if opts.algos else []:
            our_times, their_times = [], []
            for _ in range(opts.rounds):  # alternate, so both see the same machine load
                our_times += ours(algo, env_name, opts)
                if algo != "grpo":
                    their_times += theirs(algo, env_name, opts)
            results[algo] = statistics.median(our_times)
            row = {"env": env_name, "algo": algo, "ours_s_per_batch": round(results[algo], 3), **machine,
                   "load_avg_1min": round(os.getloadavg()[0], 2)}
            if their_times:
                theirs_s = statistics.median(their_times)
                row.update(rl4co_s_per_batch=round(theirs_s, 3), speedup_ours_over_rl4co=round(theirs_s / results[algo], 2))
            if algo == "grpo" and "reinforce" in results:
                row["grpo_over_our_reinforce"] = round(results["grpo"] / results["reinforce"], 2)
            print(json.dumps(row), flush=True)
        if "reinforce" in results:
            encoder = encoder_seconds(env_name, opts)
            print(json.dumps({"env": env_name, "our_reinforce_s_per_batch": round(results["reinforce"], 3),
                              "encoder_fwd_bwd_s": round(encoder, 3),
                              "share_outside_encoder": round(1 - encoder / results["reinforce"], 3)}), flush=True)
        for eval_batch_size in opts.eval_batch_sizes:
            our_rate, their_rate = greedy_rates(env_name, opts, eval_batch_size)
            print(json.dumps({"env": env_name, "algo": "greedy_eval", "eval_batch_size": eval_batch_size,
                              "ours_instances_per_s": round(our_rate, 1), "rl4co_instances_per_s": round(their_rate, 1),
                              "speedup_ours_over_rl4co": round(our_rate / their_rate, 2), **machine}), flush=True)


if __name__ == "__main__":
    main()
