"""P3O: Pairwise Proximal Policy Optimization (Wu, Zhu, Liu, Jiao & Chen, 2023, "Pairwise Proximal
Policy Optimization: Harnessing Relative Feedback for LLM Alignment") for routing, as in
"Baseline-Free Policy Optimization for Neural Combinatorial Optimization" (Sec. 3.4).

For each instance two trajectories are sampled at temperature T; the pair advantage is their reward
difference, A = R(tau1) - R(tau2) = C(tau2) - C(tau1), and the policy maximizes A * delta with
delta = logp(tau1) - logp(tau2), delta clipped jointly to delta_old +- eps (the v2 "joint" clip,
Eq. 3): L = -mean(min(A delta, A clip(delta, delta_old - eps, delta_old + eps))). No critic, no
frozen policy: the pair is its own reference. The same K = 2 inner epochs over minibatches of a
quarter of the instances (with both trajectories) and the same temperature schedule (2.0 -> 1.0
over the first 30% of the epochs) as GRPO: 8 gradient updates per batch.

Batch norm and the ratio: the minibatches (whole pairs) are composed once per batch and each is
sampled in a forward pass of its own, then its old log-likelihoods are scored with the same
composition, under the batch-norm statistics that sampled it: delta == delta_old exactly at each
minibatch's first update. `--rl4co` samples the whole batch in one pass instead
(docs/rl4co.md).

Usage:
    python p3o.py --env tsp100 --seed 42
    python p3o.py --env tsp20 --epochs 3 --train-size 20000 --val-size 1000 --test-size 1000
    tensorboard --logdir runs
"""

import math
import os
import random
import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Literal, Optional, Tuple

import numpy as np
import torch

from common import evaluate, generate, index_instances, kool_dataset, mean_over_decisions, merge_minibatches, tour_cost
from common import backward_and_clip, build_policy, check_args, finish_run, install_stop_handlers, load_best
from common import lock_run_folder, minibatch_count, open_writer, parse_args, restore, save_best, save_last, stop_run
from common import Progress, apply_rl4co, log_scalars, log_step_size, set_lr_and_weight_decay, shard
from common import stop_requested, update_is_finite, weights_snapshot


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
    update_epochs: int = 2
    """K: inner epochs over the stored trajectories of each batch"""
    minibatch_fraction: float = 0.25
    """fraction of the batch's instances (with both trajectories) in one minibatch"""
    clip_coef: float = 0.2
    """epsilon of the joint clip of delta around delta_old"""
    temp_init: float = 2.0
    """sampling temperature at epoch 0"""
    temp_final: float = 1.0
    """sampling temperature after the annealing"""
    temp_anneal_fraction: float = 0.3
    """fraction of the epochs over which the temperature falls linearly from temp_init to temp_final"""
    rl4co_full_batch_rollout: bool = False
    """reproduce RL4CO: one sampling pass over the whole batch, the old log-likelihoods from it (on with --rl4co)"""
    rl4co_clip_scaled_gradients: bool = False
    """reproduce RL4CO's manual optimization under fp16: clip the loss-scaled gradients (on with --rl4co)"""

    # to be filled in runtime
    temp_anneal_epochs: float = 0.0
    """epochs of the temperature annealing (computed: temp_anneal_fraction x the first --epochs, kept on resume)"""
    num_minibatches: int = 0
    """minibatches per inner epoch (computed: 1 / minibatch_fraction)"""
    num_batches_per_epoch: int = 0
    """batches per epoch (computed)"""
    updates_per_batch: int = 0
    """gradient updates per batch (computed)"""
    total_gradient_updates: int = 0
    """planned gradient updates of the whole run (computed)"""


def p3o_advantage(cost: torch.Tensor) -> torch.Tensor:
    """Pair advantage of Sec. 3.4: A = R(tau1) - R(tau2) = C(tau2) - C(tau1); cost (B, 2) -> (B,).

    Positive when the first trajectory is the cheaper one; zero for a pair of equal costs.
    """
    return cost[:, 1] - cost[:, 0]


def p3o_loss(log_likelihood, old_log_likelihood, advantage, clip_coef: float):
    """P3O with the joint (v2) clip, Eq. 3: -mean(min(A delta, A clip(delta, delta_old -+ eps))).

    log_likelihood, old_log_likelihood: (b, 2); advantage: (b,); delta = logp(tau1) - logp(tau2).
    Returns (loss, approx_kl of the single trajectories, clipfrac of delta).
    """
    delta = log_likelihood[:, 0] - log_likelihood[:, 1]  # (b,)
    delta_old = old_log_likelihood[:, 0] - old_log_likelihood[:, 1]  # (b,)
    clipped = torch.clamp(delta, delta_old - clip_coef, delta_old + clip_coef)
    objective = torch.min(advantage * delta, advantage * clipped)
    with torch.no_grad():
        log_ratio = log_likelihood - old_log_likelihood  # (b, 2)
        approx_kl = (log_ratio.exp() - 1.0 - log_ratio).mean()
        clipfrac = ((delta - delta_old).abs() > clip_coef).float().mean()
    return -objective.mean(), approx_kl, clipfrac


