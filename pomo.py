"""POMO: Policy Optimization with Multiple Optima (Kwon et al., NeurIPS 2020), as RL4CO runs it in
"Baseline-Free Policy Optimization for Neural Combinatorial Optimization".

Each instance is decoded G = `num_starts` times, trajectory g forced to start at its own node (for
CVRP a customer, never the depot); the shared baseline is the mean cost of the instance's G
trajectories, so advantage = mean_G(C) - C(tau). One gradient update per batch, temperature 1.
`--num-starts N` (all nodes) is the original POMO. Validation and test report the greedy cost of
the best of the G starts (val/cost, test_cost) and the single-start greedy cost beside it
(val/cost_single, test_cost_single), comparable with the other four algorithms. `--rl4co` takes
RL4CO's POMO defaults where the paper does not state its own (instance norm, no graph embedding in
the decoder's query, validation and test on the 8 dihedral transforms) and keeps the paper's G = 4
(RL4CO's default is all N; docs/rl4co.md).

Usage:
    python pomo.py --env tsp100 --seed 42
    python pomo.py --env tsp20 --epochs 3 --train-size 20000 --val-size 1000 --test-size 1000
    tensorboard --logdir runs
"""

import math
import os
import random
import time
from dataclasses import dataclass
from typing import Literal, Optional, Tuple

import numpy as np
import torch

from common import Progress, evaluate, generate, kool_dataset, mean_over_decisions, tour_cost
from common import backward_and_clip, build_policy, fail, finish_run, install_stop_handlers, load_best, lock_run_folder
from common import log_scalars, open_writer, parse_args, restore, save_best, save_last, stop_run, update_is_finite
from common import apply_rl4co, log_step_size, set_lr_and_weight_decay, shard, stop_requested, weights_snapshot


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (the algorithm), part of the run name"""
    env: str = "tsp50"
    """the problem: tsp<N> or cvrp<N> (N customers), e.g. tsp50, tsp100, cvrp50, cvrp100"""
    seed: int = 42
    """seed of python, numpy, torch and the training-instance generator"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True` (CleanRL's flag). It does not make CUDA runs
    repeatable: the AM has no convolutions, and its GPU backward has atomic adds (docs/reliability.md)"""
    device: str = "auto"
    """auto (cuda if available, else cpu), cpu, cuda or cuda:<index>"""
    dtype: Literal["auto", "fp32", "fp16", "bf16"] = "auto"
    """autocast precision: auto = fp16 on CUDA (with a GradScaler), fp32 on the CPU; or bf16 (docs/performance.md)"""
    epochs: int = 100
    """number of training epochs"""
    train_size: int = 100_000
    """fresh training instances per epoch (the last batch may be smaller)"""
    batch_size: int = 256
    """training instances per batch"""
    lr: float = 1e-4
    """Adam learning rate"""
    max_grad_norm: float = 1.0
    """gradient norm clipping threshold"""
    weight_decay: float = 0.0
    """Adam's weight decay (L2); 0 in the paper and in RL4CO's configs"""
    lr_milestones: Tuple[int, ...] = ()
    """epochs at which the learning rate is multiplied by --lr-gamma (MultiStepLR stepped per epoch; RL4CO's
    experiment configs: 80 95); none, as the paper states"""
    lr_gamma: float = 0.1
    """the factor of each --lr-milestones step"""
    n_layers: int = 6
    """encoder layers of the Attention Model"""
    n_heads: int = 8
    """attention heads"""
    embed_dim: int = 128
    """embedding dimension"""
    normalization: Literal["batch", "instance"] = "batch"
    """normalization in the encoder layers"""
    val_size: int = 10_000
    """validation instances: the first K of Kool et al.'s fixed set (seed 4321)"""
    test_size: int = 10_000
    """test instances: the first K of Kool et al.'s fixed set (seed 1234)"""
    eval_batch_size: int = 0
    """batch size of greedy evaluation; 0 = 1024 on CUDA, 128 on the CPU (its decoder keys stay in cache)"""
    run_dir: str = "runs"
    """folder that receives runs/<run_name>/ with TensorBoard logs, checkpoints and result.json"""
    resume: Optional[str] = None
    """continue the run in this folder (runs/<run_name>) from its last.pt; its flags are the defaults"""
    max_consecutive_skips: int = 10
    """stop the run after this many updates in a row with a non-finite loss or gradient"""
    compile: bool = False
    """torch.compile the encoder(s): meant for CUDA (slower on a small CPU, see docs/performance.md)"""
    track: bool = False
    """if toggled, the run is also tracked with Weights & Biases (optional: pip install wandb)"""
    wandb_project_name: str = "baseline-free-nco"
    """the wandb project name"""
    wandb_entity: Optional[str] = None
    """the entity (team) of the wandb project"""
    rl4co: bool = False
    """run the paper's RL4CO configuration where it differs from the textbook algorithm (docs/rl4co.md)"""
    rl4co_fp16_logits: bool = False
    """round the pointer logits, tanh and x10 to fp16 as RL4CO's fp16 run does (log-softmax fp32), at fp32
    speed on any device; not implied by --rl4co; refused with --dtype bf16"""

    # Algorithm specific arguments
    num_starts: int = 4
    """G: forced start nodes (trajectories) per instance, 2..N; N is the original POMO"""
    graph_context: bool = True
    """the decoder's query includes the graph embedding, as in Kool's AM (RL4CO's POMO: without; off with --rl4co)"""
    augment: bool = False
    """validate and test on the 8 dihedral transforms of each instance, the best (RL4CO's POMO; on with --rl4co)"""

    # to be filled in runtime
    num_batches_per_epoch: int = 0
    """batches per epoch (computed)"""
    updates_per_batch: int = 0
    """gradient updates per batch (computed)"""
    total_gradient_updates: int = 0
    """planned gradient updates of the whole run (computed)"""


