"""Our scripts side by side with RL4CO's own AM, losses and trainer, on the same machine, in one process.

RL4CO is not a dependency of this project. In a separate environment:

    python -m venv .rl4co_venv --system-site-packages      # sees the torch==2.13.0 installed here
    .rl4co_venv/bin/pip install rl4co==0.7.0 -c <(echo torch==2.13.0)
    .rl4co_venv/bin/python -m benchmarks.vs_rl4co --envs tsp50 cvrp50
    .rl4co_venv/bin/python -m benchmarks.vs_rl4co --envs tsp50 --dtypes fp32 bf16   # each precision side by side

Equal work: the same AM (6 layers, 8 heads, dim 128, feed-forward 512, batch norm, graph context),
batch 256, the same precision (`--dtypes`: fp32 = RL4CO's "32-true", bf16 = our `--dtype bf16`
beside RL4CO's "bf16-mixed"), the same trajectories per batch and gradient updates per batch: REINFORCE with a
greedy rollout baseline (1 update), POMO with 4 starts (1 update), PPO with K = 2 and minibatches of
0.25 (8 updates). For each case the two implementations (and the precisions) alternate for `--rounds` rounds of
`--batches` training batches; the first `--warmup` batches of every run are dropped and the median
batch time over all rounds is reported.
- Ours: the real script run in this process (`runpy`), its per-batch time from `charts/batch_time_ms`.
  REINFORCE runs with `--bl-warmup-epochs 0`, so the frozen policy's greedy pass is in every batch.
- RL4CO: `lightning.Trainer.fit` on RL4CO's model, per-batch time from a callback (forward, loss,
  backward, optimizer step). After its warm-up epoch, RL4CO computes the rollout baseline for the
  whole epoch's data up front (`wrap_dataset`, greedy); that pass is timed separately and added per
  batch to its (warm-up epoch) training step.
- Greedy evaluation: ours `common.evaluate` (which also checks every tour), RL4CO's policy with
  `decode_type="greedy"` (under inference_mode), at the same batch size on the same instances with
  the same (untrained) weights copied into RL4CO's policy, so both decode the same tours (the share of
  equal tour costs is printed as a check); alternating for max(rounds, 3) passes over `--eval-size`
  instances, median rates.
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

from benchmarks.cli import ArgumentParser
from common import AttentionModel, evaluate, generate, machine_info, make_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PPO_EPOCHS, PPO_MINIBATCH_FRACTION = 2, 0.25  # both PPOs: K = 2 inner epochs over quarter-batch minibatches


def ours(algo, env_name, opts, dtype="fp32"):
    """Per-batch seconds of our `algo.py` in `dtype` (fp32 or bf16 autocast), after warm-up."""
    flags = [
        "--env",
        env_name,
        "--batch-size",
        str(opts.batch_size),
        "--epochs",
        "1",
        "--val-size",
        "16",
        "--test-size",
        "16",
        "--train-size",
        str(opts.batch_size * opts.batches),
        "--device",
        "cpu",
        "--dtype",
        dtype,
    ]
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
        return [e.value / 1000 for e in events.Scalars("charts/batch_time_ms")][opts.warmup :]


def rl4co_env_for(env_name):
    from rl4co.envs import CVRPEnv, TSPEnv

    env = make_env(env_name)
    return (TSPEnv if env.problem == "tsp" else CVRPEnv)(generator_params={"num_loc": env.num_loc})


def as_our_instances(tds):
    """RL4CO TensorDicts (after reset) -> one instance dict of ours; CVRP demands (already divided by
    the capacity) get the depot's 0 in front."""
    instances = {"locs": torch.cat([td["locs"] for td in tds])}  # (B, nodes, 2), depot first for CVRP
    if "demand" in tds[0].keys():
        instances["demand"] = torch.nn.functional.pad(torch.cat([td["demand"] for td in tds]), (1, 0))  # (B, n + 1)
    return instances