def temperature_at(epoch: int, anneal_epochs: float, temp_init: float, temp_final: float) -> float:
    """Linear from temp_init at epoch 0 to temp_final at epoch `anneal_epochs`, then flat."""
    if anneal_epochs <= 0:
        return temp_final
    return temp_init + (temp_final - temp_init) * min(1.0, epoch / anneal_epochs)


if __name__ == "__main__":
    args, run = parse_args(Args, __file__)
    env, device, amp_dtype = run.env, run.device, run.amp_dtype
    # --rl4co: the paper's RL4CO runs (docs/rl4co.md); flags given explicitly win
    apply_rl4co(args, run, rl4co_full_batch_rollout=True, rl4co_clip_scaled_gradients=True)
    # Algorithm specific checks
    check_args(args, ["update_epochs"], lambda v: v >= 1, "an integer >= 1")
    check_args(args, ["clip_coef", "temp_init", "temp_final"], lambda v: v > 0, "a number > 0")
    check_args(args, ["temp_anneal_fraction"], lambda v: 0 <= v <= 1, "a number in [0, 1]")
    if not run.resumed or "temp_anneal_epochs" not in run.resumed["args"]:
        # Fixed when the run starts: resuming with more --epochs must not stretch the schedule.
        first_epochs = run.resumed["args"]["epochs"] if run.resumed else args.epochs
        args.temp_anneal_epochs = args.temp_anneal_fraction * first_epochs
    # GRADIENT UPDATES: K inner epochs over k minibatches per batch
    args.num_minibatches = minibatch_count(args, run.world)
    args.num_batches_per_epoch = math.ceil(args.train_size / args.batch_size)
    args.updates_per_batch = args.update_epochs * args.num_minibatches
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

    policy = build_policy(env, args).to(device)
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
        temperature = temperature_at(epoch, args.temp_anneal_epochs, args.temp_init, args.temp_final)
        epoch_start, first_batch = time.time(), loop.batch if epoch == loop.epoch else 0
        later_batches = (args.epochs - epoch - 1) * args.num_batches_per_epoch
        progress = Progress(f"epoch {epoch}", args.num_batches_per_epoch, first_batch, later_batches)
        for batch_idx in range(first_batch, args.num_batches_per_epoch):
            batch_start = time.time()
            batch_size = min(args.batch_size, args.train_size - batch_idx * args.batch_size)
            instance = generate(env, batch_size, device, generator)
            instance, batch_size = shard(instance, run)  # torchrun: this rank's instances of the batch

            # ROLLOUT: a pair of samples per instance at temperature T, without gradients, each minibatch
            # (whole pairs) in a forward pass of its own: batch norm normalizes over one pass, so the old
            # log-likelihoods come from the very policy that sampled (docstring). --rl4co: one pass.
            minibatches = torch.randperm(batch_size, device=device).tensor_split(args.num_minibatches)  # (b,) each
            mb_instances = [index_instances(instance, mb) for mb in minibatches]  # gathered once for K epochs
            with torch.no_grad(), autocast():
                if args.rl4co_full_batch_rollout:
                    rollout = policy.sample(instance, 2, temperature=temperature)
                    actions, old_log_likelihood = rollout.actions, rollout.log_likelihood  # (B, 2, T), (B, 2)
                else:
                    # One encoder pass per minibatch serves its sampling and its old log-likelihoods.
                    caches = [policy.encode(mb_instance) for mb_instance in mb_instances]
                    parts = [
                        policy.sample(
                            mb_inst, 2, temperature=temperature, cache=cache, need_log_likelihood=False
                        ).actions
                        for mb_inst, cache in zip(mb_instances, caches)
                    ]  # (b, 2, T_j)
                    actions = merge_minibatches(parts, minibatches, batch_size)  # (B, 2, T)
                    old_log_likelihood = torch.empty(actions.shape[:2], device=device)  # (B, 2)
                    for mb, mb_inst, cache in zip(minibatches, mb_instances, caches):
                        scored = policy.score(mb_inst, actions[mb], temperature=temperature, cache=cache)
                        old_log_likelihood[mb] = scored.log_likelihood
            cost = tour_cost(env, instance, actions)  # (B, 2)

            # ADVANTAGES over the full batch
            advantage = p3o_advantage(cost)  # (B,)

            before = weights_snapshot(policy.parameters())  # charts/update_norm: this batch's step
            # UPDATE: K inner epochs over the same minibatches, in a fresh order each time
            stats = defaultdict(list)
            for update_epoch in range(args.update_epochs):
                if args.rl4co_full_batch_rollout and update_epoch > 0:  # RL4CO reshuffles its minibatches
                    minibatches = torch.randperm(batch_size, device=device).tensor_split(args.num_minibatches)
                    mb_instances = [index_instances(instance, mb) for mb in minibatches]
                for j in torch.randperm(args.num_minibatches).tolist():
                    mb, mb_inst = minibatches[j], mb_instances[j]
                    with autocast():
                        out = policy.score(mb_inst, actions[mb], temperature=temperature)
                    loss, approx_kl, clipfrac = p3o_loss(
                        out.log_likelihood, old_log_likelihood[mb], advantage[mb], args.clip_coef
                    )
                    grad_norm = backward_and_clip(
                        loss,
                        policy.parameters(),
                        optimizer,
                        scaler,
                        args.max_grad_norm,
                        args.rl4co_clip_scaled_gradients,
                    )
                    # A non-finite loss or gradient skips the step and is counted (common.update_is_finite).
                    if update_is_finite(loss, grad_norm, scaler, loop, args.max_consecutive_skips, epoch, batch_idx):
                        scaler.step(optimizer)  # optimizer.step() at the current loss scale
                        loop.gradient_updates += 1
                    scaler.update()
                    entropy = mean_over_decisions(out.entropy, out.decisions)
                    batch_stats = dict(
                        policy_loss=loss, grad_norm=grad_norm, approx_kl=approx_kl, clipfrac=clipfrac, entropy=entropy
                    )
                    for key, scalar in batch_stats.items():
                        stats[key].append(scalar.detach())
            loop.instances += batch_size * run.world

            # LOGGING (the .item() calls sync with the GPU once per batch)
            loop.epoch_costs.append(cost.mean().item())
            scalars = {
                "charts/cost": loop.epoch_costs[-1],
                "charts/gradient_updates": loop.gradient_updates,
                "charts/skipped_updates": loop.skipped_updates,
                "charts/scaler_skips": loop.scaler_skips,
                "charts/instances": loop.instances,
                "charts/temperature": temperature,
                "charts/learning_rate": optimizer.param_groups[0]["lr"],
                "charts/SPS": loop.instances / loop.wall_time(),
                # the mean over the batch's minibatches; first_*: its first update, before any step (batch norm)
                **{f"losses/{key}": torch.stack(values).float().mean().item() for key, values in stats.items()},
                **{f"losses/first_{key}": stats[key][0].float().item() for key in ("approx_kl", "clipfrac")},
                "losses/advantage_std": advantage.std().item(),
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
        # VALIDATION, CHECKPOINTS
        val_cost = evaluate(policy, val_set, args.eval_batch_size, amp_dtype=amp_dtype).mean().item()
        writer.add_scalar("val/cost", val_cost, epoch)
        writer.add_scalar("val/cost_vs_updates", val_cost, loop.gradient_updates)
        writer.add_scalar("charts/wall_time_s", loop.wall_time(), epoch)  # x-axis of cost vs time
        if val_cost < loop.best_val_cost:
            loop.best_val_cost, loop.best_epoch = val_cost, epoch
            save_best(run, args, loop, writer, model=policy.state_dict())
        train_cost, loop.epoch_costs = np.mean(loop.epoch_costs), []
        loop.epoch, loop.batch = epoch + 1, 0
        save_checkpoint()  # the epoch's last act
        print(
            f"epoch {epoch}: train cost {train_cost:.4f}, val cost {val_cost:.4f} (best {loop.best_val_cost:.4f} "
            f"@ {loop.best_epoch}), temperature {temperature:.2f}, {loop.gradient_updates} updates, "
            f"{1000 * train_time / max(1, args.num_batches_per_epoch - first_batch):.0f} ms/batch, "
            f"epoch {time.time() - epoch_start:.1f}s",
            flush=True,
        )

    # TEST: reload the best checkpoint from disk and evaluate it on the fixed test set
    best_policy, best = load_best(run, args)
    test_cost = evaluate(best_policy, test_set, args.eval_batch_size, amp_dtype=amp_dtype).mean().item()
    finish_run(run, args, loop, writer, best, test_cost)