def pomo_loss(cost: torch.Tensor, log_likelihood: torch.Tensor):
    """POMO's shared-baseline policy gradient (Kwon et al. 2020, Eq. 4; Sec. 3.2 of the paper).

    cost, log_likelihood: (B, G), one column per forced start. The baseline is the instance's mean
    cost over its G starts, advantage = mean_G(C) - C(tau) (= R(tau) - mean_G(R) with R = -C):
    zero mean per instance, positive for the starts that did better than their siblings.
    Returns (loss, advantage); the advantage carries no gradient.
    """
    advantage = (cost.mean(dim=1, keepdim=True) - cost).detach()  # (B, G)
    return -(advantage * log_likelihood).mean(), advantage


if __name__ == "__main__":
    args, run = parse_args(Args, __file__, keep=("graph_context",))
    env, device, amp_dtype = run.env, run.device, run.amp_dtype
    # --rl4co: RL4CO's POMO (docs/rl4co.md); G stays the paper's 4, RL4CO's default is all N
    apply_rl4co(args, run, normalization="instance", graph_context=False, augment=True)
    # Algorithm specific checks
    if not 2 <= args.num_starts <= env.num_loc:
        fail(
            f"--num-starts {args.num_starts} is invalid for {env.name}: expected 2..{env.num_loc} "
            f"(distinct start {'customers' if env.problem == 'cvrp' else 'nodes'})"
        )
    # GRADIENT UPDATES: one per batch
    args.num_batches_per_epoch = math.ceil(args.train_size / args.batch_size)
    args.updates_per_batch = 1
    args.total_gradient_updates = args.epochs * args.num_batches_per_epoch * args.updates_per_batch
    print(
        f"{'resuming' if run.resumed else 'run'} {run.path}: {device}, {run.precision}, "
        f"{args.num_batches_per_epoch} batches/epoch, {args.updates_per_batch} gradient update(s)/batch, "
        f"{args.total_gradient_updates} planned in total"
    )
    lock_run_folder(run)  # one process per run folder: a second one exits 2

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.backends.cudnn.benchmark = not args.torch_deterministic
    generator = torch.Generator(device).manual_seed(args.seed)
    val_set, test_set = kool_dataset(env, "val", args.val_size), kool_dataset(env, "test", args.test_size)

    policy = build_policy(env, args, graph_context=args.graph_context).to(device)
    if args.compile:
        policy.encoder.compile()  # in place: checkpoints keep the plain parameter names
    optimizer = torch.optim.Adam(policy.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    # fp16 needs loss scaling against gradient underflow; bf16 and fp32 do not.
    scaler = torch.amp.GradScaler(device.type, enabled=amp_dtype == torch.float16)
    autocast = lambda: torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None)  # noqa: E731
    # A resumed run takes the weights, the optimizer, every random state and the loop state from last.pt.
    loop = restore(run, generator, optimizer, scaler, model=policy)
    writer = open_writer(run, args, loop)
    stop_signals = install_stop_handlers()  # Ctrl-C / SIGTERM: stop after the batch with last.pt saved

    def save_checkpoint():  # last.pt: everything a resumed run needs to continue where this one stands
        save_last(run, args, loop, generator, optimizer, scaler, writer, model=policy.state_dict())

    for epoch in range(loop.epoch, args.epochs):
        set_lr_and_weight_decay(optimizer, args, epoch)  # the epoch's lr (--lr-milestones), exact on resume
        if device.type == "cuda":  # charts/peak_memory_gb is each epoch's own peak
            torch.cuda.reset_peak_memory_stats(device)
        policy.train()
        epoch_start, first_batch = time.time(), loop.batch if epoch == loop.epoch else 0
        later_batches = (args.epochs - epoch - 1) * args.num_batches_per_epoch
        progress = Progress(f"epoch {epoch}", args.num_batches_per_epoch, first_batch, later_batches)
        for batch_idx in range(first_batch, args.num_batches_per_epoch):
            batch_start = time.time()
            batch_size = min(args.batch_size, args.train_size - batch_idx * args.batch_size)
            instance = generate(env, batch_size, device, generator)
            instance, batch_size = shard(instance, run)  # torchrun: this rank's instances of the batch

            # ROLLOUT: encode once with gradients, sample without building a graph, then score the
            # sampled actions with gradients in one parallel pass (cheaper than a graph per step).
            # The G starts of an instance query one copy of its cached keys.
            # Three autocast blocks, not one: autocast caches its low-precision copy of each weight until
            # the block ends, and on torch 2.3-2.9 (fixed since) a copy first made under no_grad (the
            # decoder's, while sampling) is reused by `score` without gradient history: no gradient.
            with autocast():
                cache = policy.encode(instance)
            with torch.no_grad(), autocast():
                actions = policy.sample(
                    instance, args.num_starts, multistart=True, cache=cache.detach(), need_log_likelihood=False
                ).actions  # (B, G, T)
            with autocast():
                scored = policy.score(instance, actions, multistart=True, cache=cache)  # (B, G), entropy (B, G, T)
            cost = tour_cost(env, instance, actions)  # (B, G)

            before = weights_snapshot(policy.parameters())  # charts/update_norm: this batch's step
            # ADVANTAGE AND UPDATE
            loss, advantage = pomo_loss(cost, scored.log_likelihood)
            grad_norm = backward_and_clip(loss, policy.parameters(), optimizer, scaler, args.max_grad_norm)
            # A non-finite loss or gradient skips the step and is counted (common.update_is_finite).
            if update_is_finite(loss, grad_norm, scaler, loop, args.max_consecutive_skips, epoch, batch_idx):
                scaler.step(optimizer)  # optimizer.step() at the current loss scale
                loop.gradient_updates += 1
            scaler.update()
            loop.instances += batch_size * run.world

            # LOGGING (the .item() calls sync with the GPU once per batch)
            loop.epoch_costs.append(cost.mean().item())
            scalars = {
                "charts/cost": loop.epoch_costs[-1],
                "charts/gradient_updates": loop.gradient_updates,
                "charts/skipped_updates": loop.skipped_updates,
                "charts/scaler_skips": loop.scaler_skips,
                "charts/instances": loop.instances,
                "charts/temperature": 1.0,
                "charts/learning_rate": optimizer.param_groups[0]["lr"],
                "charts/SPS": loop.instances / loop.wall_time(),
                "losses/policy_loss": loss.item(),
                "losses/grad_norm": grad_norm.item(),
                "losses/advantage_std": advantage.std().item(),
                "losses/entropy": mean_over_decisions(scored.entropy, scored.decisions).item(),
            }
            log_scalars(writer, scalars, loop.instances)
            log_step_size(writer, scaler, policy.parameters(), before, loop.instances)  # charts/update_norm
            policy.logit_stats.log(writer, loop.instances)  # diagnostics/saturated_positive, _ties, nonfinite_logits
            # after the .item() syncs above, so on a GPU this is the batch's real time
            writer.add_scalar("charts/batch_time_ms", 1000 * (time.time() - batch_start), loop.instances)
            progress.update(batch_idx + 1, loop.epoch_costs[-1])  # a line every 30 s or tenth of the epoch
            if stop_requested(stop_signals):  # on any rank under torchrun
                loop.epoch, loop.batch = epoch, batch_idx + 1
                save_checkpoint()
                stop_run(run, writer, stop_signals)

        train_time = time.time() - epoch_start
        if device.type == "cuda":
            writer.add_scalar("charts/peak_memory_gb", torch.cuda.max_memory_allocated(device) / 2**30, epoch)
        # VALIDATION (best of the G starts; single-start greedy beside it), CHECKPOINTS
        val_cost = (
            evaluate(
                policy,
                val_set,
                args.eval_batch_size,
                num_starts=args.num_starts,
                amp_dtype=amp_dtype,
                augment=args.augment,
            )
            .mean()
            .item()
        )
        val_cost_single = evaluate(policy, val_set, args.eval_batch_size, amp_dtype=amp_dtype).mean().item()
        writer.add_scalar("val/cost", val_cost, epoch)
        writer.add_scalar("val/cost_vs_updates", val_cost, loop.gradient_updates)
        writer.add_scalar("val/cost_single", val_cost_single, epoch)
        writer.add_scalar("charts/wall_time_s", loop.wall_time(), epoch)  # x-axis of cost vs time
        if val_cost < loop.best_val_cost:
            loop.best_val_cost, loop.best_epoch = val_cost, epoch
            save_best(run, args, loop, writer, model=policy.state_dict())
        train_cost, loop.epoch_costs = np.mean(loop.epoch_costs), []
        loop.epoch, loop.batch = epoch + 1, 0
        save_checkpoint()  # the epoch's last act
        print(
            f"epoch {epoch}: train cost {train_cost:.4f}, val cost {val_cost:.4f} (best {loop.best_val_cost:.4f} "
            f"@ {loop.best_epoch}), single-start {val_cost_single:.4f}, {loop.gradient_updates} updates, "
            f"{1000 * train_time / max(1, args.num_batches_per_epoch - first_batch):.0f} ms/batch, "
            f"epoch {time.time() - epoch_start:.1f}s",
            flush=True,
        )

    # TEST: reload the best checkpoint from disk and evaluate it on the fixed test set
    best_policy, best = load_best(run, args, graph_context=args.graph_context)
    test_cost = (
        evaluate(
            best_policy,
            test_set,
            args.eval_batch_size,
            num_starts=args.num_starts,
            amp_dtype=amp_dtype,
            augment=args.augment,
        )
        .mean()
        .item()
    )
    test_cost_single = evaluate(best_policy, test_set, args.eval_batch_size, amp_dtype=amp_dtype).mean().item()
    writer.add_scalar("test/cost_single", test_cost_single, best["epoch"])
    finish_run(run, args, loop, writer, best, test_cost, test_cost_single=test_cost_single)