def rl4co_model(algo, env_name, opts):
    from rl4co.models import POMO, PPO, AttentionModel as RL4COAttentionModel, AttentionModelPolicy

    rl4co_env = rl4co_env_for(env_name)
    policy = AttentionModelPolicy(
        env_name=rl4co_env.name,
        embed_dim=128,
        num_encoder_layers=6,
        num_heads=8,
        normalization="batch",
        feedforward_hidden=512,
    )
    data = dict(
        batch_size=opts.batch_size,
        val_batch_size=opts.batch_size,
        train_data_size=opts.batch_size * opts.batches,
        val_data_size=256,
        test_data_size=256,
        optimizer_kwargs={"lr": 1e-4},
    )
    if algo == "reinforce":
        # Warm-up baseline as in the paper; its greedy pass is timed on its own below (theirs()).
        model = RL4COAttentionModel(rl4co_env, policy, baseline="rollout", **data)
    elif algo == "pomo":
        model = POMO(rl4co_env, policy, num_starts=4, **data)
    else:
        model = PPO(
            rl4co_env,
            policy,
            clip_range=0.2,
            ppo_epochs=PPO_EPOCHS,
            mini_batch_size=PPO_MINIBATCH_FRACTION,
            vf_lambda=0.5,
            entropy_lambda=0.0,
            max_grad_norm=1.0,
            **data,
        )
    return model, rl4co_env


def theirs(algo, env_name, opts, dtype="fp32"):
    """Per-batch seconds of RL4CO's training step (+ its rollout-baseline pass per batch), after warm-up,
    in Lightning's "32-true" (fp32) or "bf16-mixed" (bf16 autocast, no loss scaling) precision."""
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
    trainer = L.Trainer(
        max_epochs=1,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=0,
        callbacks=[timer],
        precision={"fp32": "32-true", "bf16": "bf16-mixed"}[dtype],
        gradient_clip_val=None if algo == "ppo" else 1.0,
    )
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        trainer.fit(model)
    times = timer.times[opts.warmup :]
    if algo == "reinforce":
        # After its warm-up epoch RL4CO runs the frozen policy greedily over the epoch's data before
        # training on it (wrap_dataset) and reads the baseline from there: time that pass per batch.
        dataset = rl4co_env.dataset(opts.batch_size * opts.batches, "train")
        start = time.perf_counter()
        # In fp32 also under "bf16-mixed": Lightning's autocast wraps the step methods, not the epoch hooks
        # from which RL4CO calls wrap_dataset.
        model.baseline.baseline.wrap_dataset(dataset, rl4co_env, batch_size=opts.batch_size, device="cpu")
        per_batch = (time.perf_counter() - start) / opts.batches
        times = [t + per_batch for t in times]
    return times


def rl4co_policy_like(policy: AttentionModel, rl4co_env):
    """RL4CO's AM policy carrying our policy's weights (its attention biases set to zero: Kool's AM,
    and ours, has none), so that both make the same greedy decisions and decode the same number of
    steps. Untrained CVRP policies otherwise differ a lot in how often they return to the depot."""
    from rl4co.models import AttentionModelPolicy

    theirs = AttentionModelPolicy(env_name=rl4co_env.name, num_encoder_layers=len(policy.encoder.layers))
    ours = policy.state_dict()
    mapped = {
        "decoder.context_embedding.project_context.weight": ours["project_step.weight"],
        "decoder.pointer.project_out.weight": ours["project_out.weight"],
        "decoder.project_node_embeddings.weight": ours["project_nodes.weight"],
        "decoder.project_fixed_context.weight": ours["project_graph.weight"],
    }
    if "placeholder" in ours:
        mapped["decoder.context_embedding.W_placeholder"] = ours["placeholder"]
    for name in ("weight", "bias"):
        mapped[f"encoder.init_embedding.init_embed.{name}"] = ours[f"encoder.init_embed.{name}"]
        if "encoder.depot_embed.weight" in ours:
            mapped[f"encoder.init_embedding.init_embed_depot.{name}"] = ours[f"encoder.depot_embed.{name}"]
    for i in range(len(policy.encoder.layers)):
        ours_layer, theirs_layer = f"encoder.layers.{i}.", f"encoder.net.layers.{i}."
        mapped[theirs_layer + "0.module.Wqkv.weight"] = ours[ours_layer + "qkv.weight"]
        mapped[theirs_layer + "0.module.out_proj.weight"] = ours[ours_layer + "out.weight"]
        for theirs_name in ("0.module.Wqkv.bias", "0.module.out_proj.bias"):
            mapped[theirs_layer + theirs_name] = torch.zeros_like(theirs.state_dict()[theirs_layer + theirs_name])
        for ours_name, theirs_name in (("ff.0", "2.module.lins.0"), ("ff.2", "2.module.lins.1")):
            for p in ("weight", "bias"):
                mapped[f"{theirs_layer}{theirs_name}.{p}"] = ours[f"{ours_layer}{ours_name}.{p}"]
        for ours_name, theirs_name in (("norm1.norm", "1.normalizer"), ("norm2.norm", "3.normalizer")):
            for p in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked"):
                mapped[f"{theirs_layer}{theirs_name}.{p}"] = ours[f"{ours_layer}{ours_name}.{p}"]
    theirs.load_state_dict(mapped)  # strict: every parameter of theirs is set
    return theirs.eval()


def cpu_autocast(dtype):
    """bf16 autocast on the CPU for dtype "bf16", a no-op context for "fp32"."""
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == "bf16")


def twin_policies(env_name):
    """(our untrained policy, RL4CO's env, RL4CO's policy carrying the same weights), seed 0."""
    env = make_env(env_name)
    torch.manual_seed(0)
    policy = AttentionModel(env)
    rl4co_env = rl4co_env_for(env_name)
    return policy, rl4co_env, rl4co_policy_like(policy, rl4co_env)


def greedy_rates(env_name, opts, eval_batch_size, dtype="fp32"):
    """Greedy evaluation instances/s (ours, RL4CO's) and the share of equal tour costs: the same
    instances, the same weights, the same batch size, the same precision (bf16: both under bf16
    autocast, ours through `evaluate(amp_dtype=...)`); the two alternate for max(rounds, 3) passes
    over `--eval-size` instances and the median rates are returned."""
    policy, rl4co_env, their_policy = twin_policies(env_name)
    policy.eval()  # rl4co_policy_like returns theirs in eval mode
    batches = [
        rl4co_env.reset(rl4co_env.generator(batch_size=[eval_batch_size]))
        for _ in range(-(-opts.eval_size // eval_batch_size))
    ]
    data = as_our_instances(batches)  # the same instances
    num_instances = data["locs"].shape[0]

    amp_dtype = torch.bfloat16 if dtype == "bf16" else None

    def theirs_pass():
        with torch.inference_mode(), cpu_autocast(dtype):
            return torch.cat(
                [-their_policy(td.clone(), rl4co_env, phase="test", decode_type="greedy")["reward"] for td in batches]
            )

    evaluate(policy, {k: v[:eval_batch_size] for k, v in data.items()}, eval_batch_size, amp_dtype=amp_dtype)  # warm-up
    with torch.inference_mode(), cpu_autocast(dtype):
        their_policy(batches[0].clone(), rl4co_env, phase="test", decode_type="greedy")  # warm-up
    ours_rates, theirs_rates = [], []
    for _ in range(max(opts.rounds, 3)):
        start = time.perf_counter()
        our_costs = evaluate(policy, data, eval_batch_size, amp_dtype=amp_dtype)
        ours_rates.append(num_instances / (time.perf_counter() - start))
        start = time.perf_counter()
        their_costs = theirs_pass()
        theirs_rates.append(num_instances / (time.perf_counter() - start))
    same = ((our_costs - their_costs).abs() < 1e-3).float().mean().item()
    return statistics.median(ours_rates), statistics.median(theirs_rates), same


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
    return statistics.median(times[opts.warmup :])


def encoder_floor(env_name, opts, batch_size, dtype="fp32"):
    """Median seconds of one encoder forward + backward at `batch_size`, ours and RL4CO's, alternating
    (same weights, same instances). A PPO update runs two of them (actor and critic) whatever the
    implementation, so 2 x updates x this bounds how fast either PPO batch can be."""
    policy, rl4co_env, their_policy = twin_policies(env_name)
    policy.train(), their_policy.train()
    td = rl4co_env.reset(rl4co_env.generator(batch_size=[batch_size]))
    instance = as_our_instances([td])
    ours_s, theirs_s = [], []
    for repeat in range(opts.warmup + 5):
        start = time.perf_counter()
        with cpu_autocast(dtype):
            nodes = policy.encoder(instance)  # the bare encoder, as theirs (no decoder projections)
        nodes.float().square().mean().backward()
        middle = time.perf_counter()
        with cpu_autocast(dtype):
            h, _ = their_policy.encoder(td.clone())
        h.float().square().mean().backward()
        end = time.perf_counter()
        if repeat >= opts.warmup:
            ours_s.append(middle - start)
            theirs_s.append(end - middle)
    return statistics.median(ours_s), statistics.median(theirs_s)


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["tsp50", "cvrp50"])
    parser.add_argument(
        "--algos", nargs="*", default=["reinforce", "pomo", "ppo"], choices=["reinforce", "pomo", "ppo"]
    )
    parser.add_argument(
        "--dtypes", nargs="+", default=["fp32"], choices=["fp32", "bf16"], help="precisions, alternating within a round"
    )
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--batches", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--eval-size", type=int, default=2048)
    parser.add_argument(
        "--eval-batch-sizes",
        type=int,
        nargs="*",
        default=[128, 256, 1024],
        help="greedy evaluation batch sizes; none: skip the greedy comparison",
    )
    opts = parser.parse_args()
    machine = {**machine_info(), "batch_size": opts.batch_size}  # cpu, gpu (None), torch, threads, cpu_count
    for env_name in opts.envs:
        results = {}  # (algo, dtype) -> our median s/batch
        for algo in [*opts.algos, "grpo"] if opts.algos else []:
            our_times = {dtype: [] for dtype in opts.dtypes}
            their_times = {dtype: [] for dtype in opts.dtypes}
            for _ in range(opts.rounds):  # alternate, so both (and every precision) see the same machine load
                for dtype in opts.dtypes:
                    our_times[dtype] += ours(algo, env_name, opts, dtype)
                    if algo != "grpo":
                        their_times[dtype] += theirs(algo, env_name, opts, dtype)
            for dtype in opts.dtypes:
                ours_s = results[algo, dtype] = statistics.median(our_times[dtype])
                row = {
                    "env": env_name,
                    "algo": algo,
                    "dtype": dtype,
                    "ours_s_per_batch": round(ours_s, 3),
                    **machine,
                    "load_avg_1min": round(os.getloadavg()[0], 2),
                }
                if their_times[dtype]:
                    theirs_s = statistics.median(their_times[dtype])
                    row.update(
                        rl4co_s_per_batch=round(theirs_s, 3), speedup_ours_over_rl4co=round(theirs_s / ours_s, 2)
                    )
                if algo == "ppo" and their_times[dtype]:
                    # Where the time goes: both PPOs run 2 encoders (actor, critic) forward and backward per
                    # update; that floor is common to both, and the speed-up cannot exceed RL4CO's batch over it.
                    minibatch = int(opts.batch_size * PPO_MINIBATCH_FRACTION)
                    ours_enc, theirs_enc = encoder_floor(env_name, opts, minibatch, dtype)
                    floor = 2 * PPO_EPOCHS * round(1 / PPO_MINIBATCH_FRACTION) * ours_enc  # 2 encoders x 8 updates
                    row.update(
                        encoder_fwd_bwd_s_at_minibatch={"ours": round(ours_enc, 3), "rl4co": round(theirs_enc, 3)},
                        ours_share_in_update_encoders=round(floor / ours_s, 3),
                        max_speedup_with_only_the_update_encoders_left=round(theirs_s / floor, 2),
                    )
                if algo == "grpo" and ("reinforce", dtype) in results:
                    row["grpo_over_our_reinforce"] = round(ours_s / results["reinforce", dtype], 2)
                print(json.dumps(row), flush=True)
        if ("reinforce", "fp32") in results:
            encoder = encoder_seconds(env_name, opts)
            print(
                json.dumps(
                    {
                        "env": env_name,
                        "our_reinforce_s_per_batch": round(results["reinforce", "fp32"], 3),
                        "encoder_fwd_bwd_s": round(encoder, 3),
                        "share_outside_encoder": round(1 - encoder / results["reinforce", "fp32"], 3),
                        **machine,
                    }
                ),
                flush=True,
            )
        for eval_batch_size in opts.eval_batch_sizes:
            for dtype in opts.dtypes:
                our_rate, their_rate, same = greedy_rates(env_name, opts, eval_batch_size, dtype)
                print(
                    json.dumps(
                        {
                            "env": env_name,
                            "algo": "greedy_eval",
                            "dtype": dtype,
                            "eval_batch_size": eval_batch_size,
                            "ours_instances_per_s": round(our_rate, 1),
                            "rl4co_instances_per_s": round(their_rate, 1),
                            "speedup_ours_over_rl4co": round(our_rate / their_rate, 2),
                            "share_of_equal_tour_costs": round(same, 3),
                            **machine,
                        }
                    ),
                    flush=True,
                )


if __name__ == "__main__":
    main()
